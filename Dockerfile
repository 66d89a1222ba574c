# The icnn-mpc controller image: `icnn-mpc serve` by default, and every other sub-command
# (`docker compose run --rm controller train ...`, `... sim-room ...`).
# Built by docker-compose.yml; see deploy/README.md. Nothing secret is in it: the API token and
# the broker password reach the container at run time as files under /run/secrets/.
FROM python:3.11-slim

# torch from PyTorch's CPU index: the version pinned in constraints.txt, as its CPU build (its
# "+cpu" release sorts above PyPI's, whose Linux wheel pulls several GB of CUDA libraries).
# A build argument, visible to pip during the build only.
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

# The service's own user; it owns only the data volume.
RUN groupadd --system --gid 10001 icnn-mpc \
    && useradd --system --uid 10001 --gid icnn-mpc --home-dir /var/lib/icnn-mpc \
       --no-create-home --shell /usr/sbin/nologin icnn-mpc

# The install steps of the README: deploy/setup.sh with the pinned constraints.txt, here
# without the broker (a container of its own) and without the test tools.
WORKDIR /opt/icnn-mpc
COPY pyproject.toml constraints.txt README.md ./
COPY deploy/setup.sh deploy/setup.sh
COPY models models
COPY service service
RUN deploy/setup.sh --no-broker \
    && .venv/bin/python -c "import sys, torch; sys.exit(torch.version.cuda is not None)"
ENV PATH=/opt/icnn-mpc/.venv/bin:$PATH

COPY deploy/controller.example.toml /etc/icnn-mpc/controller.toml

# The store and the model artifacts; a named volume takes this directory's owner.
RUN mkdir -p /var/lib/icnn-mpc/models && chown -R 10001:10001 /var/lib/icnn-mpc
VOLUME /var/lib/icnn-mpc

USER 10001:10001
EXPOSE 8080
# Liveness from /health on the API port (ICNN_MPC_API__PORT where the port is moved); Python's
# urllib, so the image needs no curl.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["/opt/icnn-mpc/.venv/bin/python", "-c", "import json, os, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('ICNN_MPC_API__PORT', '8080') + '/health', timeout=4); raise SystemExit(0 if json.load(r).get('status') == 'ok' else 1)"]
ENTRYPOINT ["icnn-mpc"]
CMD ["serve", "--config", "/etc/icnn-mpc/controller.toml"]
