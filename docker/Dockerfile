# planshift service image.
#   docker build -f docker/Dockerfile -t planshift .        (from the repository root)
#   docker run -p 127.0.0.1:8000:8000 -v planshift-data:/data planshift
# BASE_IMAGE must provide python3 (>= 3.11) with venv; the same image is used for both stages so that the
# virtual environment built in the first one runs unchanged in the second.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# labels every layer of this stage, so that docker/check.sh can remove them afterwards
LABEL planshift.stage=build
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
COPY docker/slim.py /tmp/slim.py
# Not the editable install of `make`: a plain one, then pip and setuptools go (the service installs
# nothing at run time) and slim.py removes what the service never loads (see its docstring).
RUN /opt/planshift/bin/python -m pip install --no-cache-dir --no-deps . \
    && /opt/planshift/bin/python -m pip uninstall --yes pip setuptools \
    && /opt/planshift/bin/python /tmp/slim.py /opt/planshift \
    && rm -rf /opt/planshift/share /tmp/slim.py
# dartpy links libGL.so.1 and libX11 (for its OpenSceneGraph viewer, which the service never opens), so
# the import needs the GL dispatch libraries and libX11 -- but never a GL driver or an X server.
# `apt-get install libgl1` would bring Mesa's GLX and DRI drivers and LLVM with them (~150 MB), and apt
# in the final stage leaves its caches (~80 MB): the packages are unpacked here instead and only their
# libraries copied into the final stage.  Versions are not pinned because BASE_IMAGE varies
# (python:3.11-slim, a local bookworm); Debian stable's security updates are the pin.
# hadolint ignore=DL3003,DL3008
RUN apt-get update \
    && mkdir -p /tmp/gl /opt/gl \
    && cd /tmp/gl \
    && apt-get download libgl1 libglx0 libglvnd0 libx11-6 libxcb1 libxau6 libxdmcp6 libbsd0 \
    && for deb in ./*.deb; do dpkg-deb -x "$deb" /opt/gl; done \
    && rm -rf /opt/gl/usr/share /tmp/gl /var/lib/apt/lists/*

FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="planshift" \
      org.opencontainers.image.description="planshift service: learn planning spaces from motion, plan through mode transitions"
ENV PATH=/opt/planshift/bin:${PATH} \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PLANSHIFT_DATA_DIR=/data \
    MPLCONFIGDIR=/tmp/matplotlib
# the GL dispatch libraries and libX11 (see the build stage): files only, no package manager run here
COPY --from=build /opt/gl/usr/lib/ /usr/lib/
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
