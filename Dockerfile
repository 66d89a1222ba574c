# The icnn-mpc images: `icnn-mpc serve` by default, and the other sub-commands that need no
# torch (`... sim-room ...`, `... simulate-data ...`, `... export ...`). Built by
# docker-compose.yml; see deploy/README.md. Nothing secret is in them: the API token and the
# broker password reach the container at run time as files under /run/secrets/.
#
#   docker build -t icnn-mpc:latest .                              # serving, no torch
#   docker build --build-arg VARIANT=train -t icnn-mpc:train .     # + torch (CPU), matplotlib
#
# VARIANT=train adds the "train" extra for train, cv, experiment and the figures; the CPU build
# of torch comes from the index that pip's configuration names (deploy/pip-torch-cpu.conf, given
# as the secret "pipconf"), and the build stops if a CUDA build came in all the same.
#
# pip's configuration and CA bundle, where the build needs them (a proxy, a private index),
# are BuildKit secrets: `--secret id=pipconf,src=PIP.CONF --secret id=pipcert,src=CA.PEM`. They
# are mounted for the install step alone and are in no layer and in no `docker history` line.
#
# BASE_IMAGE: any Debian-like image with python3 (3.11 or newer), python3 -m venv, groupadd and
# useradd; python3 is /usr/local/bin/python3 in the python images, /usr/bin/python3 in Debian's.
ARG BASE_IMAGE=python:3.11-slim-bookworm
ARG VARIANT=serve

FROM ${BASE_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

# The service's own user; it owns only the data directory.
RUN groupadd --system --gid 10001 icnn-mpc \
    && useradd --system --uid 10001 --gid icnn-mpc --home-dir /var/lib/icnn-mpc \
       --no-create-home --shell /usr/sbin/nologin icnn-mpc

# The install steps of the README: deploy/setup.sh with the pinned constraints.txt, here
# without the broker (a container of its own) and without the test tools. First the packages
# alone, from nothing but pyproject.toml and the constraints: this layer stays cached while
# only the code changes. numpy's and scipy's own test suites (45 MB) are left out.
WORKDIR /opt/icnn-mpc
COPY pyproject.toml constraints.txt ./
COPY deploy/setup.sh deploy/setup.sh

FROM base AS packages-serve
RUN --mount=type=secret,id=pipconf,target=/etc/pip.conf \
    --mount=type=secret,id=pipcert,target=/run/secrets/pipcert \
    if [ -s /run/secrets/pipcert ]; then export PIP_CERT=/run/secrets/pipcert; fi \
    && deploy/setup.sh --serve-only --no-broker --deps-only \
    && find .venv/lib/python3*/site-packages/numpy .venv/lib/python3*/site-packages/scipy \
            -depth -type d -name tests -exec rm -r {} + \
    && .venv/bin/python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') and 'torch came in: the serving image has none')"

FROM base AS packages-train
RUN --mount=type=secret,id=pipconf,target=/etc/pip.conf \
    --mount=type=secret,id=pipcert,target=/run/secrets/pipcert \
    if [ -s /run/secrets/pipcert ]; then export PIP_CERT=/run/secrets/pipcert; fi \
    && deploy/setup.sh --no-broker --deps-only \
    && find .venv/lib/python3*/site-packages/numpy .venv/lib/python3*/site-packages/scipy \
            -depth -type d -name tests -exec rm -r {} + \
    && .venv/bin/python -c "import sys, torch; sys.exit(torch.version.cuda and 'torch %s is a CUDA build (CUDA %s): give pip the CPU index, --secret id=pipconf,src=deploy/pip-torch-cpu.conf (deploy/README.md)' % (torch.__version__, torch.version.cuda))"

# The project itself, offline, on top of the packages of the variant.
FROM packages-${VARIANT}
COPY README.md ./
COPY models models
COPY service service
RUN deploy/setup.sh --no-broker --no-deps
ENV PATH=/opt/icnn-mpc/.venv/bin:$PATH

COPY deploy/controller.example.toml /etc/icnn-mpc/controller.toml

# The store and the model artifacts. No VOLUME line (it would leave an anonymous volume behind
# every container run without a mount here): compose mounts the named volume icnn-mpc-data,
# which takes this directory's owner.
RUN mkdir -p /var/lib/icnn-mpc/models && chown -R 10001:10001 /var/lib/icnn-mpc

USER 10001:10001
EXPOSE 8080
# Liveness from /health on the API port (ICNN_MPC_API__PORT where the port is moved); Python's
# urllib, so the image needs no curl.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["/opt/icnn-mpc/.venv/bin/python", "-c", "import json, os, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('ICNN_MPC_API__PORT', '8080') + '/health', timeout=4); raise SystemExit(0 if json.load(r).get('status') == 'ok' else 1)"]
ENTRYPOINT ["icnn-mpc"]
CMD ["serve", "--config", "/etc/icnn-mpc/controller.toml"]
