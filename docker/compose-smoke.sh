#!/usr/bin/env bash
# docker/compose.yaml's test: two replicas behind one port.
#   1. the load balancer's image (docker/lb.Dockerfile) on the same base as the service, unless it exists
#   2. `compose up -d` (podman-compose, else docker compose) with the closet-serve-mesh image docker/smoke.sh built
#   3. through the one port: ready, then clothe requests until both replicas have answered (X-Closet-Upstream),
#      a mesh request, /v1/jobs answered by the replica that owns the job storage
#   4. `compose down` (the job volume stays: `down -v` drops it)
# Usage: bash docker/smoke.sh && bash docker/compose-smoke.sh
#        CLOSET_BASE=<runtime base> (default: the local Debian base when it exists, else python:3.11-slim)
#        COMPOSE="podman-compose" or "docker compose"; LB_PORT (default 8000, compose.yaml's published port)
set -euo pipefail
cd "$(dirname "$0")/.."
ENGINE=${ENGINE:-$(command -v podman >/dev/null && echo podman || echo docker)}
if [[ -z "${COMPOSE:-}" ]]; then
  if command -v podman-compose >/dev/null; then COMPOSE=podman-compose; else COMPOSE="docker compose"; fi
fi
read -r -a COMPOSE_CMD <<< "$COMPOSE"
PORT=${LB_PORT:-8000}
URL=http://127.0.0.1:$PORT
if [[ -z "${CLOSET_BASE:-}" ]]; then
  if "$ENGINE" image inspect localhost/debian-min-runtime:bookworm >/dev/null 2>&1; then
    export CLOSET_BASE=localhost/debian-min-runtime:bookworm CLOSET_BUILD_BASE=localhost/debian-min:bookworm
  else
    export CLOSET_BASE=python:3.11-slim
  fi
fi
# this machine's Debian mirror for the balancer's apt step (as docker/smoke.sh reads it; none: the base's own)
if [[ -z "${DEBIAN_MIRROR:-}" ]]; then
  DEBIAN_MIRROR=$(cat /etc/apt/sources.list.d/*.sources 2>/dev/null | awk '/^URIs:/ {print $2; exit}')
  [[ -n "$DEBIAN_MIRROR" ]] || DEBIAN_MIRROR=$(cat /etc/apt/sources.list 2>/dev/null | awk '$1 == "deb" {print $2; exit}')
  export DEBIAN_MIRROR
fi
"$ENGINE" image inspect closet-serve-mesh >/dev/null 2>&1 || { echo "FAIL: no closet-serve-mesh image: run docker/smoke.sh first" >&2; exit 1; }
if ! "$ENGINE" image inspect closet-lb >/dev/null 2>&1; then
  LIMITS=(); [[ "$ENGINE" == podman ]] && LIMITS=(--ulimit nofile=1000:1000 --ulimit nproc=1000:1000)
  "$ENGINE" build --network host "${LIMITS[@]}" --build-arg BASE="$CLOSET_BASE" --build-arg DEBIAN_MIRROR="$DEBIAN_MIRROR" \
      -f docker/lb.Dockerfile -t closet-lb . > /tmp/closet-lb-build.log 2>&1 || { tail -20 /tmp/closet-lb-build.log; exit 1; }
fi
down() { "${COMPOSE_CMD[@]}" -f docker/compose.yaml down >/dev/null 2>&1 || true; }
fail() { echo "FAIL: $*" >&2; "${COMPOSE_CMD[@]}" -f docker/compose.yaml logs 2>&1 | tail -30 >&2 || true; down; exit 1; }
trap down EXIT

start=$(date +%s.%N)
"${COMPOSE_CMD[@]}" -f docker/compose.yaml up -d > /tmp/closet-compose-up.log 2>&1 || { tail -20 /tmp/closet-compose-up.log; fail "compose up"; }
# ready through the balancer: both replicas, each answering /readyz with 200 (nginx skips one that is not)
declare -A SEEN
for _ in $(seq 1 900); do
  hdr=$(curl -s -o /dev/null -D - "$URL/readyz" 2>/dev/null || true)
  if [[ "$hdr" == "HTTP/1.1 200"* ]]; then
    up=$(echo "$hdr" | tr -d '\r' | awk -F': ' 'tolower($1) == "x-closet-upstream" {print $2}')
    SEEN[$up]=1
    (( ${#SEEN[@]} >= 2 )) && break
  fi
  sleep 0.2
done
(( ${#SEEN[@]} >= 2 )) || fail "not both replicas ready through port $PORT after 180 s (seen: ${!SEEN[*]})"
echo "both replicas ready through :$PORT after $(python3 -c "import time; print(round(time.time() - $start, 1))") s: ${!SEEN[*]}"

OUTFIT=$(curl -s "$URL/v1/outfits" | python3 -c "import json,sys; print(json.load(sys.stdin)['outfits'][0]['name'])")
declare -A BY
for i in $(seq 1 8); do
  out=$(curl -s -o /tmp/closet-compose-body -D - -X POST "$URL/v1/outfits/$OUTFIT/clothe?num_points=5000" \
        -H 'content-type: application/json' -d "{\"pose\": {\"global_orient\": [0, 0.$i, 0]}}" | tr -d '\r')
  [[ "$out" == "HTTP/1.1 200"* ]] || fail "clothe $i: $(echo "$out" | head -1)"
  up=$(echo "$out" | awk -F': ' 'tolower($1) == "x-closet-upstream" {print $2}')
  BY[$up]=$(( ${BY[$up]:-0} + 1 ))
done
(( ${#BY[@]} == 2 )) || fail "8 clothe requests went to ${#BY[@]} replica(s): ${!BY[*]}"
for up in "${!BY[@]}"; do echo "  clothe: ${BY[$up]} of 8 answered by $up"; done
code=$(curl -s -o /tmp/closet-compose-body -w '%{http_code} %{content_type}' -X POST "$URL/v1/outfits/$OUTFIT/clothe?output=mesh" \
       -H 'content-type: application/json' -d '{"pose": {}}')
[[ "$code" == "200 application/x-ply"* ]] || fail "mesh: $code"
echo "  mesh: $code ($(stat -c %s /tmp/closet-compose-body) bytes)"
# the jobs API: always the owner (closet-1), never the replica without jobs
JOBS=$("$ENGINE" inspect -f '{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}' docker_closet-1_1 2>/dev/null || true)
declare -A JBY
for _ in 1 2 3 4; do
  out=$(curl -s -o /dev/null -D - "$URL/v1/jobs" | tr -d '\r')
  [[ "$out" == "HTTP/1.1 200"* ]] || fail "GET /v1/jobs: $(echo "$out" | head -1)"
  JBY[$(echo "$out" | awk -F': ' 'tolower($1) == "x-closet-upstream" {print $2}')]=1
done
(( ${#JBY[@]} == 1 )) || fail "/v1/jobs answered by ${#JBY[@]} replicas: ${!JBY[*]}"
[[ -z "$JOBS" || "${!JBY[*]}" == "$JOBS:8000" ]] || fail "/v1/jobs answered by ${!JBY[*]}, not closet-1 ($JOBS)"
echo "  jobs: 4 of 4 answered by ${!JBY[*]} (closet-1${JOBS:+, $JOBS})"
echo "PASS"
