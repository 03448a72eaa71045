# The bpicert image: every daemon and the CLI, `bpicert` as entrypoint.
#
#   docker build -f deploy/docker/Dockerfile -t bpicert:0.1.0 .      (from the repository root)
#   docker run --rm bpicert:0.1.0 --help
#
# Zenoh configs, certificates and the users file are mounted at /etc/bpicert at run time
# (deploy/compose/compose.yaml, deploy/k8s/); nothing secret is baked into the image.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/var/cache/bpicert/numba \
    MPLCONFIGDIR=/var/cache/bpicert/matplotlib

WORKDIR /opt/bpicert/src
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install . \
 && useradd --system --uid 10001 --home-dir /var/lib/bpicert --shell /usr/sbin/nologin bpicert \
 && mkdir -p /var/lib/bpicert/ledger /var/lib/bpicert/certificates /var/cache/bpicert /etc/bpicert \
 && chown -R bpicert:bpicert /var/lib/bpicert /var/cache/bpicert

# job specs and baselines, so `bpicert submit /opt/bpicert/jobs/smoke.toml` works in the image
COPY jobs /opt/bpicert/jobs
COPY deploy/zenoh /opt/bpicert/deploy/zenoh

USER bpicert
WORKDIR /var/lib/bpicert
EXPOSE 7447
ENTRYPOINT ["bpicert"]
CMD ["--help"]
