"""``teleop metrics MASTER_DIR SLAVE_DIR``: the bilateral metrics and verdict of two side runs made apart.

A demo computes them itself (``PATH/metrics.json``). Sides started by hand, on two hosts or through a relay,
each write only their own run folder (``summary.json``, ``records.npz``, ``scenario.toml``); this command
puts the two together. Both sides count ticks from the shared tick 0 they agreed on over the link, so their
records line up tick by tick on any hosts (clocks need not agree); the metrics use the true signals of both
plants, exactly as the demo's and the lockstep runs' (:func:`experiments.lockstep.metrics`).

Checks before anything is computed, each a one-line error: both folders hold the three files; the first is a
master's, the second a slave's; the two are the same run (each side's ``epoch`` is the other's
``handshake.peer_epoch``); they share ticks. Sides started with ``--start-at`` (no handshake) cannot be
matched by epoch: then the shared start instant is compared, and a warning says so.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from common.params import ConfigError

__all__ = ["add_command", "bilateral", "merged_records", "safety_faults"]

#: a peak slave force above this multiple of its limit is a safety violation (issue 9's goal: <= 1.1x)
FORCE_LIMIT_FACTOR = 1.1
#: how far outside its workspace the slave may overshoot (fraction of the workspace's span) before it is one
WORKSPACE_MARGIN = 0.1


def merged_records(master_dir: Path, slave_dir: Path, dt_s: float = 1e-4, n_ticks: int | None = None
                   ) -> dict | None:
    """Both sides' records aligned on their shared tick numbers, in the lockstep runner's layout (None when a
    file is missing or they share no tick).

    ``t`` is the absolute scenario time ``tick * dt_s`` (both processes count ticks from the shared start
    instant), so the scenario's windows apply unchanged; ticks from ``n_ticks`` on (the shutdown's safe-state
    tail) are left out."""
    import numpy as np

    try:
        m = dict(np.load(Path(master_dir) / "records.npz"))
        s = dict(np.load(Path(slave_dir) / "records.npz"))
    except (OSError, ValueError):
        return None
    ticks = np.intersect1d(m["tick"], s["tick"])
    if n_ticks is not None:
        ticks = ticks[ticks < n_ticks]
    if ticks.size == 0:
        return None
    im = np.searchsorted(m["tick"], ticks)
    is_ = np.searchsorted(s["tick"], ticks)
    rec = {"t": ticks * dt_s, "x_m": m["position/true"][im], "x_s": s["position/true"][is_],
           "f_m": m["force/true"][im], "f_s": s["force/true"][is_], "u_m": m["control/u"][im],
           "u_s": s["control/u"][is_], "mode": s["control/mode"][is_]}
    # the drives' trips (summary.json drive.tripped), per tick as the lockstep records have them
    for key, folder in (("trip_m", master_dir), ("trip_s", slave_dir)):
        try:
            trip = (json.loads((Path(folder) / "summary.json").read_text(encoding="utf-8")).get("drive")
                    or {}).get("tripped")
        except (OSError, ValueError, AttributeError):
            trip = None
        rec[key] = ((ticks >= int(trip["tick"])).astype(float) if isinstance(trip, dict) and "tick" in trip
                    else np.zeros(ticks.size))
    return rec


def safety_faults(sc, rec: dict, metrics: dict) -> list[str]:
    """FAULT lines for what must never happen, from the true signals: the slave's force above
    FORCE_LIMIT_FACTOR x its limit, the slave outside its workspace by more than WORKSPACE_MARGIN of the span
    (a runaway meets both), a non-finite position. Before this, a slave that ran away
    to -18,665 rad at 262x its force limit exited 0 with no FAULT line (the overload campaign's unguarded runs)."""
    import numpy as np

    out = []
    lim = metrics.get("force_limit")
    peak = metrics.get("peak_slave_force")
    if lim and peak is not None and peak > FORCE_LIMIT_FACTOR * lim:
        out.append(f"safety: the slave's contact force peaked at {peak * 1e3:.1f} mN·m, {peak / lim:.2f}x its "
                   f"{lim * 1e3:.1f} mN·m limit (allowed: {FORCE_LIMIT_FACTOR}x)")
    lo, hi, _ = sc.slave.reference_limits()
    x = rec["x_s"]
    if len(x) and math.isfinite(lo) and math.isfinite(hi):
        span = hi - lo
        x_min, x_max = float(np.min(x)), float(np.max(x))
        if x_min < lo - WORKSPACE_MARGIN * span or x_max > hi + WORKSPACE_MARGIN * span:
            out.append(f"safety: the slave left its workspace [{lo:g}, {hi:g}]: from {x_min:.3f} to {x_max:.3f}")
    if len(x) and not np.all(np.isfinite(x)):
        out.append("safety: the slave's position became non-finite")
    return out


def _summary(folder: Path, role: str) -> dict:
    path = folder / "summary.json"
    if not folder.is_dir():
        raise ConfigError(f"{folder}: not a directory (give a side's run folder: --out of teleop-{role})")
    for name in ("summary.json", "records.npz", "scenario.toml"):
        if not (folder / name).is_file():
            raise ConfigError(f"{folder}: no {name} (not a finished {role} run folder)")
    try:
        s = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not JSON ({e})") from None
    side = s.get("side") or s.get("role")
    if side != role:
        raise ConfigError(f"{path}: a {side or 'unknown'} side's summary where the {role}'s was expected "
                          f"(give MASTER_DIR first, then SLAVE_DIR)")
    return s


def same_run(ms: dict, ss: dict) -> list[str]:
    """Raise ConfigError unless the two summaries are of one run; warnings when that cannot be checked."""
    mh, sh = ms.get("handshake") or {}, ss.get("handshake") or {}
    if mh.get("peer_epoch") is not None and sh.get("peer_epoch") is not None:
        if sh["peer_epoch"] != ms.get("epoch"):
            raise ConfigError(f"not the same run: the slave's peer was epoch {sh['peer_epoch']}, this master is "
                              f"epoch {ms.get('epoch')}")
        if mh["peer_epoch"] != ss.get("epoch"):
            raise ConfigError(f"not the same run: the master's peer was epoch {mh['peer_epoch']}, this slave is "
                              f"epoch {ss.get('epoch')}")
        return []
    t_m = (ms.get("start") or {}).get("tick0_monotonic_s")
    t_s = (ss.get("start") or {}).get("tick0_monotonic_s")
    if t_m is not None and t_s is not None and abs(t_m - t_s) > 1.0:
        raise ConfigError(f"not the same run: tick 0 at {t_m:.3f} s (master) and {t_s:.3f} s (slave) on "
                          f"CLOCK_MONOTONIC")
    return ["no handshake (sides started with --start-at): matched by their start instants only, which on "
            "two hosts say nothing"]


def bilateral(master_dir, slave_dir) -> dict:
    """The bilateral metrics of a master and a slave run folder: ``{"metrics", "units", "faults",
    "safety_violations", "warnings", "ticks"}``. ConfigError naming the problem for folders that do not
    fit together."""
    from common.config import load_toml, merge
    from experiments.lockstep import metrics as bilateral_metrics
    from link.scenario import BilateralScenario

    master_dir, slave_dir = Path(master_dir), Path(slave_dir)
    ms, ss = _summary(master_dir, "master"), _summary(slave_dir, "slave")
    warnings = same_run(ms, ss)
    try:
        sc = merge(BilateralScenario(), load_toml(slave_dir / "scenario.toml"))
    except ConfigError as e:
        raise ConfigError(f"{slave_dir / 'scenario.toml'}: {e}") from None
    try:
        sc_m = merge(BilateralScenario(), load_toml(master_dir / "scenario.toml"))
    except ConfigError as e:
        raise ConfigError(f"{master_dir / 'scenario.toml'}: {e}") from None
    if sc_m != sc:
        warnings.append("the two sides ran different scenario files; the slave's is used for the windows and "
                        "limits")
    ran = min(int(ms.get("ticks_planned") or 0), int(ss.get("ticks_planned") or 0)) or None
    rec = merged_records(master_dir, slave_dir, sc.dt_s, ran)
    if rec is None:
        raise ConfigError(f"{master_dir} and {slave_dir}: the records share no tick")
    metrics, units = bilateral_metrics(sc, rec)
    interrupted = bool(ms.get("interrupted_by") or ss.get("interrupted_by"))
    if interrupted:
        metrics["stable"] = None
        warnings.append("a side was interrupted: the metrics cover the part that ran and are not judged")
    faults = {"master": list(ms.get("faults") or []), "slave": list(ss.get("faults") or [])}
    safety = [] if interrupted else safety_faults(sc, rec, metrics)
    return {"metrics": metrics, "units": units, "faults": faults, "safety_violations": safety,
            "warnings": warnings, "ticks": int(len(rec["t"])), "interrupted": interrupted,
            "master_dir": str(master_dir), "slave_dir": str(slave_dir)}


#: what the table shows, in this order: (key, label, display unit, scale)
SHOWN = (("rms_position_error", "RMS position error", "mrad", 1e3),
         ("max_position_error", "max position error", "mrad", 1e3),
         ("rms_force_error", "RMS force error", "mN·m", 1e3),
         ("peak_slave_force", "peak slave force", "mN·m", 1e3),
         ("force_limit", "slave force limit", "mN·m", 1e3),
         ("steady_contact_force", "steady contact force (hold)", "mN·m", 1e3),
         ("first_contact_overshoot", "first-contact overshoot", "%", 1e2),
         ("drag_approach", "drag during the approach", "mN·m", 1e3),
         ("drag_retract", "drag during the retraction", "mN·m", 1e3),
         ("felt_force_ratio_hold", "felt / true force in the hold", "%", 1e2),
         ("stable", "stable (whole-run verdict)", "", None))


def table(res: dict) -> str:
    m = res["metrics"]
    lines = []
    for key, label, unit, scale in SHOWN:
        v = m.get(key)
        if v is None and key != "stable":
            continue
        if isinstance(v, bool) or v is None or scale is None:
            text = str(v)
        elif isinstance(v, (int, float)) and math.isfinite(v):
            text = f"{v * scale:.3g}" + (f" {unit}" if unit else "")
        else:
            text = str(v)
        lines.append(f"  {label:34} {text}")
    if m.get("stable") is False:
        from experiments.sweep import why_not_stable
        lines.append(f"  {'why not stable':34} {why_not_stable(m, res.get('units') or {})}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    res = bilateral(args.master_dir, args.slave_dir)
    for w in res["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(res, indent=2, default=str))
    else:
        print(f"bilateral metrics of {res['master_dir']} (master) and {res['slave_dir']} (slave), "
              f"{res['ticks']} shared ticks (true signals):")
        print(table(res))
        for role, lines in res["faults"].items():
            for line in lines:
                print(f"FAULT {role}: {line}")
        for line in res["safety_violations"]:
            print(f"FAULT slave: {line}")
    if args.out is not None:
        out = Path(args.out)
        try:
            out.write_text(json.dumps(res, indent=2, default=str) + "\n", encoding="utf-8")
        except OSError as e:
            raise ConfigError(f"--out {out}: cannot write it ({e.strerror or e})") from None
        if not args.json:
            print(f"written: {out}")
    if args.check and (res["safety_violations"] or res["metrics"].get("stable") is False):
        return 1
    return 0


def add_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "metrics", help="bilateral metrics and verdict of a master and a slave run folder made apart",
        description="Put together the run folders a master and a slave wrote (teleop-master / teleop-slave "
                    "--out, on one host or two) and compute the bilateral metrics and the whole-run verdict "
                    "the demo writes to metrics.json: tracking, forces against the limit, drag, felt force, "
                    "oscillation, stability. Checks that the folders are a master's and a slave's of the same "
                    "run (their epochs).",
        epilog="exit status: 0 computed (whatever the verdict; with --check: and stable, no safety violation), "
               "1 --check and unstable or a safety violation, 2 a folder that does not fit\n\n"
               "examples:\n"
               "  teleop metrics runs/master-20261222-101500 runs/slave-20261222-101500\n"
               "  teleop metrics hostA/runs/m1 hostB/runs/s1 --out metrics.json --check")
    p.add_argument("master_dir", metavar="MASTER_DIR", help="the master's run folder (its summary.json, "
                                                            "records.npz, scenario.toml)")
    p.add_argument("slave_dir", metavar="SLAVE_DIR", help="the slave's run folder")
    p.add_argument("--out", metavar="FILE", default=None, help="also write the result as JSON to FILE")
    p.add_argument("--json", action="store_true", help="print the whole result as JSON instead of the table")
    p.add_argument("--check", action="store_true",
                   help="exit 1 when the verdict is unstable or the slave broke a safety limit")
    p.set_defaults(func=run)
