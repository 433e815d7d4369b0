# The etpo services (sensor, observer, router, design tools, dev CA) and the Rerun web viewer, one image.
#
#   docker build -t etpo:local .
#   docker run --rm etpo:local                      # etpo demo: router, sensor, observer in the container
#   docker run --rm etpo:local dev-ca --help        # any etpo command
#
# The project is installed exactly as a user installs it: `pip install .` from pyproject.toml, with
# the same pinned dependency ranges, and nothing else (the development CA is Python). The source
# tree is removed after the install, so the image runs from the installed package only, as the
# wheel check in .ci/wheel does. docker-compose.yml builds this image and runs each service from it.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/etpo-src
# .dockerignore keeps out generated keys, virtual environments, caches and run outputs.
COPY . .
RUN pip install . && rm -rf /opt/etpo-src
# The real rerun binary (the `rerun` script is a Python wrapper that does not forward signals);
# the user the services run as; /var/lib/etpo, where they write (compose mounts runs/ there), and
# matplotlib's cache directory (not in the runs/ mount).
RUN ln -s "$(python -c 'import pathlib, rerun_cli; print(pathlib.Path(rerun_cli.__file__).with_name("rerun"))')" \
        /usr/local/bin/rerun-viewer \
    && useradd --uid 10001 --user-group --no-create-home --home-dir /nonexistent etpo \
    && mkdir -p /var/lib/etpo /var/cache/etpo/matplotlib \
    && chown 10001:10001 /var/lib/etpo /var/cache/etpo/matplotlib

USER 10001
WORKDIR /var/lib/etpo
# HOME is not writable: matplotlib (etpo demo --plot, etpo sweep --plot) keeps its cache in a
# directory of its own instead of warning and leaving a temporary one behind on every run.
ENV MPLCONFIGDIR=/var/cache/etpo/matplotlib
# Zenoh (7447) when a service listens (peer-to-peer); Rerun gRPC (9876) and web viewer (9090).
EXPOSE 7447/tcp 9876/tcp 9090/tcp
ENTRYPOINT ["etpo"]
CMD ["demo"]
