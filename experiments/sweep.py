"""The in-process delay sweep: one lockstep bilateral run (:mod:`experiments.lockstep`) per grid point.

Grid: architecture x one-way delay x Bernoulli loss (x any ``--vary`` dimensions).  Each point is the base
scenario with ``arch`` set and, on BOTH link directions (``to_slave`` and ``to_master``), ``delay_ms``
(one-way, each direction, so the round trip is twice it) and ``loss_prob`` set, and with its own seed
(:func:`point_seed`).  Every run goes through the node policy the real processes run (watchdog, safe state,
soft start, ``exchange_every``: :func:`experiments.fused.run_nodes_fused`) and is scored by
:func:`experiments.lockstep.metrics`, whatever keys it returns.

More dimensions (``--vary KEY=V1,V2``, :func:`parse_vary`): any scenario key (``master.hand.stiffness``,
``slave.wall.stiffness``, ``node.exchange_every``), ``link.FIELD`` on both directions (``link.jitter_ms``), and
the operator's approach speed (``operator.approach_speed_rad_s``: :func:`with_approach_speed`), and
missed ticks injected into both sides' loops (``miss.fraction``, ``miss.run_ms``: each side its own
:func:`experiments.lockstep.miss_pattern`, seeded from the point's seed; a missed tick is handled as the
processes handle an overrun, the plant integrated on the held input). Every combination is a point; each key
is a column of the results after ``loss``, and the report's boundary tables and plots get one row or line per
combination.

Seeds
    ``seed = int.from_bytes(blake2b(f"{base_seed}|{arch}|{float(delay_ms)!r}|{float(loss)!r}",
    digest_size=8)) mod 2**31``: a pure function of the base scenario's ``seed`` and the grid point, so a
    point keeps its seed when the grid around it changes, the same command gives the same runs on any
    number of workers, and one point can be re-run alone with ``--set seed=<its seed>`` (the lockstep runner
    then seeds the two link directions with ``2 seed`` and ``2 seed + 1``).  Distinct points get distinct
    seeds (checked; a collision in 2**31 is never expected for grids of this size).  With ``loss = 0`` and no
    jitter the seed has no effect: the link draws no random numbers that change anything.

Execution
    ``workers > 1`` runs the points in a :class:`concurrent.futures.ProcessPoolExecutor` using the ``fork``
    start method on Linux when the calling process has a single thread (the workers inherit the imported
    modules, so no run pays an import), else ``spawn``.  Workers get the base scenario once (initializer)
    and then only ``(index, arch, delay_ms, loss, seed)`` per run; they send back a small dict of plain
    Python numbers, never the recorded arrays.  BLAS is pinned to one thread before numpy is imported
    (``OPENBLAS_NUM_THREADS=1`` etc., unless the caller set them): 10x10 matrix exponentials are far slower
    with a thread pool fighting the other workers for the cores.  ``workers == 1`` runs in this process.
    A run that raises is recorded with its ``error`` message and ``stable: false``.  A worker process that
    dies (a crash below Python) breaks the pool: the runs not finished by then are recorded the same way,
    with a ``BrokenProcessPool`` error, and the sweep still writes its folder.  The pool then draws the plots.
    Per run the machinery costs a few milliseconds (building and validating the point's scenario, the
    round trip of two small tuples/dicts) against about 2.5 s of lockstep simulation for a 10 s run.

Outputs in the run folder (:func:`write_outputs`): ``results.json`` and ``results.csv`` (one row per run:
``arch, delay_ms, loss, duration_s, seed``, every metric, ``error``, ``wall_time_s``; non-finite values as
JSON ``null`` / an empty CSV cell), ``report.md``, one ``<metric>.png`` per metric, ``scenario.toml`` (the base
scenario) and ``sweep.json`` (grid, workers, timing, commit, versions, units); ``sweep-plan.json`` (the grid
as given and every point with its seed, written before the first run) and ``runs.jsonl`` (a line per run as it
finishes).  Ctrl-C writes the finished runs (``sweep.json``: ``interrupted``) and raises
:class:`SweepInterrupted`; :func:`resume_sweep` (``teleop sweep --resume DIR``) runs only the points missing
from ``runs.jsonl`` and writes what an uninterrupted sweep writes.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy is imported
    os.environ.setdefault(_var, "1")

import concurrent.futures as _cf
import csv
import dataclasses
import datetime as _dt
import hashlib
import io
import json
import math
import multiprocessing
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterable, Sequence, TextIO

from common.config import dump_toml, to_dict
from common.params import ConfigError
from experiments.framework import git_commit, to_jsonable, versions
from link.scenario import ARCHS, BilateralScenario

__all__ = [
    "ARCH_NAMES",
    "DEFAULT_ARCHS",
    "DEFAULT_DELAYS_MS",
    "DEFAULT_LOSSES",
    "KEY_METRICS",
    "Progress",
    "check_grid",
    "grid_points",
    "point_scenario",
    "point_seed",
    "resume_sweep",
    "run_sweep",
    "SweepInterrupted",
    "start_method",
    "summary_table",
    "write_outputs",
]

DEFAULT_ARCHS: tuple[str, ...] = ARCHS
DEFAULT_DELAYS_MS: tuple[float, ...] = (0.0, 1.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0)
DEFAULT_LOSSES: tuple[float, ...] = (0.0, 0.1, 0.3)

ARCH_NAMES = {"a": "force-position", "b": "force-hybrid reflex", "c": "task-based"}

#: Metrics shown in report.md's tables (those that metrics() returns, in this order); all of them go to
#: results.json/csv and get a plot.
KEY_METRICS: tuple[str, ...] = ("rms_position_error", "max_position_error", "rms_force_error", "peak_slave_force",
                                "steady_contact_force", "first_contact_overshoot", "free_motion_drag", "drag_approach",
                                "drag_retract", "felt_stiffness_ratio", "energy_net_out_max", "stable")

#: Columns every record has before the metrics, and after them.
POINT_COLUMNS = ("arch", "delay_ms", "loss", "duration_s", "seed")
TAIL_COLUMNS = ("error", "wall_time_s")

_SEED_MOD = 2 ** 31


# ----------------------------------------------------------------------------------------------------
# grid


def point_seed(base_seed: int, arch: str, delay_ms: float, loss: float, case: tuple = ()) -> int:
    """The seed of one grid point (see the module docstring): blake2b of the base seed and the point; the
    values of the ``--vary`` dimensions (``case``: ``((key, value text), ...)``) join the text when there are
    any, so a grid without them keeps its seeds."""
    text = f"{int(base_seed)}|{arch}|{float(delay_ms)!r}|{float(loss)!r}"
    for key, raw in case:
        text += f"|{key}={raw}"
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") % _SEED_MOD


# ---- the dimensions beyond arch x delay x loss (--vary KEY=V1,V2,...)

#: pseudo-keys of --vary that are not scenario keys: missed ticks injected into both sides' loops, handled as
#: the real processes handle overruns (the node integrates the plant on the held input: ``Node.hold_step``)
MISS_KEYS = {
    "miss.fraction": "fraction of each side's ticks missed (0 to 0.5; each side its own random pattern)",
    "miss.run_ms": "longest run of consecutive missed ticks, ms (runs uniformly 1 tick to this; default 0.1: single)",
}
#: ``link.FIELD`` sets FIELD on both link directions (as the grid's delay and loss do)
LINK_PREFIX = "link."
#: the operator's approach speed: the first rising segment of the hand's keyframed intent takes
#: (rise) / speed, the keyframes and the hold window after it move by the difference (:func:`with_approach_speed`)
APPROACH_KEY = "operator.approach_speed_rad_s"


def with_approach_speed(sc: BilateralScenario, speed: float) -> BilateralScenario:
    """``sc`` with the hand intent's approach (its first rising keyframe segment) at ``speed`` (rad/s; m/s for
    a PEA slave's scaled master, whose intent is in rad all the same) and everything after it, the hold window
    included, moved by the change in the approach's duration. :class:`ConfigError` for a speed outside
    (0, 20], an intent that is not keyframes or has no rising segment, or an approach that would end the
    intent after the run."""
    if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not math.isfinite(speed) \
            or not 0.0 < speed <= 20.0:
        raise ConfigError(f"{APPROACH_KEY}: {speed!r} is not a speed in (0, 20] rad/s")
    hand = sc.master.hand
    it = hand.intent
    if it.kind != "keyframes" or len(it.times_s) < 2:
        raise ConfigError(f"{APPROACH_KEY}: needs a keyframed hand intent (master.hand.intent.kind = "
                          f"\"keyframes\"), the scenario has {it.kind!r}")
    times, vals = list(it.times_s), list(it.values)
    i = next((j for j in range(len(vals) - 1) if vals[j + 1] > vals[j]), None)
    if i is None:
        raise ConfigError(f"{APPROACH_KEY}: the hand's intent has no approach (no rising keyframe segment)")
    shift = (vals[i + 1] - vals[i]) / float(speed) - (times[i + 1] - times[i])
    new_times = times[:i + 1] + [t + shift for t in times[i + 1:]]
    if new_times[-1] > sc.duration_s + 1e-12:
        raise ConfigError(f"{APPROACH_KEY}: at {speed:g} rad/s the intent ends at {new_times[-1]:g} s, after the "
                          f"run's duration_s {sc.duration_s:g} s; lengthen duration_s")
    hw = tuple(float(t) + shift for t in sc.hold_window_s) if sc.hold_window_s[0] >= times[i + 1] \
        else sc.hold_window_s
    new_hand = dataclasses.replace(hand, intent=dataclasses.replace(it, times_s=tuple(new_times)))
    return dataclasses.replace(sc, master=dataclasses.replace(sc.master, hand=new_hand), hold_window_s=hw)


def value_of(raw: str) -> Any:
    """A --vary value's text as the value results.json shows (TOML; a bare word stays text)."""
    import tomllib

    try:
        return tomllib.loads("v = " + raw)["v"]
    except tomllib.TOMLDecodeError:
        return raw


def parse_vary(items: Iterable[str]) -> list[tuple[str, tuple[str, ...]]]:
    """``["KEY=V1,V2", ...]`` -> ``[(KEY, ("V1", "V2")), ...]`` (values kept as text, parsed as TOML later).

    Raises :class:`ConfigError` for a malformed item, an empty list, a key given twice, or a key the grid
    already sets (arch, seed, delay_ms, loss_prob)."""
    out: list[tuple[str, tuple[str, ...]]] = []
    for item in items:
        if not isinstance(item, str) or "=" not in item:
            raise ConfigError(f"--vary {item!r}: expected KEY=V1,V2,... (e.g. master.hand.stiffness=0.05,0.5,2)")
        key, _, rest = item.partition("=")
        key = key.strip()
        vals = tuple(v.strip() for v in rest.split(",")) if rest.strip() else ()
        if not key or not vals or any(v == "" for v in vals):
            raise ConfigError(f"--vary {item!r}: needs a key and at least one value, comma-separated")
        leaf = key.rsplit(".", 1)[-1]
        if key in ("arch", "seed") or (leaf in ("delay_ms", "loss_prob") and
                                       key.split(".", 1)[0] in ("to_slave", "to_master", "link")):
            raise ConfigError(f"--vary {key}: the grid sets it itself (--arch, --delay-ms, --loss; seeds per point)")
        if any(k == key for k, _ in out):
            raise ConfigError(f"--vary {key}: given twice; put all its values in one list")
        out.append((key, tuple(_distinct(vals))))
    return out


def _cases(vary: Sequence[tuple[str, Sequence[str]]]) -> list[tuple]:
    """Every combination of the --vary values, first dimension slowest: ``[((key, raw), ...), ...]``."""
    import itertools

    keys = [k for k, _ in vary]
    return [tuple(zip(keys, combo)) for combo in itertools.product(*[list(v) for _, v in vary])]


def case_label(case: tuple) -> str:
    """``key=value, key=value`` (empty for no --vary)."""
    return ", ".join(f"{k}={raw}" for k, raw in case)


def miss_fraction_of(case: tuple) -> tuple[float, float]:
    """``(fraction, longest run in ms)`` of a case's missed-tick pseudo-keys ((0, 0.1) without them);
    :class:`ConfigError` for a value out of range."""
    d = dict(case)
    frac, run_ms = 0.0, 0.1
    for key, lo, hi in (("miss.fraction", 0.0, 0.5), ("miss.run_ms", 0.1, 50.0)):
        if key not in d:
            continue
        v = value_of(d[key])
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise ConfigError(f"{key}: {d[key]!r} is not a number in [{lo:g}, {hi:g}]")
        if key == "miss.fraction":
            frac = float(v)
        else:
            run_ms = float(v)
    return frac, run_ms


def apply_case(base: BilateralScenario, case: tuple) -> BilateralScenario:
    """``base`` with a case's scenario keys set (``link.FIELD`` on both directions; the miss pseudo-keys are
    left to the run). :class:`ConfigError` names the key."""
    from common.config import apply_overrides

    items = []
    speed = None
    for key, raw in case:
        if key in MISS_KEYS:
            continue
        if key == APPROACH_KEY:
            speed = value_of(raw)
            continue
        if key.startswith("operator."):
            raise ConfigError(f"--vary {key}: not an operator key; the one there is: {APPROACH_KEY}")
        if key.startswith("miss."):
            raise ConfigError(f"--vary {key}: not a missed-tick key; choose from {', '.join(MISS_KEYS)}")
        if key.startswith(LINK_PREFIX):
            leaf = key[len(LINK_PREFIX):]
            items += [f"to_slave.{leaf}={raw}", f"to_master.{leaf}={raw}"]
        else:
            items.append(f"{key}={raw}")
    sc = apply_overrides(base, items) if items else base
    return with_approach_speed(sc, speed) if speed is not None else sc


def _distinct(values: Iterable[Any]) -> list[Any]:
    out: list[Any] = []
    for v in values:
        if v not in out:
            out.append(v)
    return out


def grid_points(base: BilateralScenario, archs: Sequence[str], delays_ms: Sequence[float],
                losses: Sequence[float], vary: Sequence[tuple[str, Sequence[str]]] = ()) -> list[tuple]:
    """The distinct grid points ``(arch, delay_ms, loss, case, seed)``: archs in the given order, delays and
    losses ascending, the ``vary`` cases (:func:`parse_vary`) in their order, innermost.  Raises
    :class:`ConfigError` for an unknown architecture or an empty axis."""
    archs = _distinct(str(a) for a in archs)
    bad = [a for a in archs if a not in ARCHS]
    if bad:
        raise ConfigError(f"arch {bad[0]!r} is not one of {', '.join(ARCHS)}")
    delays = sorted(_distinct(float(d) for d in delays_ms))
    loss_v = sorted(_distinct(float(x) for x in losses))
    for name, axis in (("arch", archs), ("delay_ms", delays), ("loss", loss_v)):
        if not axis:
            raise ConfigError(f"{name}: the sweep needs at least one value")
    cases = _cases(vary)
    pts = [(a, d, x, c, point_seed(base.seed, a, d, x, c)) for a in archs for d in delays for x in loss_v
           for c in cases]
    seeds = [p[4] for p in pts]
    if len(set(seeds)) != len(seeds):  # ~1e-6 for 81 points; never silently reuse a seed
        raise ConfigError(f"seed: the derived seeds of two grid points collide for base seed {base.seed}; "
                          f"choose another seed")
    return pts


def check_grid(base: BilateralScenario, archs: Sequence[str], delays_ms: Sequence[float],
               losses: Sequence[float], vary: Sequence[tuple[str, Sequence[str]]] = ()) -> list[tuple]:
    """:func:`grid_points`, after checking that every point is a valid scenario (:class:`ConfigError`
    naming the point and the key otherwise), so that a bad grid fails before anything runs.

    The axes are independent fields, so each value is checked once (not every combination)."""
    pts = grid_points(base, archs, delays_ms, losses, vary)
    checks = [(f"arch={a}", {"arch": a}, {}) for a in _distinct(p[0] for p in pts)]
    checks += [(f"delay_ms={d:g}", {}, {"delay_ms": d}) for d in _distinct(p[1] for p in pts)]
    checks += [(f"loss={x:g}", {}, {"loss_prob": x}) for x in _distinct(p[2] for p in pts)]
    for what, top, link in checks:
        try:
            _replace(base, top, link)
        except ConfigError as e:
            raise ConfigError(f"grid value {what}: {e}") from None
    for key, vals in vary:
        for raw in vals:
            try:
                apply_case(base, ((key, raw),))
                miss_fraction_of(((key, raw),))
            except ConfigError as e:
                raise ConfigError(f"--vary {key}={raw}: {e}") from None
    return pts


def _replace(base: BilateralScenario, top: dict, link: dict) -> BilateralScenario:
    """``base`` with top-level ``top`` and, on both link directions, ``link`` changed (validated; a
    :class:`ConfigError` names the dotted key, e.g. ``to_slave.delay_ms``)."""
    new = dict(top)
    for name in ("to_slave", "to_master") if link else ():
        try:
            new[name] = dataclasses.replace(getattr(base, name), **link)
        except ConfigError as e:
            msg = str(e)
            head = type(getattr(base, name)).__name__ + "."
            raise ConfigError(name + "." + msg[len(head):] if msg.startswith(head) else f"{name}: {msg}") from None
    try:
        return dataclasses.replace(base, **new)
    except ConfigError as e:
        msg = str(e)
        head = type(base).__name__ + "."
        raise ConfigError(msg[len(head):] if msg.startswith(head) else msg) from None


def point_scenario(base: BilateralScenario, arch: str, delay_ms: float, loss: float,
                   seed: int | None = None, case: tuple = ()) -> BilateralScenario:
    """``base`` with a case's --vary keys, then ``arch``, both directions' ``delay_ms`` and ``loss_prob``, and
    the point's seed."""
    if seed is None:
        seed = point_seed(base.seed, arch, delay_ms, loss, case)
    return _replace(apply_case(base, case), {"arch": arch, "seed": int(seed)},
                    {"delay_ms": float(delay_ms), "loss_prob": float(loss)})


def point_misses(sc: BilateralScenario, case: tuple) -> tuple[Any, Any]:
    """The missed-tick patterns ``(master, slave)`` of a case (None, None without ``miss.fraction``): each side
    its own pattern (:func:`experiments.lockstep.miss_pattern`), seeded from the point's seed."""
    frac, run_ms = miss_fraction_of(case)
    if frac <= 0.0:
        return None, None
    from experiments.lockstep import miss_pattern

    n = int(round(sc.duration_s / sc.dt_s))
    longest = max(1, int(round(run_ms * 1e-3 / sc.dt_s)))
    return (miss_pattern(n, frac, (1, longest), seed=2 * sc.seed + 101),
            miss_pattern(n, frac, (1, longest), seed=2 * sc.seed + 102))


# ----------------------------------------------------------------------------------------------------
# one run (in a worker or in-process)


def _simulate(sc: BilateralScenario, miss_master=None, miss_slave=None) -> tuple[dict, dict]:
    """Run one scenario through the node policy and score it: ``(metrics, units)``.  Tests replace it to
    inject failures."""
    from experiments import lockstep
    from experiments.fused import run_nodes_fused

    return lockstep.metrics(sc, run_nodes_fused(sc, miss_master, miss_slave))


def _plain(v: Any) -> Any:
    """A metric value as a plain Python bool/int/float/str (non-finite floats kept as float)."""
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, int):
        return int(v)
    if isinstance(v, float):
        return float(v)
    item = getattr(v, "item", None)  # numpy scalar
    if callable(item):
        return _plain(item())
    return str(v)


_base: BilateralScenario | None = None


def _init_worker(base: BilateralScenario) -> None:
    global _base
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's business: it stops the pool
    _base = base


def _run_point(task: tuple) -> tuple[int, dict, dict]:
    """:func:`run_point` on the base scenario this worker was started with."""
    return run_point(_base, task)


def run_point(base: BilateralScenario, task: tuple) -> tuple[int, dict, dict]:
    """One grid point ``(index, arch, delay_ms, loss, case, seed)`` of ``base`` -> ``(index, record, units)``;
    never raises for a failing run.  What a local worker and a cluster worker both run."""
    i, arch, delay, loss, case, seed = task
    t0 = time.perf_counter()
    units: dict = {}
    rec: dict[str, Any] = {}
    try:
        sc = point_scenario(base, arch, delay, loss, seed, case)
        mm, ms = point_misses(sc, case)
        m, units = _simulate(sc, mm, ms) if mm is not None else _simulate(sc)
        rec.update({str(k): _plain(v) for k, v in m.items()})
        rec["error"] = None
    except Exception as e:  # noqa: BLE001 -- a failing run is a result, not the end of the sweep
        rec = {"stable": False, "error": f"{type(e).__name__}: {e}".strip()}
    rec["wall_time_s"] = round(time.perf_counter() - t0, 4)
    return i, rec, {str(k): str(v) for k, v in dict(units or {}).items()}


# ----------------------------------------------------------------------------------------------------
# progress


def _hms(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """A text progress bar ``[#####.....] done/total pct elapsed ETA`` on ``stream`` (stderr).

    On a TTY it is redrawn in place at every update; otherwise one line is printed each time another ~10 %
    of the runs has finished (and at the end).
    """

    WIDTH = 30

    def __init__(self, total: int, stream: TextIO | None = None, label: str = "sweep",
                 enabled: bool = True) -> None:
        self.total, self.done, self.label, self.enabled = total, 0, label, enabled
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty()) if callable(isatty) else False
        self.t0 = time.perf_counter()
        self._next_decile = 1
        self._last = 0
        if self.enabled and self.tty:
            self._draw()

    def _line(self) -> str:
        el = time.perf_counter() - self.t0
        frac = self.done / self.total if self.total else 1.0
        eta = el / self.done * (self.total - self.done) if self.done else float("nan")
        eta_s = _hms(eta) if math.isfinite(eta) else "?"
        n = int(round(self.WIDTH * frac))
        return (f"{self.label} [{'#' * n}{'.' * (self.WIDTH - n)}] {self.done}/{self.total} {frac:4.0%} "
                f"elapsed {_hms(el)} ETA {eta_s}")

    def _draw(self) -> None:
        line = self._line()
        self.stream.write("\r" + line.ljust(self._last))  # blank out a longer previous line
        self._last = len(line)
        self.stream.flush()

    def close(self) -> None:
        """End an unfinished bar's line (a run interrupted midway), so the next message starts afresh."""
        if self.enabled and self.tty and self.done < self.total:
            self.stream.write("\n")
            self.stream.flush()

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        if self.tty:
            self._draw()
            if self.done >= self.total:
                self.stream.write("\n")
                self.stream.flush()
            return
        if self.total and (self.done * 10 >= self._next_decile * self.total or self.done >= self.total):
            while self.done * 10 >= self._next_decile * self.total:
                self._next_decile += 1
            self.stream.write(self._line() + "\n")
            self.stream.flush()


# ----------------------------------------------------------------------------------------------------
# the sweep


def start_method() -> str:
    """``"fork"`` on Linux when this process runs a single thread (forking a threaded process can deadlock
    the child on a lock some other thread held), else ``"spawn"``."""
    if sys.platform.startswith("linux") and threading.active_count() == 1 \
            and "fork" in multiprocessing.get_all_start_methods():
        return "fork"
    return "spawn"


def default_workers() -> int:
    """The number of CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def failed_record(msg: str) -> dict:
    return {"stable": False, "error": msg, "wall_time_s": None}


def _pool(base: BilateralScenario, workers: int, n_tasks: int, info: dict) -> _cf.ProcessPoolExecutor | None:
    """The worker processes (None: run in this process)."""
    if workers <= 1 or n_tasks <= 1:
        info["start_method"] = "in-process"
        return None
    method = start_method()
    info["start_method"] = method
    if method == "fork":
        # load the compiled core here once (numba loads a cached kernel at its first call, not at import), so
        # that forked workers inherit it instead of each loading it again before its first run
        import dataclasses as _dc

        from experiments.fused import run_nodes_fused
        run_nodes_fused(_dc.replace(base, duration_s=2 * base.dt_s))

    return _cf.ProcessPoolExecutor(max_workers=min(workers, n_tasks),
                                   mp_context=multiprocessing.get_context(method),
                                   initializer=_init_worker, initargs=(base,))


def _kill(ex: _cf.ProcessPoolExecutor | None) -> None:
    """Stop our own worker processes now (Ctrl-C or an error in the parent)."""
    if ex is None:
        return
    for p in list((getattr(ex, "_processes", None) or {}).values()):
        p.terminate()
    ex.shutdown(wait=False, cancel_futures=True)


def _execute(base: BilateralScenario, tasks: list[tuple], ex: _cf.ProcessPoolExecutor | None,
             progress: Progress, out: dict[int, tuple[dict, dict]] | None = None,
             journal: "Journal | None" = None, cluster=None) -> dict[int, tuple[dict, dict]]:
    """Run the tasks into ``out`` (``index -> (record, units)``, filled as runs finish, so that a caller
    interrupted by Ctrl-C still holds the finished ones), each also appended to ``journal``; on ``cluster``'s
    workers when given (:class:`experiments.cluster.Cluster`), else on ``ex``'s, else in this process."""
    out = {} if out is None else out

    def done(task: tuple, rec: dict, units: dict) -> None:
        out[task[0]] = (rec, units)
        if journal is not None:
            journal.append(task, rec, units)
        progress.update()

    if cluster is not None:
        cluster.run(base, tasks, done)
        return out
    if ex is None:
        global _base
        saved, _base = _base, base
        try:
            for task in tasks:
                _, rec, units = _run_point(task)
                done(task, rec, units)
        finally:
            _base = saved
        return out
    futs = {ex.submit(_run_point, t): t for t in tasks}
    for fut in _cf.as_completed(futs):
        try:
            _, rec, units = fut.result()
        except Exception as e:  # noqa: BLE001 -- a dead worker (BrokenProcessPool) or a pickling error
            rec, units = failed_record(f"{type(e).__name__}: {e}".strip()), {}
        done(futs[fut], rec, units)
    return out


# ----------------------------------------------------------------------------------------------------
# the journal: runs kept as they finish, and --resume

#: The run folder's files that let a sweep go on: the plan (grid and points) and one line per finished run.
PLAN_FILE = "sweep-plan.json"
JOURNAL_FILE = "runs.jsonl"


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during the runs: the finished ones are written (``done`` of ``total``) into ``out``."""

    def __init__(self, done: int, total: int, out: Path | None) -> None:
        super().__init__(f"interrupted after {done} of {total} runs")
        self.done, self.total, self.out = done, total, out


def _point_json(pt: tuple) -> list:
    arch, delay, loss, case, seed = pt
    return [arch, delay, loss, [list(kv) for kv in case], seed]


def write_plan(out: Path, base: BilateralScenario, archs: Sequence[str], delays_ms: Sequence[float],
               losses: Sequence[float], vary: Sequence[tuple[str, Sequence[str]]], pts: list[tuple]) -> None:
    """The sweep's plan (its grid as given and every point with its seed) and its base scenario, written
    before the first run, so that ``teleop sweep --resume DIR`` can rebuild exactly this grid."""
    _write_text(out / PLAN_FILE, json.dumps({
        "format": 1, "archs": list(archs), "delays_ms": [float(d) for d in delays_ms],
        "losses": [float(x) for x in losses], "vary": [[k, list(v)] for k, v in vary],
        "points": [_point_json(p) for p in pts]}, indent=1) + "\n")
    _write_scenario(out, base)


class Journal:
    """``runs.jsonl``: one JSON line per finished run (``{"i", "point", "record", "units"}``), flushed at once,
    so that Ctrl-C, a killed sweep or a crash keeps every run that ended."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._f = open(self.path, "a", encoding="utf-8")

    def append(self, task: tuple, rec: dict, units: dict) -> None:
        i, arch, delay, loss, case, seed = task
        line = json.dumps({"i": i, "point": _point_json((arch, delay, loss, case, seed)),
                           "record": to_jsonable(rec), "units": units}, allow_nan=False, ensure_ascii=False)
        self._f.write(line + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def read_resume(out: Path) -> tuple[BilateralScenario, dict, dict[int, tuple[dict, dict]], list[str]]:
    """What ``--resume DIR`` goes on from: the base scenario, the plan, the runs already finished
    (``index -> (record, units)``) and warnings (a torn last line, a duplicate).  Raises :class:`ConfigError`
    naming the file and the problem for a folder that is not a sweep's, or whose runs do not match its plan."""
    from common.config import load_toml, merge

    out = Path(out)
    plan_path = out / PLAN_FILE
    if not out.is_dir():
        raise ConfigError(f"--resume {out}: not a directory")
    if not plan_path.is_file():
        raise ConfigError(f"--resume {out}: no {PLAN_FILE} (not a sweep folder, or one written before sweeps "
                          f"kept a plan)")
    try:
        plan = json.loads(plan_path.read_text(encoding="utf-8"))
        if plan.get("format") != 1 or not isinstance(plan.get("points"), list):
            raise ValueError("unknown format")
    except (OSError, ValueError) as e:
        raise ConfigError(f"{plan_path}: not a sweep plan ({e})") from None
    try:
        base = merge(BilateralScenario(), load_toml(out / "scenario.toml"))
    except ConfigError as e:
        raise ConfigError(f"{out / 'scenario.toml'}: {e}") from None
    vary = [(str(k), tuple(str(v) for v in vals)) for k, vals in plan.get("vary", [])]
    pts = check_grid(base, plan["archs"], plan["delays_ms"], plan["losses"], vary)
    if [_point_json(p) for p in pts] != plan["points"]:
        raise ConfigError(f"{plan_path}: this version derives other points or seeds from the plan's grid; "
                          f"start the sweep afresh")
    done: dict[int, tuple[dict, dict]] = {}
    warnings: list[str] = []
    jpath = out / JOURNAL_FILE
    lines = jpath.read_text(encoding="utf-8").splitlines() if jpath.is_file() else []
    for n, line in enumerate(lines, 1):
        try:
            row = json.loads(line)
        except ValueError as e:
            if n == len(lines):   # the last line of a sweep killed while writing it
                warnings.append(f"{jpath}: line {n} is incomplete ({e}); that run is done again")
                continue
            raise ConfigError(f"{jpath}: line {n}: not JSON ({e})") from None
        try:
            i = int(row["i"])
            if not 0 <= i < len(pts) or row["point"] != plan["points"][i]:
                raise ValueError(f"run {i} is not the plan's point {i}")
            rec, units = dict(row["record"]), dict(row["units"])
        except KeyError as e:
            raise ConfigError(f"{jpath}: line {n}: no {e.args[0]!r} field") from None
        except (ValueError, TypeError) as e:
            raise ConfigError(f"{jpath}: line {n}: {e}") from None
        if i in done:
            warnings.append(f"{jpath}: line {n}: run {i} is there twice; the later is kept")
        done[i] = (rec, units)
    return base, plan, done, warnings


def _records(base: BilateralScenario, pts: list[tuple], results: dict[int, tuple[dict, dict]]
             ) -> tuple[list[dict], dict[str, str], list[str]]:
    """Records in grid order with the same columns each (null where a run has no value)."""
    metric_keys: list[str] = []
    units: dict[str, str] = {}
    idx = sorted(results)          # all of them, or those finished before an interruption
    for i in idx:
        rec, u = results[i]
        for k in rec:
            if k not in TAIL_COLUMNS and k not in metric_keys:
                metric_keys.append(k)
        for k, v in u.items():
            units.setdefault(k, v)
    # keys of successful runs first (metrics()'s own order), those only failures have (stable) after
    ok_first = [k for i in idx if results[i][0].get("error") is None for k in results[i][0]]
    ordered = _distinct([k for k in ok_first if k not in TAIL_COLUMNS] + metric_keys)
    recs = []
    for i in idx:
        arch, delay, loss, case, seed = pts[i]
        rec, _ = results[i]
        row: dict[str, Any] = {"arch": arch, "delay_ms": delay, "loss": loss}
        for key, raw in case:                 # the --vary dimensions, each a column named by its key
            row[key] = value_of(raw)
        row.update({"duration_s": base.duration_s, "seed": seed})
        for k in ordered:
            if k in POINT_COLUMNS:
                continue
            row[k] = rec.get(k)
        for k in TAIL_COLUMNS:
            row[k] = rec.get(k)
        recs.append(to_jsonable(row))
    return recs, units, [k for k in ordered if k not in POINT_COLUMNS]


def run_sweep(base: BilateralScenario, archs: Sequence[str] = DEFAULT_ARCHS,
              delays_ms: Sequence[float] = DEFAULT_DELAYS_MS, losses: Sequence[float] = DEFAULT_LOSSES,
              workers: int | None = None, out_dir: str | os.PathLike | None = None,
              progress: bool = True, *, plots: bool | str = True,
              vary: Sequence[tuple[str, Sequence[str]]] = (), cluster: str | None = None,
              _done: dict[int, tuple[dict, dict]] | None = None) -> list[dict]:
    """Run the grid and return one JSON-ready record per distinct point, in grid order (arch, then delay,
    then loss, then the ``vary`` cases: :func:`parse_vary`).  With ``out_dir`` the run folder is written too
    (see :func:`write_outputs`; ``plots``: which PNGs, :data:`PLOT_SETS`; ``False`` leaves them out, they take
    about as long as a few short
    runs), and every run is appended to its ``runs.jsonl`` as it finishes.

    ``workers`` defaults to the number of CPUs; 1 runs in this process.  Raises :class:`ConfigError` if a
    grid point is not a valid scenario (checked for all points before anything runs); a run that fails
    while running is recorded, never raised.  Ctrl-C (KeyboardInterrupt) stops the workers, writes the
    finished runs into the folder (``sweep.json`` says ``interrupted``) and raises :class:`SweepInterrupted`;
    :func:`resume_sweep` goes on from there.

    ``cluster``: the address of a Dask scheduler (:mod:`experiments.cluster`); the runs then go to its
    workers (``workers`` is ignored) and give the same records as the local pool; this process keeps the
    journal and writes the folder.
    """
    if workers is None:
        workers = default_workers()
    if int(workers) != workers or workers < 1:
        raise ConfigError(f"workers: must be an integer >= 1, got {workers!r}")
    workers = int(workers)
    vary = [(str(k), tuple(str(v) for v in vals)) for k, vals in vary]
    _plot_set(plots)
    pts = check_grid(base, archs, delays_ms, losses, vary)
    out = None
    journal = None
    results: dict[int, tuple[dict, dict]] = dict(_done or {})
    if out_dir is not None:
        from experiments.framework import _prepare_out_dir

        out = _prepare_out_dir(out_dir, "sweep")
        if _done is None:               # a fresh sweep: its own plan, an empty journal
            write_plan(out, base, archs, delays_ms, losses, vary, pts)
            (out / JOURNAL_FILE).unlink(missing_ok=True)
        journal = Journal(out / JOURNAL_FILE)
    tasks = [(i, a, d, x, c, s) for i, (a, d, x, c, s) in enumerate(pts) if i not in results]
    info: dict[str, Any] = {}
    started = _dt.datetime.now().astimezone()
    ex = None
    cl = None
    if cluster is not None and tasks:
        from experiments.cluster import connect

        try:
            cl = connect(cluster, stream=sys.stderr if progress else None)
        except BaseException:
            if journal is not None:
                journal.close()
            raise
        info["start_method"] = f"cluster {cl.address}"
        info["cluster"] = cl.describe()
        workers = int(info["cluster"]["slots"])
    bar = Progress(len(tasks), enabled=progress)
    t0 = time.perf_counter()
    try:
        if cl is None:
            ex = _pool(base, workers, len(tasks), info)
        _execute(base, tasks, ex, bar, results, journal, cluster=cl)
    except KeyboardInterrupt:
        _kill(ex)
        bar.close()
        if out is not None:
            recs, units, metric_keys = _records(base, pts, results)
            meta = _meta(pts, vary, recs, workers, len(tasks), info, base, metric_keys, units, started,
                         time.perf_counter() - t0, len(_done or {}))
            meta["interrupted"] = {"runs_done": len(results), "runs_planned": len(pts)}
            write_outputs(out, base, recs, meta, plots=False)
        raise SweepInterrupted(len(results), len(pts), out) from None
    except BaseException:
        _kill(ex)
        bar.close()
        raise
    finally:
        if journal is not None:
            journal.close()
        if cl is not None:
            cl.close()
    try:
        elapsed = time.perf_counter() - t0
        recs, units, metric_keys = _records(base, pts, results)
        if out is not None:
            meta = _meta(pts, vary, recs, workers, len(tasks), info, base, metric_keys, units, started, elapsed,
                         len(_done or {}))
            write_outputs(out, base, recs, meta, plots=plots, executor=ex)
    except BaseException:
        _kill(ex)
        raise
    if ex is not None:
        ex.shutdown(wait=True)
    return recs


def _meta(pts: list[tuple], vary: Sequence[tuple[str, Sequence[str]]], recs: list[dict], workers: int,
          n_tasks: int, info: dict, base: BilateralScenario, metric_keys: list[str], units: dict,
          started: _dt.datetime, elapsed: float, n_resumed: int) -> dict:
    return {
        "grid": {"archs": _distinct(p[0] for p in pts), "delays_ms": _distinct(p[1] for p in pts),
                 "losses": _distinct(p[2] for p in pts),
                 **({"vary": [{"key": k, "values": [value_of(v) for v in vals]} for k, vals in vary]}
                    if vary else {})},
        "n_runs": len(recs),
        "n_failed": sum(1 for r in recs if r.get("error")),
        "workers": max(1, min(workers, n_tasks)),
        "start_method": info.get("start_method"),
        **({"cluster": info["cluster"]} if "cluster" in info else {}),
        "base_seed": base.seed,
        "seed_rule": "seed = int.from_bytes(blake2b(f'{base_seed}|{arch}|{float(delay_ms)!r}|"
                     "{float(loss)!r}' + ''.join(f'|{key}={value text}' for each --vary key), "
                     "digest_size=8), 'big') % 2**31",
        "per_point_keys": ["arch", "seed", "to_slave.delay_ms", "to_slave.loss_prob",
                           "to_master.delay_ms", "to_master.loss_prob"] + [k for k, _ in vary],
        "metrics": metric_keys,
        "units": units,
        "started_at": started.isoformat(timespec="milliseconds"),
        "elapsed_s": round(elapsed, 3),
        **({"resumed": {"runs_kept": n_resumed, "runs_run": len(recs) - n_resumed}} if n_resumed else {}),
        "commit": git_commit(),
        "versions": versions(),
    }


def resume_sweep(out_dir: str | os.PathLike, workers: int | None = None, progress: bool = True, *,
                 plots: bool | str = True, cluster: str | None = None) -> tuple[list[dict], list[str]]:
    """Go on with the sweep in ``out_dir`` (interrupted, killed, or complete: then nothing runs again): its
    plan's grid, its base scenario, the runs of its ``runs.jsonl`` kept and the others run.  The records
    equal an uninterrupted sweep's (seeds are per point), apart from ``wall_time_s``.  Returns the records
    and the warnings of :func:`read_resume`."""
    base, plan, done, warnings = read_resume(Path(out_dir))
    vary = [(str(k), tuple(str(v) for v in vals)) for k, vals in plan.get("vary", [])]
    recs = run_sweep(base, plan["archs"], plan["delays_ms"], plan["losses"], workers=workers, out_dir=out_dir,
                     progress=progress, plots=plots, vary=vary, cluster=cluster, _done=done)
    return recs, warnings


# ----------------------------------------------------------------------------------------------------
# outputs


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def results_csv(recs: list[dict]) -> str:
    """The records as CSV: a header of the columns; ``true``/``false``; ``repr`` floats; null as empty."""
    cols = list(recs[0]) if recs else list(POINT_COLUMNS)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in recs:
        w.writerow([_csv_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def _write_scenario(out: Path, base: BilateralScenario) -> None:
    _write_text(out / "scenario.toml", dump_toml(
        to_dict(base),
        header="base scenario of a delay sweep (teleop sweep); per grid point the sweep sets arch, seed\n"
               "and, on both to_slave and to_master, delay_ms and loss_prob (see sweep.json)\n"
               "re-run with: teleop sweep --scenario scenario.toml"))


#: which PNGs a sweep draws: ``key`` (the default: the overview and each of :data:`KEY_METRICS` that varies),
#: ``all`` (the overview and every metric that varies: the verdict's diagnostics too), ``none``
PLOT_SETS = ("key", "all", "none")


def _plot_set(plots: bool | str) -> str:
    if plots is True:
        return "key"
    if plots is False:
        return "none"
    if plots not in PLOT_SETS:
        raise ConfigError(f"plots: {plots!r} is not one of {', '.join(PLOT_SETS)}")
    return str(plots)


def write_outputs(out: Path, base: BilateralScenario, recs: list[dict], meta: dict, plots: bool | str = True,
                  executor: _cf.Executor | None = None) -> None:
    """Write results.json/csv, scenario.toml, sweep.json, report.md and the plots into ``out`` (the plots
    drawn by ``executor``'s workers when given: the sweep's pool, idle by then)."""
    out = Path(out)
    _write_text(out / "results.json", json.dumps(recs, indent=1, allow_nan=False, ensure_ascii=False) + "\n")
    _write_text(out / "results.csv", results_csv(recs))
    _write_scenario(out, base)
    meta = dict(meta)
    which = _plot_set(plots)
    meta["plots"] = _plots(out, recs, meta, executor, which) if which != "none" else []
    _write_text(out / "sweep.json", json.dumps(to_jsonable(meta), indent=2, allow_nan=False,
                                               ensure_ascii=False) + "\n")
    _write_text(out / "report.md", report_md(base, recs, meta))


# ---- report


_DISPLAY_UNITS = {"rad": ("mrad", 1e3), "N·m": ("mN·m", 1e3), "m": ("mm", 1e3), "N": ("mN", 1e3)}


def _shown_unit(unit: str | None) -> tuple[str, float]:
    if unit in _DISPLAY_UNITS:
        return _DISPLAY_UNITS[unit]
    return (unit or "", 1.0)


def _cell(v: Any, scale: float = 1.0) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, (int, float)):
        x = v * scale
        if isinstance(v, int) and scale == 1.0:
            return str(v)
        return f"{x:.4g}"
    return str(v)


def _num(v: float) -> str:
    return f"{v:g}"


def vary_keys(recs: list[dict]) -> list[str]:
    """The --vary dimensions of a sweep's records: their columns between ``loss`` and ``duration_s``."""
    if not recs:
        return []
    cols = list(recs[0])
    try:
        return cols[cols.index("loss") + 1:cols.index("duration_s")]
    except ValueError:
        return []


def case_of(r: dict, keys: Sequence[str]) -> tuple:
    """A record's --vary case as ``((key, value), ...)`` (values as in results.json)."""
    return tuple((k, r.get(k)) for k in keys)


def _case_text(case: tuple) -> str:
    return ", ".join(f"{k}={_num(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v}"
                     for k, v in case)


def boundaries(recs: list[dict]) -> dict[tuple, dict]:
    """Per (arch, loss, case): ``first`` = the smallest delay whose run is not stable (None: stable throughout),
    ``unstable`` = every delay that is not stable, ``recovered`` = larger delays that are stable again,
    ``failed`` = delays whose run raised. ``case`` is the record's --vary values (:func:`case_of`; ``()``
    without --vary)."""
    keys = vary_keys(recs)
    out: dict[tuple, dict] = {}
    for r in recs:
        key = (r["arch"], r["loss"], case_of(r, keys))
        b = out.setdefault(key, {"first": None, "unstable": [], "recovered": [], "failed": [], "n": 0,
                                 "n_stable": 0})
        b["n"] += 1
        stable = r.get("stable") is True
        b["n_stable"] += stable
        if r.get("error"):
            b["failed"].append(r["delay_ms"])
        if not stable:
            b["unstable"].append(r["delay_ms"])
            if b["first"] is None or r["delay_ms"] < b["first"]:
                b["first"] = r["delay_ms"]
    for r in recs:
        b = out[(r["arch"], r["loss"], case_of(r, keys))]
        if b["first"] is not None and r["delay_ms"] > b["first"] and r.get("stable") is True:
            b["recovered"].append(r["delay_ms"])
    return out


def _boundary_text(b: dict | None) -> str:
    if b is None:
        return "not run (interrupted)"
    if b["first"] is None:
        return "stable throughout"
    s = f"{_num(b['first'])} ms"
    if b["first"] in b["failed"]:
        s += " (run failed)"
    if b["recovered"]:  # not monotonic in the delay: say which delays are not stable
        s += f" (not monotonic: not stable at {', '.join(_num(d) for d in sorted(b['unstable']))} ms)"
    return s


def _scenario_lines(base: BilateralScenario) -> list[str]:
    """Keys of ``base`` that differ from ``BilateralScenario()`` (except the per-point ones)."""
    def flat(d: dict, prefix: str = "") -> dict:
        o = {}
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                o.update(flat(v, key + "."))
            else:
                o[key] = v
        return o

    per_point = {"arch", "seed", "to_slave.delay_ms", "to_slave.loss_prob", "to_master.delay_ms",
                 "to_master.loss_prob"}
    try:
        ref = flat(to_dict(BilateralScenario()))
    except ConfigError:
        ref = {}
    cur = flat(to_dict(base))
    return [f"`{k} = {v!r}`" for k, v in cur.items() if k not in per_point and ref.get(k, object()) != v]


def report_md(base: BilateralScenario, recs: list[dict], meta: dict) -> str:
    units = meta.get("units", {})
    metric_keys = [k for k in meta.get("metrics", []) if k != "error"]
    key = [k for k in KEY_METRICS if k in metric_keys] or [
        k for k in metric_keys if any(isinstance(r.get(k), (int, float)) for r in recs)]
    grid = meta["grid"]
    L: list[str] = []
    L.append("# Delay sweep")
    L.append("")
    changed = _scenario_lines(base)
    L.append(f"Scenario: the default sweep scenario (`BilateralScenario`: unscaled RE-40 pair, 2 N·m/rad wall at "
             f"1 rad, push-hold-retract) with "
             + (", ".join(changed) if changed else "no changes")
             + f"; duration {base.duration_s:g} s, dt {base.dt_s:g} s, slave force limit "
               f"{base.slave.force_limit * 1e3:g} mN·m (what b's reflex holds the contact force to; a and c "
               f"have no force limit), base seed {base.seed} (full base scenario: `scenario.toml`).")
    L.append("")
    if "overview.png" in (meta.get("plots") or []):
        L.append("![The architectures at a glance: where each is stable, peak force over the limit, tracking "
                 "error, drag during the approach](overview.png)")
        L.append("")
    delays = ", ".join(_num(d) for d in grid["delays_ms"])
    vary_txt = "".join(f" x {v['key']} {', '.join(_num(x) if isinstance(x, (int, float)) else str(x) for x in v['values'])}"
                       for v in grid.get("vary", []))
    L.append(f"Grid: arch {', '.join(grid['archs'])} x one-way delay {delays} ms "
             f"(each direction) x loss {', '.join(_num(x) for x in grid['losses'])} (each direction)"
             f"{vary_txt} = {meta['n_runs']} runs, each with its own seed (see `sweep.json`: seed_rule).")
    L.append("")
    L.append(f"Took {meta['elapsed_s']:.1f} s on {meta['workers']} worker{'s' if meta['workers'] != 1 else ''} "
             f"({meta.get('start_method')}); {meta.get('n_failed', 0)} run(s) failed.")
    if meta.get("resumed"):
        r = meta["resumed"]
        L.append(f"Resumed (`teleop sweep --resume`): {r['runs_kept']} runs kept from the interrupted sweep's "
                 f"`runs.jsonl`, {r['runs_run']} run now; the time above is this invocation's.")
    if meta.get("interrupted"):
        it = meta["interrupted"]
        L.append("")
        L.append(f"**Interrupted: {it['runs_done']} of {it['runs_planned']} runs finished** (the tables below "
                 f"hold only those; no plots). Go on with `teleop sweep --resume <this folder>`.")
    L.append("")
    bd = boundaries(recs)
    L.append("## Stability boundary")
    L.append("")
    L.append("Smallest one-way delay at which the run is not stable (`stable` false or the run failed), per loss.")
    L.append("")
    vk = vary_keys(recs)
    cases = _distinct(case_of(r, vk) for r in recs)
    L.append("| arch | " + ("case | " if vk else "") + " | ".join(f"loss {_num(x)}" for x in grid["losses"]) + " |")
    L.append("|---|" + ("---|" if vk else "") + "---|" * len(grid["losses"]))
    for a in grid["archs"]:
        for c in cases:
            L.append(f"| {a} ({ARCH_NAMES.get(a, a)}) | " + (f"{_case_text(c)} | " if vk else "")
                     + " | ".join(_boundary_text(bd.get((a, x, c))) for x in grid["losses"]) + " |")
    L.append("")
    by_point = {(r["arch"], r["delay_ms"], r["loss"], case_of(r, vk)): r for r in recs}
    heads = []
    for k in key:
        u, _ = _shown_unit(units.get(k))
        heads.append(f"{k} [{u}]" if u and k != "stable" else k)
    for a in grid["archs"]:
        L.append(f"## Architecture {a}: {ARCH_NAMES.get(a, a)}")
        L.append("")
        for x, c in [(x, c) for x in grid["losses"] for c in cases]:
            L.append(f"### {a}, loss {_num(x)}{', ' + _case_text(c) if c else ''}: stability boundary "
                     f"{_boundary_text(bd.get((a, x, c)))}")
            L.append("")
            L.append("| delay [ms] | " + " | ".join(heads) + " |")
            L.append("|---:|" + "---:|" * len(heads))
            for d in grid["delays_ms"]:
                r = by_point.get((a, d, x, c))
                if r is None:              # an interrupted sweep's point not run yet
                    L.append(f"| {_num(d)} | " + " | ".join("not run" for _ in key) + " |")
                    continue
                cells = [_cell(r.get(k), _shown_unit(units.get(k))[1]) for k in key]
                L.append(f"| {_num(d)} | " + " | ".join(cells) + " |")
            L.append("")
    L += _verdict_lines(recs, units)
    failed = [r for r in recs if r.get("error")]
    if failed:
        L.append("## Failed runs")
        L.append("")
        for r in failed:
            c = case_of(r, vk)
            L.append(f"- arch {r['arch']}, delay {_num(r['delay_ms'])} ms, loss {_num(r['loss'])}"
                     f"{', ' + _case_text(c) if c else ''}, seed {r['seed']}: {r['error']}")
        L.append("")
    if meta.get("plots"):
        L.append("## Plots")
        L.append("")
        L.append(" ".join(f"[{p}]({p})" for p in meta["plots"]))
        L.append("")
    same = constant_metrics(recs, metric_keys)
    if same and len(recs) > 1:
        L.append("## The same in every run (not plotted)")
        L.append("")
        L.append(", ".join(f"`{k}` = {_cell(v, _shown_unit(units.get(k))[1])}"
                           f"{' ' + _shown_unit(units.get(k))[0] if units.get(k) and not isinstance(v, bool) else ''}"
                           for k, v in same.items()))
        L.append("")
    return "\n".join(L)


def why_not_stable(r: dict, units: dict) -> str:
    """One line saying why a run is not stable, from the whole-run verdict's metrics
    (:mod:`experiments.verdict`); empty for a run without them."""
    from experiments.verdict import SIGNALS

    parts = []
    if r.get("error"):
        parts.append("the run failed")
    if r.get("bounded") is False:
        parts.append("a signal is not finite or leaves its bound")
    if r.get("hold_limit_cycle"):
        n = r.get("contact_reentries_in_hold")
        parts.append("contact limit cycle in the hold ("
                     + (f"{n} re-entries)" if isinstance(n, int) and n > 2 else
                        "contact force peak-to-peak >= 50 % of its mean)"))
    i = r.get("oscillation_signal")
    if r.get("oscillating") and isinstance(i, int) and 0 <= i < len(SIGNALS):
        sig = SIGNALS[i]
        u, scale = _shown_unit({"x_m": "rad", "f_m": "N·m"}.get(sig, units.get("peak_slave_force") if sig == "f_s"
                                                             else units.get("rms_position_error")))
        cf = r.get("oscillation_contact_fraction") or 0.0
        g = r.get("oscillation_growth_per_cycle") or 0.0
        parts.append(f"{r.get('oscillation_count')} oscillating signal(s), the worst {sig}: amplitude "
                     f"{r['oscillation_amplitude'] * scale:.3g} {u} (largest "
                     f"{(r.get('oscillation_peak_amplitude') or 0) * scale:.3g} {u}; "
                     f"{r.get('oscillation_amplitude_ratio', 0):.3g}x its threshold) at {r.get('oscillation_frequency_hz', 0):.3g} Hz, "
                     f"{r.get('oscillation_start_s', 0):.2f}-{r.get('oscillation_end_s', 0):.2f} s, "
                     f"{'contact' if cf >= 0.5 else 'free space'} ({100 * cf:.0f} % in contact), x{g:.3g} a cycle")
    if r.get("release_settled") is False:
        parts.append("not at rest 1 s after the operator let go (then x_m moved {:.3g} rad, x_s {:.3g} peak to peak; "
                     "settled after {:.2f} s)".format(r.get("release_motion_x_m") or 0.0,
                                                     r.get("release_motion_x_s") or 0.0,
                                                     r.get("release_settle_s") or 0.0))
    if r.get("saturated_long"):
        parts.append("actuator saturated: master {:.1f} % (longest {:.1f} ms), slave {:.1f} % (longest {:.1f} ms)"
                     .format(100 * (r.get("saturation_fraction_master") or 0),
                             1e3 * (r.get("saturation_longest_master_s") or 0),
                             100 * (r.get("saturation_fraction_slave") or 0),
                             1e3 * (r.get("saturation_longest_slave_s") or 0)))
    if r.get("drive_tripped"):
        parts.append(f"a drive tripped at {r.get('drive_trip_s', 0):.4f} s (overspeed or travel limit; it braked "
                     f"from then on)")
    return "; ".join(parts)


def _verdict_lines(recs: list[dict], units: dict) -> list[str]:
    """report.md's section on the runs that are not stable: why, from the whole-run verdict."""
    bad = [r for r in recs if r.get("stable") is not True]
    L = ["## Why not stable", ""]
    L.append("`stable` is the whole-run verdict (`experiments/verdict.py`): finite and bounded, no contact limit "
             "cycle in the hold (the thesis's test), no growing or sustained oscillation of x_m, x_s, f_m or f_s "
             "anywhere in the run, no actuator saturated for long, and (with master.hand.release_s) both devices "
             "at rest 1 s after the operator lets go.")
    L.append("")
    if not bad:
        L.append("Every run is stable.")
    vk = vary_keys(recs)
    for r in bad:
        c = case_of(r, vk)
        L.append(f"- {r['arch']}, {_num(r['delay_ms'])} ms, loss {_num(r['loss'])}"
                 f"{', ' + _case_text(c) if c else ''}: {why_not_stable(r, units) or 'not stable'}")
    L.append("")
    return L


def summary_table(recs: list[dict]) -> str:
    """A compact text table: per architecture (and --vary case) and loss the stability boundary, and the
    stable-run count."""
    bd = boundaries(recs)
    vk = vary_keys(recs)
    archs = _distinct(r["arch"] for r in recs)
    losses = _distinct(r["loss"] for r in recs)
    cases = _distinct(case_of(r, vk) for r in recs)
    rows = [["arch"] + (["case"] if vk else []) + [f"loss={_num(x)}" for x in losses] + ["stable runs", "failed"]]
    for a in archs:
        for c in cases:
            cells = []
            got = [bd[(a, x, c)] for x in losses if (a, x, c) in bd]
            for x in losses:
                b = bd.get((a, x, c))
                cells.append("not run" if b is None else "-" if b["first"] is None
                             else f"{_num(b['first'])} ms" + ("*" if b["recovered"] else ""))
            n = sum(b["n"] for b in got)
            ns = sum(b["n_stable"] for b in got)
            nf = sum(len(b["failed"]) for b in got)
            rows.append([a] + ([_case_text(c)] if vk else []) + cells + [f"{ns}/{n}", str(nf)])
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["stability boundary = smallest one-way delay that is not stable (- stable throughout, "
             "* stable again above it):"]
    lines += ["  " + "  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    return "\n".join(lines)


# ---- plots


def _plots(out: Path, recs: list[dict], meta: dict, executor: _cf.Executor | None = None,
           which: str = "key") -> list[str]:
    """``overview.png`` (:func:`_plot_overview`), then one PNG per metric that varies across the runs
    (:func:`constant_metrics` are stated in report.md instead; ``which="key"``: only :data:`KEY_METRICS`),
    against delay (symlog x), one line per architecture, loss and --vary case; returns the names."""
    same = constant_metrics(recs, meta.get("metrics", []))
    keys = [k for k in meta.get("metrics", []) if k not in same and (which == "all" or k in KEY_METRICS)]
    jobs = [(str(out), OVERVIEW, recs, meta)] + [(str(out), k, recs, meta) for k in keys]
    if executor is not None:
        try:
            return [name for name in executor.map(_plot_job, jobs) if name]
        except _cf.process.BrokenProcessPool:  # a worker died during the runs: draw here instead
            pass
    return [name for name in map(_plot_job, jobs) if name]


OVERVIEW = "<overview>"


def _plot_job(job: tuple[str, str, list[dict], dict]) -> str | None:
    return _plot_overview(job) if job[1] == OVERVIEW else _plot_metric(job)


def _plot_overview(job: tuple[str, str, list[dict], dict]) -> str | None:
    """``overview.png``: the architectures side by side at a glance. Left, where each is stable (a cell per
    delay and loss, and --vary case: green stable, red not, grey failed; drawn as categories, never as a line);
    right, against delay, the peak slave force over its limit (with the limit and the 1.1x goal as lines),
    the RMS position error and the drag felt during the approach, one line per architecture and loss."""
    out_s, _, recs, meta = job
    from experiments import figures  # selects the Agg backend before any pyplot import
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullLocator

    grid = meta["grid"]
    units = meta.get("units", {})
    vk = vary_keys(recs)
    cases = _distinct(case_of(r, vk) for r in recs)
    by_point = {(r["arch"], r["delay_ms"], r["loss"], case_of(r, vk)): r for r in recs}
    delays, losses, archs = grid["delays_ms"], grid["losses"], grid["archs"]
    colors = {"a": "tab:blue", "b": "tab:red", "c": "tab:green"}
    styles = ["-", "--", ":", "-."]
    fig = Figure(figsize=(13.0, 7.0), dpi=figures.DPI)
    gs = fig.add_gridspec(3, 2, width_ratios=[1.0, 1.25])
    # stability region
    ax = fig.add_subplot(gs[:, 0])
    rows = [(a, x, c) for a in archs for x in losses for c in cases]
    cell = []
    for key in rows:
        line = []
        for d in delays:
            r = by_point.get((key[0], d, key[1], key[2]))
            line.append(3 if r is None else 2 if r.get("error") else 1 if r.get("stable") is True else 0)
        cell.append(line)
    cmap = ListedColormap(["#d62728", "#2ca02c", "#7f7f7f", "#ffffff"])
    ax.imshow(cell, cmap=cmap, vmin=-0.5, vmax=3.5, aspect="auto", interpolation="nearest")
    ax.set_xticks(range(len(delays)), [_num(d) for d in delays], fontsize=8)
    ax.set_yticks(range(len(rows)), [f"{a} ({ARCH_NAMES.get(a, a)}), loss {_num(x)}"
                                     + (f", {_case_text(c)}" if c else "") for a, x, c in rows], fontsize=7)
    for i in range(1, len(delays)):                     # the cells drawn apart
        ax.axvline(i - 0.5, color="w", linewidth=0.8)
    for i in range(1, len(rows)):
        ax.axhline(i - 0.5, color="w", linewidth=0.8)
    for i in range(1, len(archs)):                      # a rule between the architectures
        ax.axhline(i * len(losses) * len(cases) - 0.5, color="k", linewidth=1.2)
    ax.set_xlabel("one-way delay, each direction [ms]")
    ax.set_title("Where each architecture is stable (green yes, red no, grey failed run)", fontsize=9)
    # curves
    def curve(axc, key: str, title: str, per_limit: bool = False):
        u, scale = _shown_unit(units.get(key))
        for a in archs:
            for j, (x, c) in enumerate([(x, c) for x in losses for c in cases]):
                ys = []
                for d in delays:
                    r = by_point.get((a, d, x, c), {})
                    v, lim = r.get(key), r.get("force_limit")
                    if per_limit:
                        ok = isinstance(v, (int, float)) and isinstance(lim, (int, float)) and lim > 0
                        ys.append(float(v) / float(lim) if ok else math.nan)
                    else:
                        ys.append(float(v) * scale if isinstance(v, (int, float)) else math.nan)
                axc.plot(delays, ys, linestyle=styles[j % len(styles)], marker="o", markersize=3,
                         color=colors.get(a), label=f"{a}, loss {_num(x)}" + (f", {_case_text(c)}" if c else ""))
        if per_limit:
            axc.axhline(1.0, color="k", linewidth=1.0, alpha=0.7)
            axc.axhline(1.1, color="k", linewidth=0.8, linestyle=":", alpha=0.7)
            axc.set_ylabel("x the limit", fontsize=8)
        else:
            axc.set_ylabel(u, fontsize=8)
        axc.set_xscale("symlog", linthresh=1.0)
        axc.set_xlim(left=0.0)
        axc.set_xticks(delays, [_num(d) for d in delays], fontsize=7)
        axc.xaxis.set_minor_locator(NullLocator())
        axc.grid(True, which="both", alpha=0.3)
        axc.set_title(title, fontsize=9)

    a1 = fig.add_subplot(gs[0, 1])
    curve(a1, "peak_slave_force", "Peak slave contact force over its limit (line: the limit; dotted: 1.1x, "
                                  "the goal)", per_limit=True)
    a1.legend(fontsize=6, ncol=len(archs), loc="best")
    curve(fig.add_subplot(gs[1, 1]), "rms_position_error", "RMS position tracking error")
    a3 = fig.add_subplot(gs[2, 1])
    curve(a3, "drag_approach", "Drag felt during the approach")
    a3.set_xlabel("one-way delay, each direction [ms]")
    fig.suptitle("Delay sweep overview: " + ", ".join(f"{a} {ARCH_NAMES.get(a, a)}" for a in archs), fontsize=11)
    fig.subplots_adjust(left=0.17, right=0.98, bottom=0.08, top=0.91, wspace=0.22, hspace=0.45)
    name = "overview.png"
    fig.savefig(Path(out_s) / name)
    return name


def constant_metrics(recs: list[dict], keys: Sequence[str]) -> dict[str, Any]:
    """The metrics with one value in every run (e.g. the force limit): ``key -> value``."""
    out: dict[str, Any] = {}
    for k in keys:
        vals = {json.dumps(r.get(k), sort_keys=True) for r in recs}
        if recs and len(vals) == 1:
            out[k] = recs[0].get(k)
    return out


#: plot titles in words (a metric not named here: its key with spaces)
METRIC_TITLES = {
    "rms_position_error": "RMS position tracking error", "max_position_error": "largest position tracking error",
    "rms_force_error": "RMS force tracking error", "peak_slave_force": "peak contact force of the slave",
    "steady_contact_force": "mean contact force in the hold", "first_contact_overshoot": "first-contact overshoot",
    "free_motion_drag": "drag felt in free motion (all of it)", "drag_approach": "drag felt during the approach",
    "drag_retract": "drag felt during the retraction", "felt_stiffness_ratio": "felt / true wall stiffness",
    "felt_force_ratio_hold": "felt / true contact force in the hold", "energy_net_out_max": "largest energy the "
    "system put out (passivity)", "stable": "stable over the whole run", "bounded": "every signal bounded",
    "oscillating": "an oscillation anywhere in the run", "release_settled": "at rest 1 s after letting go",
}


def metric_title(k: str) -> str:
    return METRIC_TITLES.get(k, k.replace("_", " "))


def _dodge(delays: Sequence[float], j: int, n: int) -> list[float]:
    """The delays shifted a little apart for series ``j`` of ``n`` (on the symlog axis), so that equal curves
    do not hide each other."""
    off = (j - (n - 1) / 2) * (0.025 if n > 1 else 0.0)   # 2.5 % of the delay per series (linear below 1 ms)
    return [d + 0.5 * off if d < 1.0 else d * (1.0 + off) for d in delays]


def _plot_metric(job: tuple[str, str, list[dict], dict]) -> str | None:
    """Draw ``<metric>.png``; None for a metric without numbers."""
    out_s, k, recs, meta = job
    out = Path(out_s)
    from experiments import figures  # selects the Agg backend before any pyplot import
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullLocator

    units = meta.get("units", {})
    grid = meta["grid"]
    colors = {"a": "tab:blue", "b": "tab:red", "c": "tab:green"}
    styles = ["-", "--", ":", "-."]
    markers = ["o", "s", "^", "D"]
    vk = vary_keys(recs)
    cases = _distinct(case_of(r, vk) for r in recs)
    by_point = {(r["arch"], r["delay_ms"], r["loss"], case_of(r, vk)): r for r in recs}
    delays = grid["delays_ms"]
    vals = [r.get(k) for r in recs]
    if not any(isinstance(v, (int, float)) for v in vals):
        return None  # a text-only column
    is_bool = all(v is None or isinstance(v, bool) for v in vals)
    u, scale = _shown_unit(units.get(k)) if not is_bool else ("", 1.0)
    fig = Figure(figsize=(7.0, 4.2), dpi=figures.DPI)
    ax = fig.add_subplot(1, 1, 1)
    ys_all = []
    series = [(x, c) for x in grid["losses"] for c in cases]
    n_series = len(grid["archs"]) * len(series)
    for ia, a in enumerate(grid["archs"]):
        for j, (x, c) in enumerate(series):
            ys, unstable = [], []
            for d in delays:
                r = by_point.get((a, d, x, c), {})
                v = r.get(k)
                y = float(v) * scale if isinstance(v, (int, float)) else math.nan
                ys.append(y)
                unstable.append(r.get("stable") is not True)
            ys_all += [y for y in ys if math.isfinite(y)]
            js = ia * len(series) + j
            xs = _dodge(delays, js, n_series)
            if is_bool:            # a yes/no verdict: points on two rows, never a line between yes and no
                ys = [y + (js - (n_series - 1) / 2) * 0.03 if math.isfinite(y) else y for y in ys]
            ax.plot(xs, ys, linestyle="none" if is_bool else styles[j % len(styles)],
                    marker=markers[j % len(markers)], markersize=5 if is_bool else 4, color=colors.get(a),
                    label=f"{a}, loss {_num(x)}" + (f", {_case_text(c)}" if c else ""))
            xu = [d for d, y, us in zip(xs, ys, unstable) if us and math.isfinite(y)]
            yu = [y for y, us in zip(ys, unstable) if us and math.isfinite(y)]
            if xu and not is_bool:
                ax.plot(xu, yu, linestyle="none", marker="x", markersize=9, color="k")
    if k == "peak_slave_force":    # the reflex's limit and issue 9's 1.1x goal, as lines
        lim = next((r.get("force_limit") for r in recs if isinstance(r.get("force_limit"), (int, float))), None)
        if lim:
            ax.axhline(lim * scale, color="tab:red", linewidth=1.0, alpha=0.7,
                       label=f"slave force limit {_num(lim * scale)} {u} (b's reflex)")
            ax.axhline(1.1 * lim * scale, color="tab:red", linewidth=0.8, linestyle=":", alpha=0.7,
                       label="1.1x the limit (goal)")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlim(left=-0.1 if n_series > 1 else 0.0)
    ax.set_xticks(delays, [_num(d) for d in delays])  # the grid's delays, written as numbers
    ax.xaxis.set_minor_locator(NullLocator())
    pos = [y for y in ys_all if y > 0]
    if not is_bool and pos and len(pos) == len(ys_all) and max(pos) / min(pos) > 100:
        ax.set_yscale("log")
    if is_bool:
        ax.set_yticks([0, 1], ["no", "yes"])
        ax.set_ylim(-0.1, 1.1)
    ax.set_xlabel("one-way delay, each direction [ms]")
    ax.set_ylabel(f"{metric_title(k)} [{u}]" if u else metric_title(k), fontsize=8)
    ax.set_title(f"{metric_title(k)[:1].upper() + metric_title(k)[1:]} against delay"
                 + ("" if is_bool else " (x: not stable)") + (" (series shifted apart a little)"
                                                               if n_series > 1 else ""), fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=len(grid["archs"]), loc="best")
    fig.subplots_adjust(left=0.12, right=0.98, bottom=0.12, top=0.92)  # tight_layout would double the cost
    name = f"{k}.png"
    fig.savefig(out / name)
    return name
