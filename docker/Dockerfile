# The console image: the console, the simulator and the device emulator (one image, two services
# in compose.yaml). Builds on the official python:3.12-slim or on the local Debian stand-in that
# docker/make-standin-base.sh tags with that name where no registry can be reached. Build from
# the repository root with host networking (pip and the npm registry are reached from inside):
#   docker build --network=host -f docker/Dockerfile -t piezo-vcm-console .
ARG BASE=python:3.12-slim

# The browser console's plotting library (uPlot), as locked in frontend/package-lock.json and
# checked against its sha512; the base images have no node, so a small Python fetcher unpacks it.
FROM ${BASE} AS frontend
ARG NPM_REGISTRY=https://registry.npmjs.org
COPY frontend/package-lock.json docker/fetch_npm.py /build/
RUN python3 /build/fetch_npm.py /build/package-lock.json /build/node_modules "${NPM_REGISTRY}"

FROM ${BASE}
# PIEZO_CONSOLE_PORT is the port the health check asks; compose.yaml sets it with --port.
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/var/cache/piezo-console/numba \
    MPLCONFIGDIR=/var/cache/piezo-console/matplotlib \
    PIEZO_CONSOLE_PORT=8000
RUN python3 -m venv /opt/venv \
    && useradd --system --uid 10001 --user-group --home-dir /app --no-create-home console \
    && mkdir -p /app /data /var/cache/piezo-console/numba /var/cache/piezo-console/matplotlib \
    && chown console:console /data /var/cache/piezo-console /var/cache/piezo-console/*
WORKDIR /app

# The runtime dependencies first (pyproject.toml alone, with empty packages and an empty
# README), so that a change to the sources or the README does not reinstall them (a minute).
# No dev extras.
COPY pyproject.toml ./
RUN mkdir sim backend && touch README.md sim/__init__.py backend/__init__.py \
    && pip install --quiet -e . \
    && rm -rf sim backend

COPY sim sim
COPY backend backend
COPY frontend/index.html frontend/index.html
COPY frontend/src frontend/src
COPY --from=frontend /build/node_modules frontend/node_modules

USER console
# Compile the simulator's numba kernels into the (writable) cache now, not at the first start.
RUN piezo-console scenario moves --targets 20 --window-s 0.3 >/dev/null

VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=5s --timeout=4s --start-period=60s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('PIEZO_CONSOLE_PORT', '8000') + '/api/v1/health', timeout=3)"]
CMD ["piezo-console", "serve", "--host", "127.0.0.1", "--port", "8000", "--data-dir", "/data"]
