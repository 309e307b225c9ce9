# syntax=docker/dockerfile:1
# nerdf edge image: nerdf-serve over the torch-free runtime (numpy, onnxruntime, OpenImageIO).
#
#   docker build -t nerdf-serve .
#   docker run --rm -p 127.0.0.1:8080:8080 -v "$PWD/runs/scene:/models:ro" nerdf-serve
#
# The model is read from /models/scene.onnx: mount a folder holding it at /models (read-only is
# enough). Inside the container the server must bind 0.0.0.0 for port publishing to reach it;
# outside a container nerdf-serve binds 127.0.0.1 unless given --host. Publishing the port on
# 127.0.0.1 as above keeps it off other machines; drop the address only behind a proxy you trust.
# Extra arguments after the image name are appended to nerdf-serve's (e.g. --max-concurrency 4).
#
# Both stages use the same base image, so the virtual environment's interpreter link
# (/opt/venv/bin/python -> /usr/local/bin/python3.11) stays valid when it is copied across.
# onnxruntime and OpenImageIO publish manylinux_2_28 wheels for amd64 and arm64, so
# `docker buildx build --platform linux/amd64,linux/arm64 .` needs no compiler.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_INPUT=1
WORKDIR /src
# Only what the wheel is built from (every package-dir pyproject names). app/, train/, export/ and
# bench/ are packaged by pyproject but need torch, which the image does not carry; their modules
# are present and not importable.
COPY pyproject.toml ./
COPY app/ app/
COPY runtime/ runtime/
COPY train/ train/
COPY export/ export/
COPY bench/ bench/
# The runtime dependency set is pyproject's base `dependencies` and nothing else: the project
# wheel is installed without extras, so no torch. tests/test_container.py replays these commands.
RUN python -m venv /opt/venv \
 && /opt/venv/bin/pip wheel --no-cache-dir --no-deps --wheel-dir /wheels . \
 && /opt/venv/bin/pip install --no-cache-dir /wheels/nerdf-*.whl

FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="nerdf-serve" \
      org.opencontainers.image.description="Render a NeRDF model (ONNX) over HTTP" \
      org.opencontainers.image.licenses="Apache-2.0"
COPY --from=builder /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
RUN groupadd --system --gid 10001 nerdf \
 && useradd --system --uid 10001 --gid nerdf --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin nerdf
USER 10001:10001
VOLUME ["/models"]
EXPOSE 8080
# No curl in the slim image: the venv's Python asks /healthz itself.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=4).status == 200 else 1)"]
ENTRYPOINT ["nerdf-serve", "/models/scene.onnx", "--host", "0.0.0.0", "--port", "8080"]
