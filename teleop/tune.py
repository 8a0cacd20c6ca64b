"""``teleop tune``: search gains over the scenario space (experiments/tune.py) from the command line."""

from __future__ import annotations

import argparse
import sys

from common.config import ConfigError

_EPILOG = """\
The grid is the space (--delay-ms x --loss x every --vary) times the candidates (every combination of the
--param values; the scenario's own value of each --param is always added). Every run goes through the node
policy the processes run, as in 'teleop sweep' (same seeds per point, same workers or --cluster). A run fails
if it is not stable under the whole-run verdict, raised, or (b, the force-hybrid reflex) peaked above
--max-peak-ratio times the slave's force limit; candidates are ranked by failing runs, then the worst
position error, the median RMS error and the median approach drag (experiments/tune.py). Writes DIR/tune.json, DIR/tune.md and DIR/sweep/ (the sweep's
folder), and prints the ranking and the --set lines of the chosen candidate.

exit status: 0 the search ran (whatever it found), 2 usage or configuration error, 130 interrupted

examples:
  teleop tune --arch c --delay-ms 0,100,500 --loss 0 --param task.c_delayed_per_s=30,60,100 --duration-s 5
  teleop tune --arch b --delay-ms 0,20,100 --loss 0,0.3 --vary slave.wall.stiffness=0.5,2,10 --param slave.force_limit=0.03
  teleop tune --resume runs/tune-20261222-160000"""


def add_command(sub: argparse._SubParsersAction) -> None:
    from teleop.cli import _SET_HELP, SWEEP_DEFAULTS

    p = sub.add_parser(
        "tune", help="search gains that hold over a space of operators, walls and links",
        description="Run one architecture over a space of links and scenario keys for every combination of "
                    "candidate gains, rank the candidates by how many runs fail and how well they track, and "
                    "write what was tried and why the first was chosen.",
        epilog=_EPILOG)
    p.add_argument("--arch", metavar="ARCH", default=None, help="the architecture to tune: a, b or c (required)")
    p.add_argument("--param", metavar="KEY=LIST", action="append", default=[],
                   help="a gain to search, repeatable: KEY a numeric scenario key ('teleop sweep --keys'), LIST "
                        "its comma-separated candidate values (at least one --param)")
    p.add_argument("--delay-ms", metavar="LIST", default=SWEEP_DEFAULTS["delay_ms"],
                   help=f"one-way delays of the space, ms. Default: {SWEEP_DEFAULTS['delay_ms']}")
    p.add_argument("--loss", metavar="LIST", default=SWEEP_DEFAULTS["loss"],
                   help=f"losses of the space (0..1). Default: {SWEEP_DEFAULTS['loss']}")
    p.add_argument("--vary", metavar="KEY=LIST", action="append", default=[],
                   help="another dimension of the space, as for 'teleop sweep --vary' (the hand, the wall, "
                        "missed ticks, ...). Default: none")
    p.add_argument("--scenario", metavar="FILE.toml", default=None, help="TOML file over the base scenario")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help=_SET_HELP.replace("'teleop scenario keys NAME'", "'teleop sweep --keys'"))
    p.add_argument("--duration-s", metavar="S", type=float, default=None,
                   help="simulated time of each run in s. Default: the scenario's (10 s)")
    p.add_argument("--max-peak-ratio", metavar="R", type=float, default=1.1,
                   help="architecture b (the only one with a slave force limit): a run whose peak slave force "
                        "exceeds R x the limit fails. Default: 1.1")
    p.add_argument("--workers", metavar="N", type=int, default=None,
                   help="worker processes. Default: the number of CPUs")
    p.add_argument("--cluster", metavar="ADDRESS", default=None,
                   help="run on a Dask cluster instead (as 'teleop sweep --cluster')")
    p.add_argument("--out", metavar="DIR", default=None, help="folder to write. Default: runs/tune-TIMESTAMP")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="go on with the interrupted tune in DIR (its plan and runs kept); only --workers or "
                        "--cluster and --no-progress may be given with it")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from experiments import sweep
    from experiments.framework import _prepare_out_dir
    from experiments.tune import tune
    from link.scenario import ARCHS
    from teleop.cli import _check_workers_cluster, _csv_list, _finite, base_scenario

    if args.resume is not None:
        given = [f for f, v in (("--arch", args.arch), ("--param", args.param), ("--vary", args.vary),
                                ("--set", args.overrides), ("--scenario", args.scenario), ("--out", args.out),
                                ("--duration-s", args.duration_s)) if v]
        if given:
            raise ConfigError(f"--resume DIR takes the tune's plan from DIR; drop {', '.join(given)}")
        return _resume(args)
    if args.arch is None or not args.param:
        raise ConfigError("tune: give --arch and at least one --param KEY=V1,V2,... (or --resume DIR)")
    if args.arch not in ARCHS:
        raise ConfigError(f"--arch: {args.arch!r} is not an architecture; choose from {', '.join(ARCHS)}")
    delays = _csv_list(args.delay_ms, "--delay-ms", _finite)
    if any(d < 0 for d in delays):
        raise ConfigError("--delay-ms: delays must be >= 0")
    losses = _csv_list(args.loss, "--loss", _finite)
    if any(not 0.0 <= x <= 1.0 for x in losses):
        raise ConfigError("--loss: losses must be probabilities in [0, 1]")
    _check_workers_cluster(args)
    base = base_scenario(args)
    params = [(k, v) for k, v in sweep.parse_vary(args.param)]
    space = sweep.parse_vary(args.vary)
    out = _prepare_out_dir(args.out, "tune")
    try:
        doc = tune(base, args.arch, params, delays, losses, space, out_dir=out, workers=args.workers,
                   cluster=args.cluster, progress=not args.no_progress, max_peak_ratio=args.max_peak_ratio)
    except sweep.SweepInterrupted as e:
        return _interrupted(e, out)
    return _done(doc, out)


def _interrupted(e, out) -> int:
    from teleop.cli import _display_path

    print(f"tune: interrupted after {e.done} of {e.total} runs (kept in {_display_path(str(out))}/sweep); "
          f"go on with: teleop tune --resume {_display_path(str(out))}", file=sys.stderr)
    return 130


def _done(doc: dict, out) -> int:
    from experiments.tune import report_md
    from teleop.cli import _display_path

    print(report_md(doc))
    print(f"tune folder: {_display_path(str(out))}")
    return 0


def _resume(args) -> int:
    from pathlib import Path

    from experiments import sweep
    from experiments.tune import resume
    from teleop.cli import _check_workers_cluster

    _check_workers_cluster(args)
    out = Path(args.resume)
    try:
        doc = resume(out, workers=args.workers, cluster=args.cluster, progress=not args.no_progress)
    except sweep.SweepInterrupted as e:
        return _interrupted(e, out)
    return _done(doc, out)
