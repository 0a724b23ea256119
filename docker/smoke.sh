#!/usr/bin/env bash
# Build both serving images from docker/Dockerfile and smoke-test each from outside, as a user would:
#   1. the base: python:3.11-slim when the engine can pull it; otherwise (no registry reachable) a local Debian
#      base made with debootstrap from this machine's apt mirror (localhost/debian-min:bookworm, kept once built)
#   2. targets `serve` and `serve-mesh`, each image's size and what takes its space
#   3. per image: run it, time the cold start to /readyz; readiness, one clothe request (npz), one bad request
#      (JSON 422), one mesh request (serve: the documented JSON 501; serve-mesh: 200, a PLY with faces),
#      HEAD /healthz; SIGTERM (stop): the container must exit 0
# Package mirrors are this machine's, never written here: pip's index, extra index and trusted hosts (PIP_*
# variables, else `pip config`), its CA bundle (PIP_CERT, else pip's `cert`; passed as the build secret
# `pip-cert`), and apt's Debian mirror (/etc/apt sources; DEBIAN_MIRROR overrides, DEBIAN_MIRROR=none skips).
# Usage: bash docker/smoke.sh        ENGINE=podman|docker  BASE=<image>  TARGETS="serve serve-mesh"  PORT=8765
#        then bash docker/compose-smoke.sh: docker/compose.yaml's two replicas behind one port
set -euo pipefail
cd "$(dirname "$0")/.."
ENGINE=${ENGINE:-$(command -v podman >/dev/null && echo podman || echo docker)}
PORT=${PORT:-8765}
TARGETS=${TARGETS:-serve serve-mesh}
LOCAL_BASE=localhost/debian-min:bookworm
NAME=closet-smoke-$$
if [[ "$ENGINE" == podman ]]; then
  # runc and explicit ulimits: what this project's machines need (crun and podman's default ulimits fail there)
  ENG=(podman --runtime "${PODMAN_RUNTIME:-runc}")
  LIMITS=(--ulimit nofile=1000:1000 --ulimit nproc=1000:1000)
  FORMAT=(--format docker)   # keeps the HEALTHCHECK (the OCI format drops it)
  NOHC=(--no-healthcheck)    # podman runs health checks with systemd timers, which this machine may lack
else
  ENG=(docker); LIMITS=(); FORMAT=(); NOHC=()
  export DOCKER_BUILDKIT=1   # RUN --mount (the pip-cert secret) needs BuildKit
fi

# ---- this machine's package mirrors --------------------------------------------------------------------------
pip_conf() {  # pip's configured value of global.$1 (empty when none or no pip)
  { python3 -m pip config get "global.$1" 2>/dev/null || pip config get "global.$1" 2>/dev/null || true; } | head -1
}
http_only() { tr ' \n' '\n\n' | grep -E '^https?://' | paste -sd' ' - || true; }   # file:// and paths stay outside
apt_mirror() {  # the first Debian URI of this machine's apt sources (deb822 .sources or one-line .list)
  [[ -n "${DEBIAN_MIRROR:-}" ]] && { [[ "$DEBIAN_MIRROR" != none ]] && echo "$DEBIAN_MIRROR"; return 0; }
  local f
  for f in /etc/apt/sources.list.d/*.sources; do
    [[ -f "$f" ]] || continue
    awk 'BEGIN{RS=""} /(^|\n)Types:[^\n]*deb([ \n]|$)/ && /(^|\n)Suites:[^\n]*(bookworm|trixie)([ \n]|$)/ {
           if (match($0, /URIs:[ \t]*[^ \t\n]+/)) { u = substr($0, RSTART, RLENGTH); sub(/URIs:[ \t]*/, "", u); print u; exit } }' "$f"
  done | head -1 | grep . && return 0
  cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
    | awk '$1 == "deb" && $3 ~ /^(bookworm|trixie)$/ {print $2; exit}' | grep . || true
}
INDEX=$(echo "${PIP_INDEX_URL:-$(pip_conf index-url)}" | http_only)
EXTRA=$(echo "${PIP_EXTRA_INDEX_URL:-$(pip_conf extra-index-url)}" | http_only)
TRUSTED=${PIP_TRUSTED_HOST:-$(pip_conf trusted-host | tr '\n' ' ')}
CERT=${PIP_CERT:-$(pip_conf cert)}
MIRROR=$(apt_mirror)
BUILD_ARGS=(--build-arg "PIP_INDEX_URL=$INDEX" --build-arg "PIP_EXTRA_INDEX_URL=$EXTRA"
            --build-arg "PIP_TRUSTED_HOST=$TRUSTED" --build-arg "DEBIAN_MIRROR=$MIRROR")
[[ -n "$CERT" && -s "$CERT" ]] && BUILD_ARGS+=(--secret "id=pip-cert,src=$CERT")
echo "mirrors: pip index ${INDEX:-pip default}, extra ${EXTRA:-none}, CA ${CERT:-none}; debian ${MIRROR:-the image sources}"

fail() { echo "FAIL: $*" >&2; "${ENG[@]}" logs "$NAME" 2>&1 | tail -20 >&2 || true; "${ENG[@]}" rm -f "$NAME" >/dev/null 2>&1 || true; exit 1; }
image_exists() { "${ENG[@]}" image inspect "$1" >/dev/null 2>&1; }

# ---- 1. the base ---------------------------------------------------------------------------------------------
if [[ -z "${BASE:-}" ]]; then
  if image_exists python:3.11-slim || timeout "${PULL_TIMEOUT:-120}" "${ENG[@]}" pull -q python:3.11-slim >/dev/null 2>&1; then
    BASE=python:3.11-slim
  else
    echo "base: python:3.11-slim cannot be pulled (no registry reachable): the local Debian base"
    BASE=$LOCAL_BASE
  fi
fi
BUILD_BASE=${BUILD_BASE:-$BASE}
if [[ "$BASE" == "$LOCAL_BASE" ]]; then
  ROOT=${DEBIAN_ROOT:-/tmp/closet-debian-root}
  if ! image_exists "$LOCAL_BASE"; then
    if [[ ! -x "$ROOT/usr/bin/python3" ]]; then
      [[ -n "$MIRROR" ]] || { echo "FAIL: no Debian mirror in /etc/apt (set DEBIAN_MIRROR)" >&2; exit 1; }
      debootstrap --variant=minbase --include=python3,python3-pip,python3-venv bookworm "$ROOT" "$MIRROR"
    fi
    # what a runtime never reads: apt's package lists and caches, documentation, manuals, locales
    rm -rf "$ROOT"/var/cache/apt/* "$ROOT"/var/lib/apt/lists/* "$ROOT"/usr/share/doc/* "$ROOT"/usr/share/man/* \
           "$ROOT"/usr/share/locale/* "$ROOT"/usr/share/info/*
    tar -C "$ROOT" -c . | "${ENG[@]}" import - "$LOCAL_BASE" >/dev/null
  fi
  # the runtime base: the same root without pip and venv (only the build stages install packages)
  BUILD_BASE=$LOCAL_BASE
  BASE=localhost/debian-min-runtime:bookworm
  if ! image_exists "$BASE"; then
    RT=$ROOT-runtime
    rm -rf "$RT" && cp -a "$ROOT" "$RT"
    chroot "$RT" dpkg --purge python3-venv python3.11-venv python3-pip python3-setuptools python3-wheel \
        python3-pip-whl python3-setuptools-whl >/dev/null
    rm -rf "$RT"/var/cache/apt/* "$RT"/var/lib/apt/lists/*
    tar -C "$RT" -c . | "${ENG[@]}" import - "$BASE" >/dev/null
  fi
fi
echo "base: $BASE (build stages: $BUILD_BASE)"

# ---- 2. and 3. per target: build, size, run, check -----------------------------------------------------------
check() {  # name expected-status expected-content-type-prefix curl-args...
  local name=$1 want=$2 ctype=$3; shift 3
  local out; out=$(curl -s -o /tmp/closet-smoke-body -w '%{http_code} %{content_type}' "$@")
  [[ "${out%% *}" == "$want" && "${out#* }" == "$ctype"* ]] || fail "$name: got '$out', want $want $ctype: $(head -c 300 /tmp/closet-smoke-body)"
  echo "  ok: $name -> $out ($(stat -c %s /tmp/closet-smoke-body) bytes)"
}
breakdown() {  # what takes the space inside image $1, MB
  "${ENG[@]}" run --rm "${LIMITS[@]}" "${NOHC[@]}" --user 0 "$1" sh -c '
    SP=$(python3 -c "import sysconfig; print(sysconfig.get_paths()[\"purelib\"])")
    opt=$(du -sm /opt | cut -f1); all=$(du -smx / 2>/dev/null | cut -f1)
    echo "    base (everything outside /opt): $((all - opt)) MB"
    du -sm "$SP"/* /opt/closet-mesh/site-packages/* /opt/closet-mesh/lib 2>/dev/null | sort -rn | head -8 \
      | while read -r mb p; do echo "    $p: $mb MB"; done'
}
declare -A SIZES
for target in $TARGETS; do
  IMAGE=closet-$target
  echo "== $target ($IMAGE)"
  t0=$(date +%s)
  "${ENG[@]}" build "${FORMAT[@]}" --network host "${LIMITS[@]}" --target "$target" \
      --build-arg BASE="$BASE" --build-arg BUILD_BASE="$BUILD_BASE" "${BUILD_ARGS[@]}" \
      -f docker/Dockerfile -t "$IMAGE" . >"/tmp/closet-smoke-build-$target.log" 2>&1 \
    || { tail -30 "/tmp/closet-smoke-build-$target.log"; fail "build $target"; }
  echo "  build: $(( $(date +%s) - t0 )) s"
  SIZE=$("${ENG[@]}" image inspect "$IMAGE" --format '{{.Size}}')
  SIZES[$target]=$SIZE
  echo "  image: $(( SIZE / 1000000 )) MB ($SIZE bytes)"
  [[ "${BREAKDOWN:-1}" == 1 ]] && breakdown "$IMAGE"

  start=$(date +%s.%N)
  "${ENG[@]}" run -d --name "$NAME" --network host "${LIMITS[@]}" "${NOHC[@]}" "$IMAGE" \
      closet serve --host 127.0.0.1 --port "$PORT" >/dev/null
  URL=http://127.0.0.1:$PORT
  code=000
  for _ in $(seq 1 600); do
    code=$(curl -s -o /dev/null -w '%{http_code}' "$URL/readyz" || true)
    [[ "$code" == 200 ]] && break
    [[ $("${ENG[@]}" inspect -f '{{.State.Running}}' "$NAME" 2>/dev/null) == true ]] || fail "container exited"
    sleep 0.1
  done
  [[ "$code" == 200 ]] || fail "not ready after 60 s"
  echo "  cold start to ready: $(python3 -c "import time; print(round(time.time() - $start, 1))") s"

  OUTFIT=$(curl -s "$URL/v1/outfits" | python3 -c "import json,sys; print(json.load(sys.stdin)['outfits'][0]['name'])")
  C="$URL/v1/outfits/$OUTFIT/clothe"
  check readiness 200 application/json "$URL/readyz"
  check clothe 200 application/x-npz -X POST "$C?num_points=20000" -H 'content-type: application/json' -d '{"pose": {"global_orient": [0, 0.5, 0]}}'
  check bad-request 422 application/json -X POST "$C" -H 'content-type: application/json' -d '{"pose": {"transl": [1e400, 0, 0]}}'
  if [[ "$target" == serve-mesh ]]; then
    check mesh 200 application/x-ply -X POST "$C?output=mesh" -H 'content-type: application/json' -d '{"pose": {"global_orient": [0, 0.5, 0]}}'
    head -c 400 /tmp/closet-smoke-body | grep -aq '^element face [1-9]' || fail "mesh: no faces in the PLY header"
  else
    check mesh 501 application/json -X POST "$C?output=mesh" -H 'content-type: application/json' -d '{"pose": {}}'
    grep -q mesh_unavailable /tmp/closet-smoke-body || fail "mesh: not the documented 501"
  fi
  check head-healthz 200 application/json -I "$URL/healthz"

  "${ENG[@]}" stop -t 30 "$NAME" >/dev/null   # SIGTERM, then waits
  rc=$("${ENG[@]}" inspect -f '{{.State.ExitCode}}' "$NAME")
  "${ENG[@]}" rm "$NAME" >/dev/null
  [[ "$rc" == 0 ]] || fail "exit status $rc after SIGTERM"
  echo "  ok: SIGTERM -> exit 0"
done
for target in $TARGETS; do echo "size $target: $(( SIZES[$target] / 1000000 )) MB (${SIZES[$target]} bytes)"; done
echo "PASS"
