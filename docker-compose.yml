# The demo (experiments/scenarios/demo.toml) as containers: the slave, the master and, in the relay profile, the
# teleop-link relay between them, each its own container from one image (Dockerfile), on the project's own
# bridge network, configured only through the scenario file and Zenoh endpoints. Built and run on a real
# engine (Debian's docker.io 20.10, docker-compose 1.29) by tests/test_compose.py; what was measured there is
# in docs/compose.md. Compose specification format (no `version:` key): docker-compose 1.29 and `docker compose`.
#
#   make compose-demo                                   # build, run, print the run folder, tear down
#   docker-compose up --build                           # slave + master, the link impaired inline (the default)
#   docker-compose --profile relay up --build --abort-on-container-exit relay-master
#                                                       # master -> link relay -> slave (starts all three)
#   docker-compose down
#
# Environment (all optional): BASE (the image's base, default python:3.11-slim), TELEOP_IMAGE (its tag),
# TELEOP_RUNS (host folder for the run, default ./runs/compose: slave/, master/ with summary.json and .rrd),
# TELEOP_RERUN (the sides' --rerun, default save; a viewer on the host:
# connect=rerun+http://host.docker.internal:9876/proxy), TELEOP_SLAVE_PORT / TELEOP_LINK_PORT (host ports,
# bound to 127.0.0.1 only), TELEOP_CPU_RT_RUNTIME / TELEOP_CPU_RT_PERIOD (the real-time budget, see below).
#
# From the host: `teleop estop --session compose` (through the shared e-stop directory, TELEOP_ESTOP_DIR, default
# /tmp/teleop-estop-0: as root; otherwise add --connect tcp/127.0.0.1:7447, the slave's published port),
# `: > /tmp/teleop-estop-0/compose.stop` (the instant stop, a shell builtin),
# `teleop link get --session compose --connect tcp/127.0.0.1:7448` (relay profile), any Zenoh client.
#
# Real time: the sides try SCHED_FIFO (cap_add SYS_NICE), mlockall (cap_add IPC_LOCK) and pin their threads.
# On cgroup v1 Docker gives a container no real-time CPU time, so the sides print "warning: SCHED_FIFO:
# PermissionError: Operation not permitted" and run SCHED_OTHER, unless the daemon has a budget
# (dockerd --cpu-rt-runtime=950000) and each side container a share of it (TELEOP_CPU_RT_RUNTIME=4750us
# TELEOP_CPU_RT_PERIOD=10ms: 47.5 % of each CPU, the most two containers can get). A budget on a daemon without
# one, or on cgroup v2 (no real-time groups), makes the container fail to start. Measured misses, and why they
# stay above the process demo's with that budget: docs/compose.md.

x-teleop: &teleop
  build:
    context: .
    args:
      BASE: ${BASE:-python:3.11-slim}
  image: ${TELEOP_IMAGE:-teleop-smc:latest}
  cap_add: [SYS_NICE, IPC_LOCK]       # SCHED_FIFO and mlockall for root in the container (no ulimits needed)
  cpu_rt_runtime: ${TELEOP_CPU_RT_RUNTIME:-0us}     # 0: none (see above)
  cpu_rt_period: ${TELEOP_CPU_RT_PERIOD:-0us}       # 0: Docker's default, 1 s
  volumes:
    - ./experiments/scenarios:/scenarios:ro
    - ${TELEOP_RUNS:-./runs/compose}:/runs
    # the host's e-stop directory: each side binds its local stop socket there and watches <session>.stop, so
    # `teleop estop --session compose` and `: > /tmp/teleop-estop-0/compose.stop` on the host (as root) reach
    # the loops without Zenoh (link/estop.py; create it first with mode 0700, as make compose-demo does)
    - ${TELEOP_ESTOP_DIR:-/tmp/teleop-estop-0}:/estop
  extra_hosts:
    - "host.docker.internal:host-gateway"
  environment:
    OPENBLAS_NUM_THREADS: "1"
    TELEOP_ESTOP_DIR: /estop

# Health checks (python -m link.health: the liveliness token teleop/compose/alive/<role>, asked through a Zenoh
# endpoint) on the services others depend on. Each check is a short Python process (~0.2 s of CPU): every 5 s,
# so the checks take ~4 % of a CPU beside the 10 kHz loops; the first comes 5 s after the start (Docker 20.10 has
# no separate start interval), so the master starts ~5 s after the slave. The sides wait for each other.
x-health: &health
  interval: 5s
  timeout: 10s
  retries: 5
  start_period: 20s

services:
  # ---- inline placement (the default): the sides impair what they receive themselves
  slave:
    <<: *teleop
    command: >-
      python -m slave --scenario /scenarios/demo.toml --session compose --recording-id teleop-compose
      --listen tcp/0.0.0.0:7447 --out /runs/slave --rerun ${TELEOP_RERUN:-save}
    ports: ["127.0.0.1:${TELEOP_SLAVE_PORT:-7447}:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "link.health", "--session", "compose", "--role", "slave",
             "--connect", "tcp/127.0.0.1:7447"]

  master:
    <<: *teleop
    command: >-
      python -m master --scenario /scenarios/demo.toml --session compose --recording-id teleop-compose
      --connect tcp/slave:7447 --out /runs/master --rerun ${TELEOP_RERUN:-save}
    depends_on:
      slave: {condition: service_healthy}

  # ---- relay placement (profile relay): master -> link -> slave, both sides with --placement relay. The relay
  # connects to the slave, the master to the relay; everything exchanges every 4th tick (the relay steps every
  # 1 ms). Start it with `docker-compose --profile relay up relay-master` (pulls in link and relay-slave).
  relay-slave:
    <<: *teleop
    profiles: [relay]
    command: >-
      python -m slave --scenario /scenarios/demo.toml --session compose --recording-id teleop-compose
      --placement relay --exchange-every 4
      --listen tcp/0.0.0.0:7447 --out /runs/slave --rerun ${TELEOP_RERUN:-save}
    ports: ["127.0.0.1:${TELEOP_SLAVE_PORT:-7447}:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "link.health", "--session", "compose", "--role", "slave",
             "--connect", "tcp/127.0.0.1:7447"]

  link:
    <<: *teleop
    profiles: [relay]
    cpu_rt_runtime: 0us        # the relay runs SCHED_OTHER: no share of the real-time budget
    cpu_rt_period: 0us
    command: >-
      python -m link --scenario /scenarios/demo.toml --session compose
      --connect tcp/relay-slave:7447 --listen tcp/0.0.0.0:7448 --exchange-every 4
    ports: ["127.0.0.1:${TELEOP_LINK_PORT:-7448}:7448"]
    depends_on:
      relay-slave: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "link.health", "--session", "compose", "--role", "link",
             "--connect", "tcp/127.0.0.1:7448"]

  relay-master:
    <<: *teleop
    profiles: [relay]
    command: >-
      python -m master --scenario /scenarios/demo.toml --session compose --recording-id teleop-compose
      --placement relay --exchange-every 4
      --connect tcp/link:7448 --out /runs/master --rerun ${TELEOP_RERUN:-save}
    depends_on:
      link: {condition: service_healthy}
