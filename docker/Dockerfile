# CloSET serving image: onnxruntime + numpy, no torch.
# Real users:   podman build -f docker/Dockerfile -t closet-serve .            (FROM python:3.11-slim)
# Offline here: see docker/README.md (a local Debian base image, passed as --build-arg BASE=...)
ARG BASE=python:3.11-slim
FROM ${BASE}
# Debian's own python3 (the offline base) needs this for pip; harmless on python:3.11-slim
ARG PIP_BREAK_SYSTEM_PACKAGES=1
ENV PIP_BREAK_SYSTEM_PACKAGES=${PIP_BREAK_SYSTEM_PACKAGES}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# the serving dependencies only (the package itself is installed without its training dependencies)
COPY docker/requirements-serve.txt /app/docker/requirements-serve.txt
RUN python3 -m pip install -r docker/requirements-serve.txt

COPY pyproject.toml README.md /app/
COPY model /app/model
COPY export /app/export
COPY service /app/service
COPY cli /app/cli
RUN python3 -m pip install --no-deps . && python3 -c "import closet.service.app, sys; assert 'torch' not in sys.modules"

USER 65534:65534
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s CMD python3 -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz').status == 200 else 1)"
CMD ["closet", "serve", "--host", "0.0.0.0", "--port", "8000"]
