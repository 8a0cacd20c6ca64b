"""The compiled side steps equal the same code run uncompiled (issue 10: one implementation, debuggable as Python).

A short scenario per architecture (a, b, c on the RE-40 pair, b with the PEA slave) is stepped here, compiled, and
in a subprocess with ``NUMBA_DISABLE_JIT=1`` (every kernel then runs as the plain Python it is written in); every
recorded signal must agree bit for bit. The scenarios reach the wall within their 1,500-2,500 ticks (so the
split step across the wall surface, with its in-kernel matrix exponential, runs), and the loop misses ticks the
way a node does (held ticks within the drive's timeout, a 2 ms overrun past it so the watchdog brakes, a
braked run and a law restart), so the hold kernels, the drive and the restart path are compared too. Each side
is fed the other's previous sample directly (no link: the link and the node are not compiled yet).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
CASES = {"a": 2500, "b": 2500, "c": 2500, "pea": 1500}
SIGNALS = ("x_meas_m", "f_hat_m", "u_m", "x_m", "v_m", "x_meas_s", "f_hat_s", "u_s", "x_s", "v_s", "mode",
           "switches")


def _scenario(case: str):
    from common.config import merge
    from experiments import golden
    if case == "pea":
        sc = golden.pea_scenario()
        # a fast push (35 rad -> 35 nm at alpha 1e-9 against the 10 nm obstacle) so contact comes early
        return merge(sc, {"master": {"hand": {"intent": {"kind": "keyframes", "times_s": [0.0, 0.12],
                                                          "values": [0.0, 35.0]}}}})
    sc = golden.demo_scenario(case)
    # the wall at 0.1 rad and a fast push: the slave (2 rad/s limit) touches it after about 0.1 s
    return merge(sc, {"master": {"hand": {"intent": {"kind": "keyframes", "times_s": [0.0, 0.01, 0.1],
                                                      "values": [0.0, 0.0, 0.5]}}},
                      "slave": {"wall": {"position": {"kind": "constant", "offset": 0.1}}}})


def trace(case: str) -> dict[str, np.ndarray]:
    from link.scenario import task_law
    from master.side import MasterSide
    from slave.side import SlaveSide
    sc = _scenario(case)
    dt = sc.dt_s
    m = MasterSide(sc.master, sc.arch, dt, sc.beta, task_law(sc, 0) if sc.arch == "c" else None)
    s = SlaveSide(sc.slave, sc.arch, dt, sc.alpha, task_law(sc, 1) if sc.arch == "c" else None, seed=sc.seed)
    n = CASES[case]
    rec = {k: np.zeros(n) for k in SIGNALS}
    pm = ps = None
    for k in range(n):
        if k % 41 == 7 or 600 <= k < 620:           # missed ticks: held, then (past 1 ms) braked by the watchdog
            m.hold_step(k)
            s.hold_step(k)
        elif 900 <= k < 910:                         # the overload safe state: braked, no law
            m.hold_step(k, brake=True)
            s.hold_step(k, brake=True)
        else:
            if k == 910:
                m.restart_law()
                s.restart_law()
            pm, ps = m.step(k, ps), s.step(k, pm)
        row = (m.x_meas, m.f_hat, m.u, m.state.x, m.state.v, s.x_meas, s.f_hat, s.u, s.state.x, s.state.v,
               ps.mode if ps is not None else -1, s.state.switches)
        for key, val in zip(SIGNALS, row):
            rec[key][k] = val
    return rec


def _uncompiled(tmp_path: Path) -> dict[str, dict[str, np.ndarray]]:
    out = tmp_path / "uncompiled.npz"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1", PYTHONPATH=str(ROOT))
    subprocess.run([sys.executable, str(Path(__file__).resolve()), str(out)], cwd=ROOT, env=env, check=True,
                   timeout=600)
    with np.load(out) as z:
        return {case: {k: z[f"{case}/{k}"] for k in SIGNALS} for case in CASES}


def test_compiled_side_steps_equal_the_uncompiled_python(tmp_path):
    from common.jit import JIT_DISABLED
    assert not JIT_DISABLED, "run the test suite compiled (NUMBA_DISABLE_JIT unset)"
    ref = _uncompiled(tmp_path)
    for case in CASES:
        got = trace(case)
        # the comparison covers contact: the slave crossed the wall surface (the split step ran), and in (b)
        # the reflex left position mode
        assert got["switches"][-1] >= 1, f"{case}: the slave never reached the wall"
        assert case not in ("b", "pea") or np.any(got["mode"] > 0), f"{case}: the reflex never engaged"
        for k in SIGNALS:
            a, b = got[k], ref[case][k]
            same = (a == b) | (np.isnan(a) & np.isnan(b))
            assert same.all(), (f"{case}/{k}: compiled and uncompiled differ from tick {int(np.argmin(same))}: "
                                f"{a[~same][:3]} vs {b[~same][:3]}")


if __name__ == "__main__":
    np.savez(sys.argv[1], **{f"{c}/{k}": v for c in CASES for k, v in trace(c).items()})
