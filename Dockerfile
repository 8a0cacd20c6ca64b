# One image for every service of docker-compose.yml (master, slave, link relay). Not built or tested on the
# project's CI machines, which have no Docker engine: see README.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY common ./common
COPY link ./link
COPY master ./master
COPY slave ./slave
COPY experiments ./experiments
COPY teleop ./teleop
RUN pip install --no-cache-dir .
ENV OPENBLAS_NUM_THREADS=1 CI=1
# real-time scheduling needs: docker run --cap-add SYS_NICE (compose sets it)
ENTRYPOINT []
