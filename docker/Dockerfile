# CloSET serving image: onnxruntime + numpy, no torch, no build tools; two stages, the second holds only the
# base and one virtual environment.
# Real users:   podman build -f docker/Dockerfile -t closet-serve .            (FROM python:3.11-slim)
# Offline here: docker/smoke.sh builds a local Debian base and passes it as --build-arg BASE=...
ARG BASE=python:3.11-slim
# the build stage needs pip and venv; the runtime base need not have them (docker/smoke.sh passes one without)
ARG BUILD_BASE=${BASE}

FROM ${BUILD_BASE} AS build
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
RUN python3 -m venv /opt/closet
COPY docker/requirements-serve.txt docker/requirements-serve.txt
RUN /opt/closet/bin/pip install -r docker/requirements-serve.txt
COPY pyproject.toml README.md ./
COPY model model
COPY export export
COPY service service
COPY cli cli
# the package without its training dependencies (torch and friends): the serving path never imports them
RUN /opt/closet/bin/pip install --no-deps . \
 # what the serving path never imports: onnxruntime's optional tool dependencies, test suites, pip itself
 && /opt/closet/bin/pip uninstall -y -q sympy mpmath coloredlogs humanfriendly flatbuffers protobuf \
 && SP=$(/opt/closet/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
 && rm -rf "$SP"/numpy/*/tests "$SP"/numpy/tests "$SP"/numpy/_core/tests "$SP"/scipy/*/tests "$SP"/scipy/*/*/tests \
           "$SP"/onnxruntime/tools "$SP"/onnxruntime/transformers "$SP"/onnxruntime/quantization \
 # scipy: only scipy.spatial.transform (pose sequences) and what it imports are used; the check below fails
 # the build if the serving or jobs path imports a removed subpackage
 && for d in stats optimize io signal integrate interpolate ndimage odr cluster datasets differentiate misc fftpack; do \
      rm -rf "$SP/scipy/$d"; done \
 && /opt/closet/bin/pip uninstall -y -q pip setuptools wheel 2>/dev/null; \
    /opt/closet/bin/python -c "import closet.service.app, closet.service.jobs, closet.service.animation, closet.cli.main, onnxruntime, sys; from scipy.spatial.transform import Rotation, Slerp; assert 'torch' not in sys.modules" \
 && /opt/closet/bin/closet serve --help > /dev/null

FROM ${BASE}
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PATH=/opt/closet/bin:$PATH CLOSET_JOBS_DIR=/data/jobs
COPY --from=build /opt/closet /opt/closet
# extra bundles (mount them here; every bundle folder below is served) and job storage
RUN mkdir -p /bundles /data && chown 65534:65534 /data
USER 65534:65534
WORKDIR /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s CMD python3 -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz').status == 200 else 1)"
CMD ["closet", "serve", "--host", "0.0.0.0", "--port", "8000"]
