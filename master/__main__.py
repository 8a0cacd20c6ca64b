"""``python -m master`` / ``teleop-master``: the master side as a 10 kHz process (see link/process.py)."""

import sys

import common  # noqa: F401  (first: pins BLAS to one thread before numpy loads)


def build(sc):
    from master.side import MasterSide
    task = None
    if sc.arch == "c":
        from link.scenario import task_law
        task = task_law(sc, 0)
    return MasterSide(sc.master, sc.arch, sc.dt_s, sc.beta, task)


def main(argv=None) -> int:
    from link.process import main as run
    from link.scenario import BilateralScenario
    return run("master", build, BilateralScenario, argv)


if __name__ == "__main__":
    sys.exit(main())
