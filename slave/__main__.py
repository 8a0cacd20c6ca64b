"""``python -m slave`` / ``teleop-slave``: the slave side as a 10 kHz process (see link/process.py)."""

import sys

import common  # noqa: F401  (first: pins BLAS to one thread before numpy loads)


def build(sc):
    from slave.side import SlaveSide
    task = None
    if sc.arch == "c":
        from link.scenario import task_law
        task = task_law(sc, 1)
    return SlaveSide(sc.slave, sc.arch, sc.dt_s, sc.alpha, task)


def main(argv=None) -> int:
    from link.process import main as run
    from link.scenario import BilateralScenario
    return run("slave", build, BilateralScenario, argv)


if __name__ == "__main__":
    sys.exit(main())
