"""``python -m slave`` / ``teleop-slave``: the slave side as a 10 kHz process (see link/process.py)."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import sys  # noqa: E402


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
