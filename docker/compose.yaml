# podman compose -f docker/compose.yaml up   (or docker compose): the serving image with
#  - a volume for extra bundles (./bundles: put bundle folders there; the committed default outfit is served too)
#  - a volume for animation job storage (/data/jobs)
#  - CPU and memory limits sized for one worker (a 50,000-point pose takes ~0.2 GB while it runs)
#  - the image's health check (/readyz)
services:
  closet:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE: python:3.11-slim
    image: closet-serve
    ports:
      - "8000:8000"
    environment:
      # the default outfit inside the image, then every bundle folder in the mounted volume
      CLOSET_BUNDLES: /opt/closet/lib/python3.11/site-packages/closet/export/default:/bundles
      CLOSET_JOBS_DIR: /data/jobs
    volumes:
      - ./bundles:/bundles:ro
      - closet-data:/data
    stop_signal: SIGTERM
    stop_grace_period: 40s        # above the service's shutdown_timeout_s (30 s)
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
volumes:
  closet-data: {}
