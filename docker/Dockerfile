# syntax=docker/dockerfile:1
# Multi-stage build of the funnel-certify service (also used for the Dask scheduler/workers,
# which must import the same `certify` code), with the PostgreSQL store's driver (psycopg).
# Build from the repository root:
#   docker build -f docker/Dockerfile -t funnel-certify .

# ---- build stage: wheels for the package and its locked dependencies -------------------------
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# Every distribution requirements.lock pins, checked against its hashes (tools/lock.sh writes
# it; one lock for all installs, so the dev tools are fetched here too but never installed).
COPY requirements.lock ./
RUN python -m pip wheel --require-hashes --no-deps --wheel-dir /wheels -r requirements.lock \
 && python -m pip install --no-index --find-links=/wheels setuptools wheel
COPY pyproject.toml README.md ./
COPY certify ./certify
COPY service ./service
# The package, built with the locked setuptools and without resolving anything.
RUN python -m pip wheel --no-deps --no-build-isolation --wheel-dir /wheels . \
 && cd /wheels && sha256sum ./*.whl > /wheels.sha256

# ---- final stage: runtime only, no compilers, no dev/test tools -----------------------------
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    CERTIFY_DATA_DIR=/data
# The digests of the wheels first: a builder that leaves bind mounts out of its cache key (buildah
# does) would otherwise reuse the install layer of an older build of the same instructions.
COPY --from=build /wheels.sha256 /usr/local/share/funnel-certify-wheels.sha256
# --no-index: the runtime and its extras resolve among the locked wheels only, so the image gets
# exactly the lock's versions of what it needs and none of the dev tools.
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    python -m pip install --no-index --find-links=/wheels "funnel-certify[dask,postgres]" \
 && useradd --system --uid 10001 --create-home --home-dir /home/certify certify \
 && mkdir -p /data && chown certify:certify /data && chmod 0700 /data
USER certify
WORKDIR /home/certify
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
ENTRYPOINT ["certify"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
