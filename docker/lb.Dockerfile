# The load balancer of docker/compose.yaml: nginx from the base's own Debian packages, with docker/nginx.conf
# (round robin over the replicas, jobs to the one that owns the job storage). The same base as the service
# (python:3.11-slim by default, a Debian image; docker/smoke.sh's local Debian base where no registry is
# reachable), so one base image serves both; any nginx image with the same nginx.conf does the same job.
ARG BASE=python:3.11-slim
FROM ${BASE}
# DEBIAN_MIRROR: this machine's Debian mirror, passed in (never written here); empty: the base's own sources
ARG DEBIAN_MIRROR=
RUN if [ -n "$DEBIAN_MIRROR" ]; then \
      . /etc/os-release && rm -f /etc/apt/sources.list.d/*.sources /etc/apt/sources.list.d/*.list \
      && echo "deb $DEBIAN_MIRROR $VERSION_CODENAME main" > /etc/apt/sources.list; fi \
 && apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends nginx > /dev/null \
 && rm -rf /var/lib/apt/lists/* /etc/nginx/sites-enabled/* \
 && ln -sf /dev/stdout /var/log/nginx/access.log && ln -sf /dev/stderr /var/log/nginx/error.log
COPY docker/nginx.conf /etc/nginx/nginx.conf
EXPOSE 8000
STOPSIGNAL SIGQUIT
CMD ["nginx", "-g", "daemon off;"]
