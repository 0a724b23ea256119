# CloSET serving images, two targets from one file (Docker or podman; no registry or mirror address in here):
#   serve       points only: onnxruntime + numpy, no torch, no scipy     --target serve
#   serve-mesh  serve plus output=mesh (open3d-cpu's Poisson, scipy.sparse for trimesh), built on top of serve's
#               layers                                                    --target serve-mesh (the default)
#   podman build -f docker/Dockerfile --target serve -t closet-serve .          (FROM python:3.11-slim)
#   docker build -f docker/Dockerfile --target serve-mesh -t closet-serve-mesh .
# Package mirrors come from the machine that builds, never from this file (docker/smoke.sh reads them from
# pip's and apt's configuration and passes them in): build args PIP_INDEX_URL, PIP_EXTRA_INDEX_URL,
# PIP_TRUSTED_HOST, DEBIAN_MIRROR (serve-mesh's build stage only), and the optional secret `pip-cert`
# (--secret id=pip-cert,src=CA.pem: a CA bundle for a TLS-intercepting proxy; never stored in an image).
# Where no registry is reachable, BASE (and BUILD_BASE, with pip and venv) name a local Debian base
# (docker/smoke.sh builds one with debootstrap).
ARG BASE=python:3.11-slim
ARG BUILD_BASE=${BASE}

# ---- build: the serving virtual environment, /opt/closet ----------------------------------------------------
FROM ${BUILD_BASE} AS build
ARG PIP_INDEX_URL=
ARG PIP_EXTRA_INDEX_URL=
ARG PIP_TRUSTED_HOST=
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
# pip-env: the mirror build args and the CA secret as pip's environment, unset where empty
RUN printf '%s\n' '[ -n "$PIP_INDEX_URL" ] || unset PIP_INDEX_URL' '[ -n "$PIP_EXTRA_INDEX_URL" ] || unset PIP_EXTRA_INDEX_URL' \
      '[ -n "$PIP_TRUSTED_HOST" ] || unset PIP_TRUSTED_HOST' \
      'if [ -s /run/secrets/pip-cert ]; then export PIP_CERT=/run/secrets/pip-cert; fi' > /usr/local/bin/pip-env \
 && python3 -m venv /opt/closet
COPY docker/requirements-serve.txt docker/requirements-serve.txt
RUN --mount=type=secret,id=pip-cert . /usr/local/bin/pip-env && /opt/closet/bin/pip install -q -r docker/requirements-serve.txt
COPY pyproject.toml README.md ./
COPY model model
COPY export export
COPY service service
COPY cli cli
COPY animation animation
# the package without its declared dependencies (torch is an extra; scipy is not needed to serve)
RUN --mount=type=secret,id=pip-cert . /usr/local/bin/pip-env && /opt/closet/bin/pip install -q --no-deps . \
 && SP=$(/opt/closet/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
 # what the serving path never imports: onnxruntime's protobuf and flatbuffers (its model tools), typer's rich
 # help formatting (plain help without it), the test suites, numpy's distutils (f2py stays: scipy imports it)
 && /opt/closet/bin/pip uninstall -y -q protobuf flatbuffers rich pygments markdown-it-py mdurl \
 && rm -rf "$SP"/numpy/tests "$SP"/numpy/*/tests "$SP"/numpy/*/*/tests "$SP"/numpy/distutils "$SP"/numpy/_pyinstaller \
           "$SP"/onnxruntime/tools "$SP"/onnxruntime/transformers "$SP"/onnxruntime/quantization "$SP"/onnxruntime/datasets \
 # onnxruntime's C API library (35 MB): the Python module links the runtime statically and never loads it
 && rm -f "$SP"/onnxruntime/capi/libonnxruntime.so.* \
 && /opt/closet/bin/pip uninstall -y -q pip setuptools wheel 2>/dev/null; \
    /opt/closet/bin/python -c "import closet.service.app, closet.service.jobs, closet.animation, closet.cli.main, onnxruntime, importlib.util, sys; assert 'torch' not in sys.modules and importlib.util.find_spec('scipy') is None" \
 && /opt/closet/bin/closet serve --help > /dev/null

# ---- build-mesh: open3d-cpu and scipy in /opt/closet-mesh (a separate folder, so serve-mesh adds one layer) --
FROM build AS build-mesh
ARG PIP_INDEX_URL=
ARG PIP_EXTRA_INDEX_URL=
ARG PIP_TRUSTED_HOST=
ARG DEBIAN_MIRROR=
COPY docker/requirements-mesh.txt docker/requirements-mesh.txt
# open3d-cpu without its declared dependencies: dash, plotly, flask, nbformat and ipywidgets (about 150 MB) only
# serve its Jupyter and plotly viewers; its visualization package imports plotly, so that import is made
# optional (docker/patch_open3d.py). What Poisson meshing never loads goes: the TensorFlow and PyTorch ops, GUI resources, Open3D-ML,
# the examples and notebook extensions; of scipy, what trimesh's connected components and vertex normals use
# (sparse, csgraph and what they import) stays.
COPY docker/patch_open3d.py docker/patch_open3d.py
RUN --mount=type=secret,id=pip-cert . /usr/local/bin/pip-env \
 && /opt/closet/bin/python -m ensurepip > /dev/null && /opt/closet/bin/python -m pip install -q --no-deps \
      --target /opt/closet-mesh/site-packages -r docker/requirements-mesh.txt \
 && rm -rf /opt/closet-mesh/site-packages/bin /opt/closet-mesh/site-packages/etc /opt/closet-mesh/site-packages/share \
 && /opt/closet/bin/python docker/patch_open3d.py /opt/closet-mesh/site-packages
RUN M=/opt/closet-mesh/site-packages \
 && rm -rf "$M"/open3d/open3d_tf_ops.so "$M"/open3d/open3d_torch_ops.so "$M"/open3d/resources "$M"/open3d/examples \
           "$M"/open3d/_ml3d "$M"/open3d/ml/tf "$M"/open3d/ml/torch "$M"/open3d/nbextension "$M"/open3d/labextension \
           "$M"/open3d/tools "$M"/open3d/agent_skills \
 && for d in stats io signal integrate interpolate ndimage optimize fft fftpack cluster odr differentiate datasets misc; do \
      rm -rf "$M/scipy/$d"; done \
 && find "$M"/scipy -type d -name tests -prune -exec rm -rf {} + \
 && SP=$(/opt/closet/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
 && mkdir -p /opt/closet-pth"$SP" && echo /opt/closet-mesh/site-packages > /opt/closet-pth"$SP"/closet-mesh.pth
# the system libraries open3d links and the base lacks (GL/EGL dispatch, X11 client, libusb: none is used by
# Poisson meshing, all are needed to load libOpen3D.so), copied from Debian packages into /opt/closet-mesh/lib
RUN ldconfig -p | awk 'NR > 1 {print $1}' | sort -u > /tmp/base-libs \
 && if [ -n "$DEBIAN_MIRROR" ]; then \
      . /etc/os-release && rm -f /etc/apt/sources.list.d/*.sources /etc/apt/sources.list.d/*.list \
      && echo "deb $DEBIAN_MIRROR $VERSION_CODENAME main" > /etc/apt/sources.list; fi \
 && apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
      libegl1 libgl1 libx11-6 libudev1 libusb-1.0-0 libidn2-0 > /dev/null \
 && mkdir -p /opt/closet-mesh/lib \
 && ldd /opt/closet-mesh/site-packages/open3d/libOpen3D.so.* | awk '$2 == "=>" && $3 ~ /^\// && $3 !~ /^\/opt\// {print $1, $3}' \
    | while read -r so path; do grep -qxF "$so" /tmp/base-libs || cp -L "$path" /opt/closet-mesh/lib/; done \
 && ls /opt/closet-mesh/lib

# ---- serve: the runtime, the base plus one virtual environment --------------------------------------------
FROM ${BASE} AS serve
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PATH=/opt/closet/bin:$PATH CLOSET_JOBS_DIR=/data/jobs
COPY --from=build /opt/closet /opt/closet
# extra bundles (mount them here; every bundle folder below is served) and job storage
RUN mkdir -p /bundles /data && chown 65534:65534 /data
USER 65534:65534
WORKDIR /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s CMD python3 -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz').status == 200 else 1)"
CMD ["closet", "serve", "--host", "0.0.0.0", "--port", "8000"]

# ---- serve-mesh: serve plus output=mesh -------------------------------------------------------------------
FROM serve AS serve-mesh
USER 0
COPY --from=build-mesh /opt/closet-mesh /opt/closet-mesh
COPY --from=build-mesh /opt/closet-pth/ /
# the libraries in the linker's cache; the mesh path end to end (Poisson, largest component, every mesh codec)
RUN echo /opt/closet-mesh/lib > /etc/ld.so.conf.d/closet-mesh.conf && ldconfig \
 && python3 -c "import numpy as np; from closet.service import meshing; from closet.service.codecs import encode_mesh; \
p = np.random.default_rng(0).normal(size=(4000, 3)); p /= np.linalg.norm(p, axis=1, keepdims=True); \
v, f, n = meshing.reconstruct(p, p, depth=6); assert len(f) > 1000, len(f); \
[encode_mesh(fmt, v, f, n) for fmt in ('ply', 'glb', 'obj', 'npz')]"
USER 65534:65534
