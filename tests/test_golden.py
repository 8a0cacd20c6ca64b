"""Golden traces (issue 10, step 6): every case of :mod:`experiments.golden` re-run equals its stored trace.

The traces in ``tests/golden/`` were recorded from today's node-policy runs (``experiments.lockstep.run_nodes``,
and the multilateral runner) before the simulation core is replaced; they are the reference the new core must
reproduce. Today's code is deterministic (the links' seeded random numbers are the only randomness; the epochs
and send times taken from the clock never reach a recorded signal), so every signal must be bit-identical,
NaNs included (a killed side's signals). Should a new core reproduce a case to 1e-9 relative but not bit for
bit, or change a behaviour on purpose, the issue asks for that to be named: put the case in ``REL_TOL_CASES``
(1e-9 relative) with the reason, or re-record it with ``python -m experiments.golden record --only CASE``.
"""

from __future__ import annotations

import numpy as np
import pytest

from experiments import golden

#: cases compared to experiments.golden.REL_TOL relative instead of bit for bit (name -> why). Empty since the
#: re-recording at the commit that put lockstep runs on the node policy (and counted the inline link's own tick
#: in the data age, which moved arch_c): until then six cases were compared at 1e-9, because the first compiled
#: core's wall-crossing split step (its own exp(A tau), common/plants.py expm_small, within ~1.6e-15 of scipy's)
#: moved small forces by <= 2.6e-11 relative against the traces of the Python core. Against those traces, that
#: commit changed arch_c only (the other seven stayed within 1e-9, measured before re-recording).
#: Re-recorded once more when the records gained the drive trips' ``trip_m`` / ``trip_s`` (all zero in every
#: case): every signal stored before was checked bit-identical to the new run first.
REL_TOL_CASES: dict[str, str] = {}


def _t(stored: dict, i: int) -> str:
    return f"{float(stored['t'][i]):.4f} s" if "t" in stored else "?"


def _first_row(rows_bad: np.ndarray) -> int:
    return int(np.argmax(rows_bad.reshape(rows_bad.shape[0], -1).any(axis=1)))


@pytest.mark.parametrize("case", list(golden.CASES))
def test_case_reproduces_its_golden_trace(case):
    path = golden.GOLDEN_DIR / f"{case}.npz"
    assert path.exists(), f"{case}: no stored trace {path} (python -m experiments.golden record --only {case})"
    stored, info = golden.load(path)
    new = golden.CASES[case]()
    assert sorted(new) == sorted(stored), f"{case}: signals {sorted(new)} now, {sorted(stored)} stored"
    exact = case not in REL_TOL_CASES
    problems = []
    for k in sorted(stored):
        a, b = stored[k], np.asarray(new[k])
        if a.shape != b.shape or a.dtype != b.dtype:
            problems.append(f"{case}/{k}: {b.dtype}{b.shape} now, {a.dtype}{a.shape} stored")
            continue
        d = golden.diff(a, b)
        if exact and not d["bit_identical"]:
            # the first tick whose row differs in any bit (NaN payloads aside, NaN == NaN)
            rows_bad = ~((a == b) | (np.isnan(a) & np.isnan(b)))
            if not rows_bad.any():     # equal values but other bits: -0.0 vs 0.0, or NaN payloads
                rows_bad = np.signbit(a) != np.signbit(b)
            i = _first_row(rows_bad) if rows_bad.any() else 0
            problems.append(f"{case}/{k}: not bit-identical from tick {i} (t = {_t(stored, i)}): stored "
                            f"{a[i].tolist()!r}, now {b[i].tolist()!r}; max abs {d['max_abs']:.3e}, max rel "
                            f"{d['max_rel']:.3e}")
        elif not d["within_tol"]:
            i = d["first_bad_row"]
            problems.append(f"{case}/{k}: beyond {golden.REL_TOL:g} relative from tick {i} (t = {_t(stored, i)}):"
                            f" stored {a[i].tolist()!r}, now {b[i].tolist()!r}; max rel {d['max_rel']:.3e}")
    assert not problems, (f"{case} differs from its golden trace (recorded from "
                          f"{info.get('commit')}, numpy {info.get('numpy')}):\n  " + "\n  ".join(problems))


def test_traces_carry_their_provenance():
    for case in golden.CASES:
        _, info = golden.load(golden.GOLDEN_DIR / f"{case}.npz")
        assert info["case"] == case
        assert isinstance(info["commit"], dict) and len(info["commit"]["sha"]) == 40, info
        assert info["numpy"] and info["python"], info
        assert info["uncommitted_source_files"] == [], f"{case}: recorded with uncommitted source changes: {info}"


def test_diff_finds_the_first_row_beyond_tolerance():
    a = np.array([1.0, 2.0, np.nan, 4.0])
    assert golden.diff(a, a.copy())["bit_identical"]
    d = golden.diff(a, np.array([1.0, 2.0 * (1 + 1e-12), np.nan, 4.0]))
    assert not d["bit_identical"] and d["within_tol"] and 0 < d["max_rel"] < 1e-9
    d = golden.diff(a, np.array([1.0, 2.0, np.nan, 4.0 + 1e-6]))
    assert not d["within_tol"] and d["first_bad_row"] == 3 and d["max_abs"] == pytest.approx(1e-6)
    assert golden.diff(a, np.array([1.0, 2.0, 3.0, 4.0]))["first_bad_row"] == 2     # a NaN lost
    m = np.zeros((3, 2))
    m2 = m.copy()
    m2[1, 1] = 1.0
    assert golden.diff(m, m2)["first_bad_row"] == 1
