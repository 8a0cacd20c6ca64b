"""Experiment framework: claims, results, the experiment registry and the run/summary machinery.

An experiment reproduces one or more thesis figures.  It is an :class:`Experiment` with a default
scenario (a :class:`~common.params.Params` instance) and a ``run(scenario, out_dir)`` function that
returns an :class:`ExperimentResult`: metrics, their units, pass/fail :class:`Claim` s and the names of
the figure files it wrote into ``out_dir``.  Experiment modules call :func:`register` at import time::

    from dataclasses import dataclass
    from common.params import Params, param
    from experiments.framework import Claim, Experiment, ExperimentResult, register
    from experiments import figures

    @dataclass(frozen=True)
    class Fig45Scenario(Params):
        duration_s: float = param(2.0, unit="s", min=0, min_exclusive=True, help="simulated time")
        seed: int = param(1, min=0, help="noise seed")

    def run(sc: Fig45Scenario, out: Path) -> ExperimentResult:
        t, e = ...                                   # simulate
        figures.stacked(out / "fig4_5.png", t, [{"ylabel": "error [rad]", "series": [("e", e, None)]}])
        rms = float(np.sqrt(np.mean(e ** 2)))
        return ExperimentResult(metrics={"rms_error_rad": rms}, units={"rms_error_rad": "rad"},
                                claims=[Claim("tracking error rms", rms, "<=", 1e-3, "rad")],
                                figures=["fig4_5.png"])

    register(Experiment("fig4.5", "Position tracking under delay", "4.5", Fig45Scenario(), run))

:func:`run_experiment` resolves the scenario (default, then a TOML file, then ``--set`` overrides), runs
it and writes ``summary.json`` and ``scenario.toml`` into the run folder.

Determinism contract of ``summary.json``: everything that may legitimately differ between two runs of the
same scenario (times, host, paths, versions, the git commit) lives under one of the keys in
:data:`VOLATILE_KEYS`; after removing those keys anywhere in the tree, two runs of a deterministic
experiment give identical summaries.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import difflib
import importlib
import importlib.util
import json
import math
import os
import re
import socket
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from common.config import apply_overrides, dump_toml, load_toml, merge, to_dict
from common.params import ConfigError, Params

__all__ = [
    "Claim",
    "ExperimentResult",
    "Experiment",
    "register",
    "unregister",
    "get",
    "all_experiments",
    "load_all",
    "isolated_registry",
    "resolve_scenario",
    "run_experiment",
    "strip_volatile",
    "to_jsonable",
    "EXPERIMENT_MODULES",
    "VOLATILE_KEYS",
]

#: Modules that define experiments (each calls :func:`register` at import); missing ones are skipped.
EXPERIMENT_MODULES: tuple[str, ...] = (
    "experiments.ch3_pea",
    "experiments.ch3_re40",
    "experiments.ch4",
    "experiments.ch5",
    "experiments.ch5_scaled",
    "experiments.multilateral",
)

#: Keys whose values may differ between two runs of the same scenario (removed before comparing).
VOLATILE_KEYS: frozenset[str] = frozenset({
    "elapsed_s", "wall_time_s", "wall_clock_s", "started_at", "finished_at", "created_at", "timestamp",
    "date", "out", "out_dir", "run_dir", "path", "hostname", "host", "pid", "commit", "versions",
})

#: Finite stand-in written for a non-finite measured value of a claim (sign chosen so the claim fails).
NONFINITE_SENTINEL = 1e300

_OPS: dict[str, Callable[[float, float], bool]] = {
    "<=": lambda a, b: a <= b,
    ">=": lambda a, b: a >= b,
}


# ----------------------------------------------------------------------------------------------------
# claims and results


@dataclasses.dataclass
class Claim:
    """A checkable statement ``measured op bound`` (e.g. "tracking error rms <= 1e-3 rad").

    ``passed`` is always computed, never given.  A non-finite ``measured`` (a broken run producing NaN or
    inf) never passes.  ``measured`` keeps the value as given, but :meth:`to_json` writes the finite
    sentinel ``+1e300`` for a ``<=`` claim (``-1e300`` for ``>=``) together with
    ``"measured_nonfinite": true`` and the original as a string (``"measured_raw": "nan"``), so that the
    JSON stays valid and ``measured op bound`` recomputed from the JSON still gives ``false``.
    """

    claim: str
    measured: float
    op: str
    bound: float
    unit: str = ""

    def __post_init__(self) -> None:
        if self.op not in _OPS:
            raise ValueError(f"Claim {self.claim!r}: op must be '<=' or '>=', got {self.op!r}")
        try:
            self.measured = float(self.measured)
        except (TypeError, ValueError):
            raise ValueError(f"Claim {self.claim!r}: measured must be a number, got {self.measured!r}") from None
        self.bound = float(self.bound)
        if not math.isfinite(self.bound) or abs(self.bound) >= NONFINITE_SENTINEL:
            raise ValueError(f"Claim {self.claim!r}: bound must be finite and below 1e300, got {self.bound!r}")

    @property
    def measured_nonfinite(self) -> bool:
        return not math.isfinite(self.measured)

    @property
    def passed(self) -> bool:
        if self.measured_nonfinite:
            return False
        return bool(_OPS[self.op](self.measured, self.bound))

    def to_json(self) -> dict:
        measured = self.measured
        out: dict[str, Any] = {"claim": self.claim}
        if self.measured_nonfinite:
            measured = NONFINITE_SENTINEL if self.op == "<=" else -NONFINITE_SENTINEL
        out.update({"measured": measured, "op": self.op, "bound": self.bound, "unit": self.unit,
                    "pass": self.passed})
        if self.measured_nonfinite:
            out["measured_nonfinite"] = True
            out["measured_raw"] = repr(self.measured)
        return out

    def describe(self) -> str:
        """One human-readable line, e.g. ``PASS  rms error: 0.0012 <= 0.002 rad``."""
        unit = f" {self.unit}" if self.unit else ""
        m = repr(self.measured) if self.measured_nonfinite else f"{self.measured:.6g}"
        return f"{'PASS' if self.passed else 'FAIL'}  {self.claim}: {m} {self.op} {self.bound:.6g}{unit}"


@dataclasses.dataclass
class ExperimentResult:
    """What an experiment's ``run`` returns.

    ``metrics`` values are numbers, bools or strings (numpy scalars/arrays are converted when written);
    ``units`` maps metric names to units; ``figures`` are file names inside the run folder.
    """

    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    units: dict[str, str] = dataclasses.field(default_factory=dict)
    claims: list[Claim] = dataclasses.field(default_factory=list)
    figures: list[str] = dataclasses.field(default_factory=list)
    notes: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def all_claims_pass(self) -> bool:
        """True when every claim passes (vacuously true without claims)."""
        return all(c.passed for c in self.claims)


RunFn = Callable[[Any, Path], ExperimentResult]


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A registered experiment: ``name`` (e.g. ``"fig4.5"``), ``title``, the thesis ``figures`` it
    reproduces (e.g. ``"3.2-3.3"``), the ``default_scenario`` and ``run(scenario, out_dir)``."""

    name: str
    title: str
    figures: str
    default_scenario: Params
    run: RunFn
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._\-]*", self.name):
            raise ValueError(f"experiment name {self.name!r}: use letters, digits, '.', '_' or '-'")
        if not dataclasses.is_dataclass(self.default_scenario) or isinstance(self.default_scenario, type):
            raise TypeError(f"experiment {self.name}: default_scenario must be a Params instance")
        if not callable(self.run):
            raise TypeError(f"experiment {self.name}: run must be callable")

    @property
    def scenario_class(self) -> type:
        return type(self.default_scenario)


# ----------------------------------------------------------------------------------------------------
# registry


_registry: dict[str, Experiment] = {}
_autoload = True


def register(exp: Experiment) -> Experiment:
    """Add an experiment to the registry (returns it).  Re-registering the same name from the same
    module (a reload) replaces it; the same name from another module is an error."""
    if not isinstance(exp, Experiment):
        raise TypeError(f"register: expected an Experiment, got {type(exp).__name__}")
    old = _registry.get(exp.name)
    if old is not None and old is not exp:
        om, nm = getattr(old.run, "__module__", None), getattr(exp.run, "__module__", None)
        if om != nm:
            raise ValueError(f"experiment {exp.name!r} is registered twice (by {om} and by {nm})")
    _registry[exp.name] = exp
    return exp


def unregister(name: str) -> None:
    """Remove an experiment from the registry (no error if absent)."""
    _registry.pop(name, None)


@contextlib.contextmanager
def isolated_registry() -> Iterator[dict[str, Experiment]]:
    """Temporarily replace the registry with an empty one (for tests).

    Inside the block :func:`load_all` without arguments does nothing, so only experiments registered
    inside the block are visible; the previous registry is restored afterwards.
    """
    global _registry, _autoload
    saved, saved_auto = _registry, _autoload
    _registry, _autoload = {}, False
    try:
        yield _registry
    finally:
        _registry, _autoload = saved, saved_auto


def load_all(modules: Sequence[str] | None = None) -> list[str]:
    """Import the experiment modules (default :data:`EXPERIMENT_MODULES`) so they register themselves.

    A module that does not exist is skipped; any error raised while importing an existing module
    (including an ImportError from inside it) propagates.  Returns the names of the modules imported.
    """
    if modules is None:
        if not _autoload:
            return []
        modules = EXPERIMENT_MODULES
    loaded = []
    for name in modules:
        try:
            spec = importlib.util.find_spec(name)
        except ModuleNotFoundError:  # the parent package does not exist
            spec = None
        if spec is None:
            continue
        importlib.import_module(name)
        loaded.append(name)
    return loaded


def _sort_key(exp: Experiment) -> tuple:
    nums = [int(n) for n in re.findall(r"\d+", exp.name)]
    if not nums:
        nums = [int(n) for n in re.findall(r"\d+", exp.figures)]
    return (0, tuple(nums), exp.name) if nums else (1, (), exp.name)


def all_experiments() -> list[Experiment]:
    """All registered experiments in thesis order (fig3.1 < fig3.2 < ... < fig3.10 < fig4.1 < ...)."""
    load_all()
    return sorted(_registry.values(), key=_sort_key)


def get(name: str) -> Experiment:
    """The experiment called ``name``; :class:`ConfigError` listing the known names otherwise."""
    load_all()
    exp = _registry.get(name)
    if exp is not None:
        return exp
    known = [e.name for e in sorted(_registry.values(), key=_sort_key)]
    msg = f"unknown experiment {name!r}"
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.5)
    if close:
        msg += "; did you mean " + " or ".join(repr(c) for c in close) + "?"
    msg += ("; known experiments: " + ", ".join(known)) if known else "; no experiments are registered"
    msg += " (see 'teleop experiment list')"
    raise ConfigError(msg)


# ----------------------------------------------------------------------------------------------------
# scenario resolution


def resolve_scenario(exp: Experiment | str, scenario_file: str | os.PathLike | None = None,
                     overrides: Iterable[str] = ()) -> Params:
    """The scenario to run: the default, then a TOML file merged over it, then ``KEY=VALUE`` overrides."""
    if isinstance(exp, str):
        exp = get(exp)
    scenario = exp.default_scenario
    if scenario_file is not None:
        data = load_toml(scenario_file)
        try:
            scenario = merge(scenario, data)
        except ConfigError as e:
            raise ConfigError(f"{scenario_file}: {e}") from None
    overrides = list(overrides or ())
    if overrides:
        scenario = apply_overrides(scenario, overrides)
    return scenario


# ----------------------------------------------------------------------------------------------------
# JSON


def to_jsonable(value: Any, where: str = "", nonfinite: dict[str, str] | None = None) -> Any:
    """Convert to plain JSON types: numpy scalars/arrays -> Python, tuples -> lists, dataclasses -> dicts,
    Paths -> str.  Non-finite floats become ``None``; their dotted location and original text are recorded
    in ``nonfinite`` if given."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int) and not isinstance(value, bool):
        return int(value)
    if isinstance(value, float):
        f = float(value)
        if math.isfinite(f):
            return f
        if nonfinite is not None:
            nonfinite[where or "."] = repr(f)
        return None
    if isinstance(value, dict):
        return {str(k): to_jsonable(v, f"{where}.{k}" if where else str(k), nonfinite) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, f"{where}[{i}]", nonfinite) for i, v in enumerate(value)]
    if isinstance(value, Claim):
        return value.to_json()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(to_dict(value), where, nonfinite)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    tolist = getattr(value, "tolist", None)  # numpy scalar or array
    if callable(tolist):
        return to_jsonable(tolist(), where, nonfinite)
    item = getattr(value, "item", None)
    if callable(item):
        return to_jsonable(item(), where, nonfinite)
    if isinstance(value, complex):
        return {"re": to_jsonable(value.real, where + ".re", nonfinite),
                "im": to_jsonable(value.imag, where + ".im", nonfinite)}
    return str(value)


def strip_volatile(tree: Any, keys: Iterable[str] = VOLATILE_KEYS) -> Any:
    """A copy of a JSON tree with every entry whose key is in ``keys`` removed, at any depth."""
    keys = frozenset(keys)
    if isinstance(tree, dict):
        return {k: strip_volatile(v, keys) for k, v in tree.items() if k not in keys}
    if isinstance(tree, list):
        return [strip_volatile(v, keys) for v in tree]
    return tree


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------------
# provenance


from common.provenance import git_commit, versions  # noqa: E402  (one definition, shared with the processes)


def _default_out_dir(name: str) -> Path:
    base = Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, n = base, 1
    while out.exists():  # two runs within the same second: never mix their files
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


def _prepare_out_dir(out_dir: str | os.PathLike | None, name: str) -> Path:
    out = _default_out_dir(name) if out_dir is None else Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"run folder {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"run folder {out}: cannot create it ({e.strerror or e})") from None
    if not os.access(out, os.W_OK):
        raise ConfigError(f"run folder {out}: not writable")
    return out


def _figure_name(f: Any, out: Path) -> str:
    p = Path(os.fspath(f))
    if p.is_absolute():
        try:
            return p.resolve().relative_to(out.resolve()).as_posix()
        except ValueError:
            return p.name
    return p.as_posix()


# ----------------------------------------------------------------------------------------------------
# running


def run_experiment(name: str, out_dir: str | os.PathLike | None = None, overrides: Iterable[str] = (),
                   scenario_file: str | os.PathLike | None = None) -> dict:
    """Resolve the scenario, run experiment ``name`` and write ``summary.json`` and ``scenario.toml``.

    ``out_dir`` defaults to ``runs/<name>-<YYYYmmdd-HHMMSS>`` under the current directory; an existing
    folder is reused (its files overwritten).  Returns the summary as written (plain JSON types).
    Raises :class:`ConfigError` for an unknown experiment, a bad scenario file or override, or an unusable
    run folder.
    """
    exp = get(name)
    scenario = resolve_scenario(exp, scenario_file, overrides)
    out = _prepare_out_dir(out_dir, exp.name)

    scenario_dict = to_dict(scenario)
    _write_text(out / "scenario.toml", dump_toml(
        scenario_dict,
        header=(f"scenario of experiment {exp.name}: {exp.title} (thesis figures {exp.figures})\n"
                f"re-run with: teleop experiment run {exp.name} --scenario scenario.toml")))

    started = _dt.datetime.now().astimezone()
    t0 = time.perf_counter()
    result = exp.run(scenario, out)
    elapsed = time.perf_counter() - t0
    if not isinstance(result, ExperimentResult):
        raise TypeError(f"experiment {exp.name}: run() returned {type(result).__name__}, "
                        f"expected ExperimentResult")

    nonfinite: dict[str, str] = {}
    metrics = to_jsonable(dict(result.metrics), "metrics", nonfinite)
    notes = to_jsonable(dict(result.notes), "notes", nonfinite)
    claims = [c.to_json() for c in result.claims]
    if nonfinite:
        notes["nonfinite_values"] = dict(sorted(nonfinite.items()))
    if any(c.measured_nonfinite for c in result.claims):
        notes["nonfinite_claims"] = [c.claim for c in result.claims if c.measured_nonfinite]
    figures = [_figure_name(f, out) for f in result.figures]
    missing = [f for f in figures if not (out / f).exists()]
    if missing:
        notes["missing_figures"] = missing

    summary = {
        "experiment": exp.name,
        "title": exp.title,
        "thesis_figures": exp.figures,
        "scenario": to_jsonable(scenario_dict),
        "metrics": metrics,
        "units": {str(k): str(v) for k, v in result.units.items()},
        "claims": claims,
        "all_claims_pass": all(c["pass"] for c in claims),
        "figures": figures,
        "notes": notes,
        "run": {
            "commit": git_commit(),
            "versions": versions(),
            "started_at": started.isoformat(timespec="milliseconds"),
            "elapsed_s": round(elapsed, 6),
            "hostname": socket.gethostname(),
            "out_dir": str(out.resolve()),
        },
    }
    text = json.dumps(summary, indent=2, allow_nan=False, ensure_ascii=False)
    _write_text(out / "summary.json", text + "\n")
    return summary
