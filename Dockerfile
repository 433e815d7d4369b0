# The etpo services (sensor, observer, router, design tools) and the Rerun web viewer, one image.
#
#   docker build -t etpo:local .
#   docker run --rm etpo:local --help
#
# The project is installed exactly as the tests install it: `pip install .` from pyproject.toml,
# with the same pinned dependency ranges; the only other package is Debian's openssl.
# docker-compose.yml builds this image and runs each service from it.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# openssl: deploy/certs/make-dev-ca.sh (development certificates, `etpo demo --secure`).
RUN apt-get update \
    && apt-get install -y --no-install-recommends openssl \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/etpo
# .dockerignore keeps out generated keys, virtual environments, caches and run outputs.
COPY . .
RUN pip install .
# The real rerun binary (the `rerun` script is a Python wrapper that does not forward signals).
RUN ln -s "$(python -c 'import pathlib, rerun_cli; print(pathlib.Path(rerun_cli.__file__).with_name("rerun"))')" \
        /usr/local/bin/rerun-viewer \
    && useradd --uid 10001 --user-group --no-create-home --home-dir /nonexistent etpo

ENV ETPO_DEV_CA_SCRIPT=/opt/etpo/deploy/certs/make-dev-ca.sh
USER 10001
# Zenoh (7447) when a service listens (peer-to-peer); Rerun gRPC (9876) and web viewer (9090).
EXPOSE 7447/tcp 9876/tcp 9090/tcp
ENTRYPOINT ["etpo"]
CMD ["--help"]
