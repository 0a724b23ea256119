# Two replicas of the service behind one port, the tested example of docs/deploy.md:
#   podman-compose -f docker/compose.yaml up -d        (or: docker compose -f docker/compose.yaml up -d)
#   curl -si localhost:8000/readyz                      (X-Closet-Upstream: the replica that answered)
# - closet-1, closet-2: the serve-mesh image (docker/Dockerfile), each with the image's health check (/readyz),
#   CPU and memory limits sized for one worker (a 50,000-point pose takes ~0.2 GB while it runs)
# - lb: nginx (docker/lb.Dockerfile, docker/nginx.conf) on port 8000: clothe and v2 requests round robin over
#   both, /v1/jobs to closet-1 only: it owns the job storage (a volume); closet-2 serves no jobs. Never give two
#   replicas one jobs folder: the second answers 503 on every job route (docs/deploy.md)
# - CLOSET_BASE / CLOSET_BUILD_BASE: another base (docker/smoke.sh's local Debian base where no registry is
#   reachable); DEBIAN_MIRROR and PIP_INDEX_URL: this machine's mirrors, when it has them
# Extra bundles: mount a folder of bundle folders read-only at /bundles on both replicas and set
# CLOSET_BUNDLES: /opt/closet/lib/python3.11/site-packages/closet/export/default:/bundles
x-closet: &closet
  image: closet-serve-mesh
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: serve-mesh
    args:
      BASE: ${CLOSET_BASE:-python:3.11-slim}
      BUILD_BASE: ${CLOSET_BUILD_BASE:-python:3.11-slim}
      PIP_INDEX_URL: ${PIP_INDEX_URL:-}
      DEBIAN_MIRROR: ${DEBIAN_MIRROR:-}
  stop_signal: SIGTERM
  stop_grace_period: 40s          # above the service's shutdown_timeout_s (30 s)
  ulimits:
    nofile: {soft: 1000, hard: 1000}
    nproc: {soft: 1000, hard: 1000}
  deploy:
    resources:
      limits:
        cpus: "2"
        memory: 2g
  healthcheck:
    test: ["CMD", "python3", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz').status == 200 else 1)"]
    interval: 30s
    timeout: 5s
    start_period: 60s
    retries: 3
services:
  closet-1:
    <<: *closet
    environment:
      CLOSET_JOBS_DIR: /data/jobs
    volumes:
      - closet-jobs:/data
  closet-2:
    <<: *closet
    environment:
      CLOSET_JOBS_ENABLED: "false"
  lb:
    image: closet-lb
    build:
      context: ..
      dockerfile: docker/lb.Dockerfile
      args:
        BASE: ${CLOSET_BASE:-python:3.11-slim}
        DEBIAN_MIRROR: ${DEBIAN_MIRROR:-}
    ports:
      - "8000:8000"
    depends_on:
      - closet-1
      - closet-2
    ulimits:
      nofile: {soft: 1000, hard: 1000}
      nproc: {soft: 1000, hard: 1000}
volumes:
  closet-jobs: {}
