# planshift service image.
#   docker build -f docker/Dockerfile -t planshift .        (from the repository root)
#   docker run -p 127.0.0.1:8000:8000 -v planshift-data:/data planshift
# BASE_IMAGE must provide python3 (>= 3.11) with venv; the same image is used for both stages so that the
# virtual environment built in the first one runs unchanged in the second.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
RUN python3 -m venv /opt/planshift
# Dependencies first, from pyproject.toml alone (empty package stubs), so that this layer is reused
# when only the code changes.  Binary wheels: nothing is compiled, no compiler is needed or left.
COPY pyproject.toml README.md ./
RUN mkdir -p planshift service clients/planshift_client \
    && touch planshift/__init__.py service/__init__.py clients/planshift_client/__init__.py \
    && /opt/planshift/bin/python -m pip install --no-cache-dir --only-binary=:all: --upgrade pip \
    && /opt/planshift/bin/python -m pip install --no-cache-dir --prefer-binary . \
    && rm -rf planshift service clients build ./*.egg-info
COPY planshift ./planshift
COPY service ./service
COPY clients ./clients
RUN /opt/planshift/bin/python -m pip install --no-cache-dir --no-deps . \
    && /opt/planshift/bin/python -m pip uninstall --yes pip \
    && find /opt/planshift -name '__pycache__' -type d -prune -exec rm -rf {} +

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="planshift" \
      org.opencontainers.image.description="planshift service: learn planning spaces from motion, plan through mode transitions"
ENV PATH=/opt/planshift/bin:${PATH} \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PLANSHIFT_DATA_DIR=/data \
    MPLCONFIGDIR=/tmp/matplotlib
# dartpy links libGL and libX11 (for its OpenSceneGraph viewer, which the service never opens): they must
# be present for the import to load.  Versions are not pinned because BASE_IMAGE varies (python:3.11-slim,
# a local bookworm); Debian stable's security updates are the pin.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libx11-6 \
    && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 planshift \
    && useradd --system --uid 10001 --gid planshift --home-dir /data --no-create-home --shell /usr/sbin/nologin planshift \
    && mkdir -p /data \
    && chown planshift:planshift /data
COPY --from=build /opt/planshift /opt/planshift
USER 10001:10001
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
STOPSIGNAL SIGTERM
CMD ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
