# One image for every service of docker-compose.yml (slave, master, link relay). Built and run on a real
# engine by tests/test_compose.py (Debian's docker.io 20.10, docker-compose 1.29; see docs/compose.md).
#
#   docker build -t teleop-smc .                                  # python:3.11-slim from a registry
#   docker build --build-arg BASE=local/bookworm-py:1 -t teleop-smc .   # any base with Python 3.11 + venv
#
# BASE needs python3 (3.11) with its venv module; pip comes from the venv. Debian's python3 is "externally
# managed", so everything goes into a venv (/opt/teleop), which also works on python:3.11-slim.
#
# Certificate authorities: where the package registry is reached through a TLS-inspecting proxy, put that
# machine's CA bundle into the build context as build-ca.crt (the tests and `make compose-demo` copy the
# host's /etc/ssl/certs/ca-certificates.crt into a temporary context). It is used by pip in the first stage
# only and is not in the final image; without it the COPY below copies pyproject.toml alone.
ARG BASE=python:3.11-slim

# ---- stage 1: the dependencies (cached until pyproject.toml or the base changes)
FROM ${BASE} AS deps
COPY pyproject.toml build-ca.cr[t] /build/
RUN set -eu; \
    if [ -f /build/build-ca.crt ]; then export PIP_CERT=/build/build-ca.crt; fi; \
    python3 -c 'import sys; v = sys.version_info[:2]; assert v == (3, 11), f"the project needs Python 3.11, BASE has {sys.version}"'; \
    python3 -m venv /opt/teleop; \
    /opt/teleop/bin/python -c 'import tomllib; print("\n".join(tomllib.load(open("/build/pyproject.toml", "rb"))["project"]["dependencies"]))' > /build/requirements.txt; \
    /opt/teleop/bin/pip install --no-cache-dir --disable-pip-version-check --quiet \
        -r /build/requirements.txt "setuptools>=68" wheel; \
    rm -rf /build

# ---- stage 2: the project on top (no network: --no-deps, setuptools already in the venv)
FROM ${BASE}
LABEL org.teleop.image=teleop-smc
COPY --from=deps /opt/teleop /opt/teleop
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY common ./common
COPY link ./link
COPY master ./master
COPY slave ./slave
COPY experiments ./experiments
COPY teleop ./teleop
RUN /opt/teleop/bin/pip install --no-cache-dir --disable-pip-version-check --quiet --no-deps \
        --no-build-isolation . \
    && rm -rf build *.egg-info \
    && /opt/teleop/bin/python -c "import link.health, master, slave, zenoh, rerun" \
    && /opt/teleop/bin/python -m teleop.warm
# ^ the compiled core goes into the image (numba's cache beside the installed sources): a container that
# compiled at start took ~100 s and failed its health checks
# /app stays the working directory, but `python` imports the installed copy (site-packages) either way.
# HOME=/tmp: matplotlib's and rerun's caches need a writable home whatever the user id.
ENV PATH=/opt/teleop/bin:$PATH OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1 HOME=/tmp CI=1
# SCHED_FIFO needs CAP_SYS_NICE (or an rtprio ulimit) and, on cgroup v1, a real-time CPU budget
# (docker run --cpu-rt-runtime, dockerd --cpu-rt-runtime): docker-compose.yml and docs/compose.md.
ENTRYPOINT []
CMD ["teleop", "--help"]
