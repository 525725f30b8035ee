# syntax=docker/dockerfile:1
# One image for every role of the emulator: the Zenoh router, the coordinator and the agents.
# The entrypoint is the `formation` CLI, so the compose file's `command:` is its arguments:
#   docker build -t formation-emulator:latest .
#   docker run --rm formation-emulator:latest check specs/rectangle_2d.toml
# A test (tests/test_deploy_install.py) replays the RUN steps below in a clean virtual
# environment, so a broken install is caught without a Docker engine.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

WORKDIR /opt/formation
# The build context is filtered by .dockerignore (no tests, venvs, caches or outputs).
COPY . .
# The project and its runtime dependencies only (no dev extras); pip's cache stays out of the image.
RUN --mount=type=cache,target=/root/.cache/pip pip install .
# Rerun asks about analytics on first use; answer once, at build time.
RUN rerun analytics disable

ENTRYPOINT ["formation"]
CMD ["--help"]
