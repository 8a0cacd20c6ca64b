# Local demo: the slave, the master and (optionally) the link relay as separate containers on one bridge
# network, configured only through the scenario file and Zenoh endpoints. The image is built from the
# Dockerfile; this file is validated and its commands are run outside Docker by the test suite, but the image
# build itself is not tested on the project's machines (no Docker engine there).
#
#   docker compose up slave master            # inline link impairment (the default)
#   docker compose --profile relay up         # through the teleop-link relay (slower exchange rate)
#
# Recordings and summaries land in ./runs/compose/ on the host; open them with `rerun runs/compose/*/*.rrd`.

x-teleop: &teleop
  build: .
  image: teleop-smc:latest
  cap_add: [SYS_NICE]
  volumes:
    - ./experiments/scenarios:/scenarios:ro
    - ./runs/compose:/runs
  environment:
    OPENBLAS_NUM_THREADS: "1"

services:
  slave:
    <<: *teleop
    command: >
      python -m slave --scenario /scenarios/demo.toml --session compose
      --listen tcp/0.0.0.0:7447 --out /runs/slave --rerun save=/runs/slave/slave.rrd
      --recording-id teleop-compose
    expose: ["7447"]

  master:
    <<: *teleop
    depends_on: [slave]
    command: >
      python -m master --scenario /scenarios/demo.toml --session compose
      --connect tcp/slave:7447 --out /runs/master --rerun save=/runs/master/master.rrd
      --recording-id teleop-compose

  link:
    <<: *teleop
    profiles: [relay]
    depends_on: [slave]
    command: >
      python -m link --scenario /scenarios/demo.toml --session compose
      --connect tcp/slave:7447 --listen tcp/0.0.0.0:7448 --exchange-every 4
    expose: ["7448"]
