"""The ``teleop`` command line.

    teleop experiment list
    teleop experiment run NAME [--out DIR] [--scenario FILE.toml] [--set KEY=VALUE ...]
    teleop scenario keys [NAME]
    teleop scenario show NAME [--scenario FILE.toml] [--set KEY=VALUE ...]
    teleop demo [--out DIR]
    teleop sweep [--arch a,b,c] [--delay-ms 0,1,...] [--loss 0,0.1,0.3] [--workers N] [--out DIR] ...
    teleop load [--factor 3 | --procs N] [--seconds 60] [--duty D] [--mem-mb MB] [--viewer] [--json FILE]
    teleop --version

Exit codes: 0 success (for runs: every claim passed), 1 a claim failed, 2 a usage or configuration
error (printed as one line ``teleop: error: ...`` on stderr, never a traceback).

Adding a command: write ``_add_<name>(subparsers)`` that creates its parser and sets ``func`` (a handler
``(args) -> int``) with ``set_defaults``, and append it to :data:`COMMANDS`; or give a module of its own an
``add_command(subparsers)`` doing the same and list the module in :data:`COMMAND_MODULES`.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import sys
import textwrap
from typing import Callable, Sequence

from common.cliparse import ArgumentParser
from common.params import ConfigError

#: The experiment run by ``teleop demo`` (until the demo starts the distributed processes).

PROG = "teleop"
_MAX_METRIC_LINES = 40

_SET_HELP = ("override one scenario key, repeatable (--set a=1 --set b.c=2). KEY is dotted "
             "(slave.plant.inertia_kgm2; faults[0].t_s indexes a list of tables); VALUE is a TOML value "
             "(1.5, 2e-3, true, \"text\", [1, 2]); a bare word is accepted for string keys (mode=force). "
             "Units are those listed by 'teleop scenario keys NAME'. Applied after --scenario. "
             "Default: none")
_SCENARIO_HELP = ("TOML file with scenario keys to change (a partial scenario: keys not given keep the "
                  "experiment's defaults; the scenario.toml of a run folder works too). Default: none")


def _version() -> str:
    try:
        return importlib.metadata.version("teleop-smc")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


class _Formatter(argparse.HelpFormatter):
    """Wraps description/epilog paragraphs; keeps paragraphs with indented lines (examples) as written."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=30, width=100)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        paras = []
        for para in text.split("\n\n"):
            lines = para.splitlines()
            if any(line.startswith(" ") for line in lines[1:]) or len(lines) > 1:
                paras.append("\n".join(indent + line for line in lines))
            else:
                paras.append(textwrap.fill(" ".join(para.split()), width, initial_indent=indent,
                                           subsequent_indent=indent))
        return "\n\n".join(paras)


# ----------------------------------------------------------------------------------------------------
# output helpers


def _fmt_value(v: object) -> str:
    if isinstance(v, bool) or v is None:
        return {True: "true", False: "false", None: "null (non-finite)"}[v]
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        s = "[" + ", ".join(_fmt_value(x) for x in v[:8]) + (", ..." if len(v) > 8 else "") + "]"
        return s
    if isinstance(v, dict):          # e.g. a share per mode: "position 0.4, force 0.6"
        return ", ".join(f"{k} {_fmt_value(x)}" for k, x in list(v.items())[:8]) + (", ..." if len(v) > 8 else "")
    return str(v)


#: units that are printed as nothing: a ratio or count ("1"), a yes/no ("bool")
_NO_UNIT = {"1", "bool", ""}


def _unit_suffix(unit: object) -> str:
    return "" if unit is None or str(unit) in _NO_UNIT else f" {unit}"


def _display_path(p: str) -> str:
    try:
        rel = os.path.relpath(p)
    except ValueError:
        return p
    return p if rel.startswith("..") else rel


def _print_summary(summary: dict) -> None:
    print(f"experiment {summary['experiment']}: {summary['title']} (thesis figures {summary['thesis_figures']})")
    claims = summary.get("claims", [])
    if claims:
        print("claims:")
        for c in claims:
            unit = _unit_suffix(c.get("unit"))
            measured = c.get("measured_raw") if c.get("measured_nonfinite") else _fmt_value(c["measured"])
            print(f"  {'PASS' if c['pass'] else 'FAIL'}  {c['claim']}: measured {measured}{unit} "
                  f"{c['op']} {_fmt_value(c['bound'])}{unit}")
    else:
        print("claims: none")
    metrics = summary.get("metrics", {})
    units = summary.get("units", {})
    if metrics:
        print("metrics:")
        items = list(metrics.items())
        for k, v in items[:_MAX_METRIC_LINES]:
            print(f"  {k} = {_fmt_value(v)}{_unit_suffix(units.get(k))}")
        if len(items) > _MAX_METRIC_LINES:
            print(f"  ... {len(items) - _MAX_METRIC_LINES} more in summary.json")
    if summary.get("figures"):
        print("figures: " + ", ".join(summary["figures"]))
    notes = summary.get("notes", {})
    if notes.get("nonfinite_values"):
        print("note: non-finite values written as null: " + ", ".join(notes["nonfinite_values"]))
    if notes.get("missing_figures"):
        print("note: figures listed but not written: " + ", ".join(notes["missing_figures"]))
    n_fail = sum(1 for c in claims if not c["pass"])
    if n_fail:
        print(f"result: {n_fail} of {len(claims)} claims FAILED")
    else:
        print(f"result: all {len(claims)} claims passed")
    print(f"run folder: {_display_path(summary['run']['out_dir'])}")


def _run_and_report(name: str, out: str | None, scenario: str | None, overrides: Sequence[str]) -> int:
    from experiments import framework

    summary = framework.run_experiment(name, out_dir=out, overrides=overrides or (), scenario_file=scenario)
    _print_summary(summary)
    return 0 if summary["all_claims_pass"] else 1


# ----------------------------------------------------------------------------------------------------
# teleop experiment


def _cmd_experiment_list(args: argparse.Namespace) -> int:
    from experiments import framework

    exps = framework.all_experiments()
    if not exps:
        print("no experiments are registered yet")
        return 0
    wn = max(len(e.name) for e in exps)
    wf = max(len(e.figures) for e in exps)
    for e in exps:
        print(f"{e.name.ljust(wn)}  {e.figures.ljust(wf)}  {e.title}")
    return 0


def _cmd_experiment_run(args: argparse.Namespace) -> int:
    return _run_and_report(args.name, args.out, args.scenario, args.overrides)


def _add_experiment(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="list and run the thesis experiments",
                       description="List and run the experiments that reproduce the thesis figures.",
                       formatter_class=_Formatter)
    ps = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    pl = ps.add_parser("list", help="one line per experiment: name, thesis figures, title",
                       description="List the experiments in thesis order: name, thesis figures, title.",
                       formatter_class=_Formatter)
    pl.set_defaults(func=_cmd_experiment_list)
    pr = ps.add_parser(
        "run", help="run one experiment and write its run folder",
        description="Run one experiment: resolve its scenario (defaults, then --scenario, then --set), "
                    "simulate, write figures, summary.json and scenario.toml into the run folder and print "
                    "the claims (PASS/FAIL) and metrics.",
        epilog="exit status: 0 every claim passed, 1 a claim failed, 2 usage or configuration error\n\n"
               "example:\n  teleop experiment run fig4.5 --out runs/try1 --set seed=3",
        formatter_class=_Formatter)
    pr.add_argument("name", metavar="NAME", help="experiment name, e.g. fig4.5 (see 'teleop experiment list')")
    pr.add_argument("--out", metavar="DIR", default=None,
                    help="run folder to write (created if missing; existing files are overwritten). "
                         "Default: runs/NAME-YYYYmmdd-HHMMSS in the current directory")
    pr.add_argument("--scenario", metavar="FILE.toml", default=None, help=_SCENARIO_HELP)
    pr.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[], help=_SET_HELP)
    pr.set_defaults(func=_cmd_experiment_run)


# ----------------------------------------------------------------------------------------------------
# teleop scenario


def _cmd_scenario_keys(args: argparse.Namespace) -> int:
    from common.config import key_reference
    from experiments import framework

    if args.name in ("demo", "sweep", "master", "slave"):
        # the demo, the sweep and the two processes all run a BilateralScenario (experiments/scenarios/demo.toml
        # is one); 'teleop demo --help' sends users here
        from link.scenario import BilateralScenario
        print(f"scenario keys of teleop {args.name} (BilateralScenario; the demo's file is\n"
              f"experiments/scenarios/demo.toml); set them with --set KEY=VALUE or a TOML file")
        print()
        print(key_reference(BilateralScenario), end="")
        return 0
    if args.name:
        exp = framework.get(args.name)
        cls = exp.scenario_class
        print(f"scenario keys of {exp.name} ({cls.__name__}); set them with --set KEY=VALUE or a TOML file")
        print()
        print(key_reference(cls), end="")
        return 0
    exps = framework.all_experiments()
    if not exps:
        print("no experiments are registered yet")
        return 0
    groups: dict[type, list[str]] = {}
    for e in exps:
        groups.setdefault(e.scenario_class, []).append(e.name)
    for n, (cls, names) in enumerate(groups.items()):
        if n:
            print()
        print(f"{cls.__name__} (experiments {', '.join(names)})")
        print()
        print(key_reference(cls), end="")
    return 0


def _cmd_scenario_show(args: argparse.Namespace) -> int:
    from common.config import dump_toml, to_dict
    from experiments import framework

    exp = framework.get(args.name)
    scenario = framework.resolve_scenario(exp, args.scenario, args.overrides)
    print(dump_toml(to_dict(scenario), header=f"scenario of experiment {exp.name}: {exp.title}"), end="")
    return 0


def _add_scenario(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="inspect scenario keys and resolved scenarios",
                       description="Inspect the configuration keys of the experiments' scenarios.",
                       formatter_class=_Formatter)
    ps = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    pk = ps.add_parser("keys", help="key reference: key, type, unit, default, range, meaning",
                       description="Print the key reference (key, type, unit, default, admissible range, "
                                   "meaning) of an experiment's scenario, or of every experiment's scenario "
                                   "class when NAME is omitted.",
                       formatter_class=_Formatter)
    pk.add_argument("name", metavar="NAME", nargs="?", default=None,
                    help="experiment name, or demo (also sweep, master, slave: the BilateralScenario the "
                         "demo, the sweep and the two processes run). Default: all experiments")
    pk.set_defaults(func=_cmd_scenario_keys)
    pw = ps.add_parser("show", help="print the resolved scenario as TOML",
                       description="Print the scenario NAME would run with (defaults, then --scenario, then "
                                   "--set) as TOML; the output can be edited and passed back with --scenario.",
                       formatter_class=_Formatter)
    pw.add_argument("name", metavar="NAME", help="experiment name, e.g. fig4.5")
    pw.add_argument("--scenario", metavar="FILE.toml", default=None, help=_SCENARIO_HELP)
    pw.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[], help=_SET_HELP)
    pw.set_defaults(func=_cmd_scenario_show)


# ----------------------------------------------------------------------------------------------------
# teleop demo


def _cmd_demo(args: argparse.Namespace) -> int:
    from teleop.demo import run_demo
    return run_demo(out=args.out, scenario=args.scenario, overrides=args.overrides, duration_s=args.duration_s,
                    rerun=args.rerun, secure=args.secure, operator=args.operator, operator_port=args.operator_port)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job: master and slave as two processes over Zenoh on loopback",
                       description="Start the slave and the master as separate OS processes on loopback over real "
                                   "Zenoh, run the demo scenario (the operator pushes the slave into a wall under "
                                   "the force-hybrid reflex, 20 ms one-way delay and 1 % loss each way, 15 s), "
                                   "stream telemetry to Rerun (a viewer is spawned when a display and the viewer "
                                   "are available, else .rrd files are saved), print one summary of both sides "
                                   "and the run folder.",
                       epilog="exit status: 0 both processes ran and wrote their summaries, 1 otherwise, 2 "
                              "configuration error. The run folder holds master/ and slave/ (summary.json, "
                              "records.npz, .rrd, process.log) and metrics.json (both sides aligned by tick).",
                       formatter_class=_Formatter)
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run folder to write. Default: runs/demo-YYYYmmdd-HHMMSS in the current directory")
    p.add_argument("--scenario", metavar="FILE.toml", default=None,
                   help="scenario for both processes. Default: the packaged experiments/scenarios/demo.toml")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=_SET_HELP)
    p.add_argument("--duration-s", type=float, default=None, help="run time in s. Default: the scenario's (15 s)")
    p.add_argument("--rerun", default=None, metavar="MODE",
                   help="spawn | serve | save | off for both processes: spawn the native viewer (needs a display), "
                        "serve both sides live to the web viewer in a browser (prints its URL; for headless hosts, "
                        "over an SSH tunnel), save .rrd files, or nothing. Default: spawn when a display and the "
                        "viewer exist, else save")
    p.add_argument("--secure", metavar="DIR", default=None,
                   help="run both processes with the secure profile made by 'teleop pki init DIR' (mutual TLS, "
                        "access control by certificate name, signed messages; see docs/security.md). "
                        "Default: off")
    p.add_argument("--operator", default="script", metavar="script|web",
                   help="script: the scenario's scripted hand; web: a person at the controls, through a local "
                        "page (printed; a slider moves the operator's hand, the felt and the slave's contact "
                        "force drawn live) and the [ ] keys in this terminal; the run then lasts 300 s unless "
                        "--duration-s says otherwise (Ctrl-C ends it). Default: script")
    p.add_argument("--operator-port", type=int, default=None, metavar="PORT",
                   help="with --operator web: the page's port on 127.0.0.1. Default: 8090")
    p.set_defaults(func=_cmd_demo)


# ----------------------------------------------------------------------------------------------------
# teleop sweep


def _csv_list(text: str, flag: str, conv: Callable[[str], object]) -> list:
    items = [t.strip() for t in str(text).split(",")]
    if not any(items):
        raise ConfigError(f"{flag}: expected a comma-separated list, got {text!r}")
    out = []
    for t in items:
        if not t:
            raise ConfigError(f"{flag}: empty item in {text!r}")
        try:
            out.append(conv(t))
        except ValueError:
            raise ConfigError(f"{flag}: {t!r} is not a number") from None
    return out


def _finite(t: str) -> float:
    v = float(t)
    if v != v or v in (float("inf"), float("-inf")):
        raise ValueError(t)
    return v


def _cmd_sweep(args: argparse.Namespace) -> int:
    from common.config import apply_overrides, load_toml, merge
    from experiments import sweep
    from link.scenario import ARCHS, BilateralScenario

    if args.keys:
        from common.config import key_reference

        print("scenario keys of teleop sweep (BilateralScenario); set them with --set KEY=VALUE\n"
              "or a TOML file; per grid point the sweep sets arch, seed,\n"
              "to_slave/to_master.delay_ms and .loss_prob")
        print()
        print(key_reference(BilateralScenario), end="")
        return 0
    if args.resume is not None:
        return _resume_sweep(args)
    archs = [a.strip() for a in str(args.arch).split(",")]
    for a in archs:
        if a not in ARCHS:
            raise ConfigError(f"--arch: {a!r} is not an architecture; choose from {', '.join(ARCHS)}")
    delays = _csv_list(args.delay_ms, "--delay-ms", _finite)
    for d in delays:
        if d < 0:
            raise ConfigError(f"--delay-ms: {d:g} is negative")
    losses = _csv_list(args.loss, "--loss", _finite)
    for x in losses:
        if not 0.0 <= x <= 1.0:
            raise ConfigError(f"--loss: {x:g} is not a probability in [0, 1]")
    _check_workers_cluster(args)
    base = base_scenario(args)
    from experiments.framework import _prepare_out_dir

    vary = sweep.parse_vary(args.vary)
    sweep.check_grid(base, archs, delays, losses, vary)  # a bad grid fails before the run folder is made
    out = _prepare_out_dir(args.out, "sweep")
    try:
        recs = sweep.run_sweep(base, archs, delays, losses, workers=args.workers, out_dir=out,
                               progress=not args.no_progress, vary=vary, plots=args.plots,
                               cluster=args.cluster)
    except sweep.SweepInterrupted as e:
        return _sweep_interrupted(e)
    return _sweep_done(recs, out, base.duration_s)


def base_scenario(args: argparse.Namespace):
    """The sweep's (and the tune's) base scenario: the default BilateralScenario, then ``--scenario``, then
    ``--set``, then ``--duration-s``."""
    from common.config import apply_overrides, load_toml, merge
    from link.scenario import BilateralScenario

    base = BilateralScenario()
    if args.scenario is not None:
        data = load_toml(args.scenario)
        try:
            base = merge(base, data)
        except ConfigError as e:
            raise ConfigError(f"{args.scenario}: {e}") from None
    if args.overrides:
        base = apply_overrides(base, args.overrides)
    if args.duration_s is not None:
        base = apply_overrides(base, [f"duration_s={args.duration_s!r}"])
    return base


def _check_workers_cluster(args: argparse.Namespace) -> None:
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    if args.cluster is not None:
        if args.workers is not None:
            raise ConfigError("--workers and --cluster: the cluster's workers run the sweep; drop --workers")
        from experiments.cluster import normalise_address

        args.cluster = normalise_address(args.cluster)   # a bad address fails before the run folder is made


def _sweep_interrupted(e) -> int:
    where = _display_path(str(e.out))
    print(f"sweep: interrupted after {e.done} of {e.total} runs; the finished runs are in {where} "
          f"(results.json, report.md); go on with: teleop sweep --resume {where}", file=sys.stderr)
    return 130


def _sweep_done(recs: list, out, duration_s: float) -> int:
    from experiments import sweep

    meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    n_failed = meta.get("n_failed", 0)
    kept = meta.get("resumed", {}).get("runs_kept", 0)
    print(f"sweep: {len(recs)} runs of {duration_s:g} s"
          + (f" ({kept} kept from before, {len(recs) - kept} run now)" if kept else "")
          + f" in {meta['elapsed_s']:.1f} s on {meta['workers']} worker{'s' if meta['workers'] != 1 else ''}"
          + (f"; {n_failed} run(s) FAILED (see report.md)" if n_failed else ""))
    print(sweep.summary_table(recs))
    print(f"run folder: {_display_path(str(out))}")
    return 0


def _resume_sweep(args: argparse.Namespace) -> int:
    """--resume DIR: the grid and scenario come from DIR; only --workers or --cluster, --plots and
    --no-progress may be given."""
    from pathlib import Path

    from experiments import sweep

    given = [flag for flag, v, default in (
        ("--arch", args.arch, SWEEP_DEFAULTS["arch"]), ("--delay-ms", args.delay_ms, SWEEP_DEFAULTS["delay_ms"]),
        ("--loss", args.loss, SWEEP_DEFAULTS["loss"]), ("--scenario", args.scenario, None),
        ("--set", args.overrides, []), ("--vary", args.vary, []), ("--duration-s", args.duration_s, None),
        ("--out", args.out, None)) if v != default]
    if given:
        raise ConfigError(f"--resume DIR takes the grid and the scenario from DIR ({sweep.PLAN_FILE}, "
                          f"scenario.toml); drop {', '.join(given)}")
    _check_workers_cluster(args)
    out = Path(args.resume)
    try:
        recs, warnings = sweep.resume_sweep(out, workers=args.workers, progress=not args.no_progress,
                                            plots=args.plots, cluster=args.cluster)
    except sweep.SweepInterrupted as e:
        return _sweep_interrupted(e)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    return _sweep_done(recs, out, recs[0]["duration_s"] if recs else float("nan"))


_SWEEP_EPILOG = """\
Each grid point is the base scenario (the default sweep scenario, then --scenario, then --set, then
--duration-s) with 'arch' set, 'delay_ms' and 'loss_prob' set on BOTH link directions (to_slave and
to_master; the delay is one-way, so the round trip is twice it) and its own seed: a hash (blake2b) of
the base seed and the point (arch, delay, loss), so a point keeps its seed whatever else is in the
grid and the results do not depend on --workers. A run that raises is recorded (its error, stable =
false), the sweep goes on.

Writes into DIR: results.json and results.csv (one row per run: arch, delay_ms, loss, duration_s,
seed, every metric, error, wall_time_s; non-finite values as null / empty), report.md (tables per
architecture and the stability boundary), overview.png and a PNG per headline metric, scenario.toml (the base scenario) and
sweep.json (grid, workers, timing, commit, versions). --plots all draws every metric that varies.

Each run is appended to DIR/runs.jsonl as it finishes. Ctrl-C stops the workers and writes the runs
finished so far (results.json, report.md marked interrupted; exit 130); 'teleop sweep --resume DIR'
goes on with the same grid, scenario and seeds (from DIR/sweep-plan.json and scenario.toml), keeps the
finished runs and gives the same results.json as an uninterrupted sweep (apart from wall_time_s). It
also goes on after a killed or crashed sweep.

--cluster ADDRESS sends the runs to the workers of a Dask scheduler (pip install -e ".[cluster]"; start
one with 'dask scheduler' and, on each machine with this checkout installed, 'dask worker ADDRESS
--nthreads 1'). Every worker's sources and versions are checked first; the results are those of the
local pool for the same seeds (docs/sweep.md).

exit status: 0 the sweep ran (whatever the runs gave), 2 usage or configuration error, 130 interrupted

examples:
  teleop sweep --out runs/sweep1
  teleop sweep --arch b --delay-ms 0,20,100 --loss 0 --set duration_s=2 --workers 2
  teleop sweep --arch a,c --delay-ms 0,100 --loss 0 --vary master.hand.stiffness=0.05,0.5,2
  teleop sweep --arch b --delay-ms 20 --loss 0 --vary miss.fraction=0,0.1,0.3 --vary miss.run_ms=0.1,5
  teleop sweep --resume runs/sweep1
  teleop sweep --arch a,b,c --delay-ms 0,100,500 --loss 0,0.3 --cluster tcp://10.0.0.5:8786
  teleop sweep --keys"""


#: The default grid (as the flags spell it; equal to experiments.sweep's DEFAULT_*, which importing here
#: would make every 'teleop' command pay for numpy).
SWEEP_DEFAULTS = {"arch": "a,b,c", "delay_ms": "0,1,5,10,20,50,100,200,500", "loss": "0,0.1,0.3"}


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="delay x loss x architecture sweep of the lockstep bilateral run",
        description="Run the lockstep bilateral scenario (operator pushing into a 2 N·m/rad wall, holding, "
                    "retracting) for every architecture x one-way delay x loss of the grid, in parallel, "
                    "and write a run folder with the metrics, a report with the stability boundary and "
                    "plots. Prints a summary table and the run folder.",
        epilog=_SWEEP_EPILOG, formatter_class=_Formatter)
    p.add_argument("--arch", metavar="LIST", default=SWEEP_DEFAULTS["arch"],
                   help="comma-separated architectures (a: force-position, b: force-hybrid reflex, "
                        f"c: task-based). Default: {SWEEP_DEFAULTS['arch']}")
    p.add_argument("--delay-ms", metavar="LIST", default=SWEEP_DEFAULTS["delay_ms"],
                   help="comma-separated one-way delays in ms, applied to each direction. "
                        f"Default: {SWEEP_DEFAULTS['delay_ms']}")
    p.add_argument("--loss", metavar="LIST", default=SWEEP_DEFAULTS["loss"],
                   help="comma-separated Bernoulli loss probabilities (0..1), applied to each direction. "
                        f"Default: {SWEEP_DEFAULTS['loss']}")
    p.add_argument("--scenario", metavar="FILE.toml", default=None,
                   help="TOML file with keys of the base scenario to change (a partial BilateralScenario; "
                        "the scenario.toml of a sweep folder works too). Default: none")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help=_SET_HELP.replace("'teleop scenario keys NAME'", "'teleop sweep --keys'"))
    p.add_argument("--vary", metavar="KEY=LIST", action="append", default=[],
                   help="another grid dimension, repeatable: every value of LIST (comma-separated TOML values) "
                        "for KEY, combined with every other point. KEY is a scenario key (master.hand.stiffness, "
                        "slave.wall.stiffness, node.exchange_every, ...: 'teleop sweep --keys'), link.FIELD "
                        "for FIELD on both link directions (link.jitter_ms), operator.approach_speed_rad_s (the hand's "
                        "approach toward the wall at that speed, later keyframes and the hold window moved), or "
                        "missed ticks injected into both "
                        "sides' loops and handled as the processes handle overruns: miss.fraction (0..0.5) and "
                        "miss.run_ms (longest run of consecutive misses, 0.1..50 ms; default 0.1: single ticks). "
                        "Each KEY is a column of results.json. Default: none")
    p.add_argument("--duration-s", metavar="S", type=float, default=None,
                   help="simulated time of each run in s (same as --set duration_s=S, applied last). "
                        "Default: the scenario's (10 s)")
    p.add_argument("--workers", metavar="N", type=int, default=None,
                   help="worker processes; 1 runs in this process. Default: the number of CPUs "
                        f"({_cpus()})")
    p.add_argument("--cluster", metavar="ADDRESS", default=None,
                   help="run on a Dask cluster: the scheduler's address (tcp://HOST:PORT or HOST:PORT); "
                        "needs the 'cluster' extra. Default: worker processes on this machine")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run folder to write (created if missing; existing files are overwritten). "
                        "Default: runs/sweep-YYYYmmdd-HHMMSS in the current directory")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar on stderr (by default: a bar on a terminal, else a line every ~10 %%)")
    p.add_argument("--plots", choices=("key", "all", "none"), default="key",
                   help="PNGs to draw: key (overview.png and each headline metric of report.md that varies), "
                        "all (also the verdict's diagnostics: oscillation, saturation, energy, windows), "
                        "none. Default: key")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="go on with the sweep in DIR (interrupted by Ctrl-C, killed or crashed): its grid, "
                        "scenario and seeds, the runs in DIR/runs.jsonl kept. Only --workers or --cluster, "
                        "--plots and --no-progress may be given with it")
    p.add_argument("--keys", action="store_true",
                   help="print the key reference of the sweep's scenario (BilateralScenario) and exit")
    p.set_defaults(func=_cmd_sweep)


def _cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)

# ----------------------------------------------------------------------------------------------------
# parser and entry point

#: Functions adding one top-level command each (in --help order).
COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_experiment, _add_scenario, _add_demo,
                                                                _add_sweep]

#: Modules that add one top-level command each with ``add_command(subparsers)`` (after COMMANDS, in order).
#: One module per line.
COMMAND_MODULES: list[str] = [
    "teleop.estop",
    "teleop.metrics",
    "teleop.linkctl",
    "teleop.pki",
    "experiments.faults",
    "teleop.load",
    "teleop.tune",
]


class _FormattedSubparsers:
    """``sub`` whose ``add_parser`` gives each module's command this CLI's help formatter (examples kept)."""

    def __init__(self, sub) -> None:
        self._sub = sub

    def add_parser(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Formatter)
        return self._sub.add_parser(*args, **kwargs)


def _add_module_commands(sub) -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_command(_FormattedSubparsers(sub))


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog=PROG,
        description="Bilateral teleoperation with discrete-time sliding-mode control: run the thesis "
                    "experiments and inspect their scenarios.",
        epilog="Run 'teleop COMMAND --help' for the flags of a command.",
        formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"{PROG} {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(sub)
    _add_module_commands(sub)
    return parser


def _error(msg: str) -> int:
    msg = " ".join(str(msg).split("\n")).strip()
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    if args_in[:1] == ["estop"]:   # the stop path: skip build_parser's imports (0.4 s CPU, seconds under load)
        from teleop.estop import main as estop_main
        return estop_main(args_in[1:], exit_hard=argv is None)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors (argparse already printed)
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 2)
    try:
        return int(args.func(args))
    except ConfigError as e:
        return _error(str(e))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. 'teleop scenario keys | head'
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0


if __name__ == "__main__":
    sys.exit(main())
