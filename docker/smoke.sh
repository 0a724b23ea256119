#!/usr/bin/env bash
# Build the serving image and smoke-test it from outside, as a user would:
#   1. a local Debian base image (debootstrap; this project's machines reach no container registry),
#      skipped with BASE=python:3.11-slim or when localhost/debian-min:bookworm exists
#   2. the image (docker/Dockerfile), its size
#   3. run it, time the cold start to /readyz
#   4. from outside: readiness, one clothe request (npz), one bad request (JSON 422), one mesh request
#      (JSON 501 in this image: no open3d), HEAD /healthz
#   5. SIGTERM (podman stop): the container must exit 0
# Usage: bash docker/smoke.sh            (PORT=8765 IMAGE=closet-serve BASE=... to override)
set -euo pipefail
cd "$(dirname "$0")/.."
IMAGE=${IMAGE:-closet-serve}
PORT=${PORT:-8765}
BASE=${BASE:-localhost/debian-min:bookworm}
NAME=closet-smoke-$$
PODMAN=(podman --runtime "${PODMAN_RUNTIME:-runc}")
LIMITS=(--ulimit nofile=1000:1000 --ulimit nproc=1000:1000)
# the Debian mirror this machine's apt uses (DEBIAN_MIRROR overrides): the first URI whose suites include bookworm,
# from deb822 *.sources files or one-line sources.list entries; none is written into this repository
apt_mirror() {
  [[ -n "${DEBIAN_MIRROR:-}" ]] && { echo "$DEBIAN_MIRROR"; return; }
  local f
  for f in /etc/apt/sources.list.d/*.sources; do
    [[ -f "$f" ]] || continue
    awk 'BEGIN{RS=""} /(^|\n)Suites:[^\n]*bookworm([ \n]|$)/ && /(^|\n)Types:[^\n]*deb([ \n]|$)/ {
           if (match($0, /URIs:[ \t]*[^ \t\n]+/)) { u = substr($0, RSTART, RLENGTH); sub(/URIs:[ \t]*/, "", u); print u; exit } }' "$f"
  done | head -1 | grep . && return
  cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null | awk '$1 == "deb" && $3 == "bookworm" {print $2; exit}' | grep .
}
fail() { echo "FAIL: $*" >&2; "${PODMAN[@]}" logs "$NAME" 2>&1 | tail -20 >&2 || true; "${PODMAN[@]}" rm -f "$NAME" >/dev/null 2>&1 || true; exit 1; }

if [[ "$BASE" == localhost/debian-min:bookworm ]] && ! "${PODMAN[@]}" image exists "$BASE"; then
  ROOT=${DEBIAN_ROOT:-/tmp/closet-debian-root}
  if [[ ! -x "$ROOT/usr/bin/python3" ]]; then
    MIRROR=$(apt_mirror) || { echo "FAIL: no bookworm mirror in /etc/apt (set DEBIAN_MIRROR)" >&2; exit 1; }
    debootstrap --variant=minbase --include=python3,python3-pip,python3-venv bookworm "$ROOT" "$MIRROR"
  fi
  # behind a TLS-intercepting proxy pip inside the build needs the host's CA bundle
  cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/certs/" 2>/dev/null || true
  printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' > "$ROOT/etc/pip.conf"
  # what a runtime never reads: apt's package lists and caches, documentation, manuals, locales
  rm -rf "$ROOT"/var/cache/apt/* "$ROOT"/var/lib/apt/lists/* "$ROOT"/usr/share/doc/* "$ROOT"/usr/share/man/* \
         "$ROOT"/usr/share/locale/* "$ROOT"/usr/share/info/*
  tar -C "$ROOT" -c . | "${PODMAN[@]}" import - "$BASE"
fi
BUILD_BASE=${BUILD_BASE:-$BASE}
if [[ "$BASE" == localhost/debian-min:bookworm ]]; then
  # the runtime base: the same root without pip and venv (only the build stage installs packages)
  BUILD_BASE=localhost/debian-min:bookworm
  BASE=localhost/debian-min-runtime:bookworm
  if ! "${PODMAN[@]}" image exists "$BASE"; then
    RT=${DEBIAN_ROOT:-/tmp/closet-debian-root}-runtime
    rm -rf "$RT" && cp -a "${DEBIAN_ROOT:-/tmp/closet-debian-root}" "$RT"
    chroot "$RT" dpkg --purge python3-venv python3.11-venv python3-pip python3-setuptools python3-wheel \
        python3-pip-whl python3-setuptools-whl >/dev/null
    rm -rf "$RT"/var/cache/apt/* "$RT"/var/lib/apt/lists/* "$RT"/etc/pip.conf
    tar -C "$RT" -c . | "${PODMAN[@]}" import - "$BASE"
  fi
fi

t0=$(date +%s)
# --format docker keeps the HEALTHCHECK (the OCI format drops it)
"${PODMAN[@]}" build --format docker --network host "${LIMITS[@]}" --build-arg BASE="$BASE" --build-arg BUILD_BASE="$BUILD_BASE" \
    -f docker/Dockerfile -t "$IMAGE" . >/tmp/closet-smoke-build.log 2>&1 || { tail -30 /tmp/closet-smoke-build.log; fail "build"; }
echo "build: $(( $(date +%s) - t0 )) s"
SIZE=$("${PODMAN[@]}" image inspect "$IMAGE" --format '{{.Size}}')
echo "image: $(( SIZE / 1000000 )) MB ($SIZE bytes)"

start=$(date +%s.%N)
"${PODMAN[@]}" run -d --name "$NAME" --network host "${LIMITS[@]}" "$IMAGE" \
    closet serve --host 127.0.0.1 --port "$PORT" >/dev/null
URL=http://127.0.0.1:$PORT
for _ in $(seq 1 600); do
  code=$(curl -s -o /dev/null -w '%{http_code}' "$URL/readyz" || true)
  [[ "$code" == 200 ]] && break
  "${PODMAN[@]}" container exists "$NAME" && [[ $("${PODMAN[@]}" inspect -f '{{.State.Running}}' "$NAME") == true ]] || fail "container exited"
  sleep 0.1
done
[[ "$code" == 200 ]] || fail "not ready after 60 s"
echo "cold start to ready: $(echo "$(date +%s.%N) - $start" | bc) s"

check() {  # name expected-status expected-content-type-prefix curl-args...
  local name=$1 want=$2 ctype=$3; shift 3
  local out; out=$(curl -s -o /tmp/closet-smoke-body -w '%{http_code} %{content_type}' "$@")
  [[ "${out%% *}" == "$want" && "${out#* }" == "$ctype"* ]] || fail "$name: got '$out', want $want $ctype: $(head -c 300 /tmp/closet-smoke-body)"
  echo "ok: $name -> $out ($(stat -c %s /tmp/closet-smoke-body) bytes)"
}
OUTFIT=$(curl -s "$URL/v1/outfits" | python3 -c "import json,sys; print(json.load(sys.stdin)['outfits'][0]['name'])")
C="$URL/v1/outfits/$OUTFIT/clothe"
check readiness 200 application/json "$URL/readyz"
check clothe 200 application/x-npz -X POST "$C?num_points=20000" -H 'content-type: application/json' -d '{"pose": {"global_orient": [0, 0.5, 0]}}'
check bad-request 422 application/json -X POST "$C" -H 'content-type: application/json' -d '{"pose": {"transl": [1e400, 0, 0]}}'
check mesh 501 application/json -X POST "$C?output=mesh" -H 'content-type: application/json' -d '{"pose": {}}'
grep -q mesh_unavailable /tmp/closet-smoke-body || fail "mesh: not the documented 501"
check head-healthz 200 application/json -I "$URL/healthz"

"${PODMAN[@]}" stop -t 30 "$NAME" >/dev/null   # SIGTERM, then waits
rc=$("${PODMAN[@]}" inspect -f '{{.State.ExitCode}}' "$NAME")
"${PODMAN[@]}" rm "$NAME" >/dev/null
[[ "$rc" == 0 ]] || fail "exit status $rc after SIGTERM"
echo "ok: SIGTERM -> exit 0"
echo "PASS"
