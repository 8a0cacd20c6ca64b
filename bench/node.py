"""The real-time node tick without Zenoh: CPU time of one :meth:`link.node.Node.step` at every-tick exchange.

How it is measured: the demo scenario (``experiments/scenarios/demo.toml``: RE-40 pair, arch b, 20 ms delay and
1 % loss each way applied by each node's inline link) with ``node.exchange_every = 1``, a master and a slave
:class:`link.node.Node` over one :class:`link.transport.InMemoryTransport` pair (so every frame is encoded,
carried as bytes, drained, delayed, decoded and offered to the receiver, as between two processes, minus
Zenoh), stepped in lockstep by this loop. Each node's ``step`` is timed with ``time.perf_counter_ns``; the
side's own ``step`` (sensors, observers, law, plant: not the node's) is timed inside it (the side instance's
``step`` replaced by a timing closure) and subtracted for the "node only" figure (the closure's own cost, about
0.1 us, stays in the side's share). The
first ``warm`` ticks (the soft start, compiled code's first calls) are not counted. p50/p99 per node over
``ticks`` ticks, best p50 of ``repeats`` runs in this process (a noisy machine inflates single runs).

Wired into ``python -m bench`` by discovery (a module of the ``bench`` package with ``names``/``run``/
``format_table``): ``python -m bench --only node``. Standalone: ``python -m bench.node [--ticks N]``.
"""

from __future__ import annotations

import time

import numpy as np

METHOD = ("perf_counter_ns around each Node.step of a master/slave pair over InMemoryTransport (demo scenario, "
          "exchange_every 1, inline 20 ms / 1 % link), side step timed inside (its instance's step wrapped) and subtracted; p50/p99 after "
          "warm-up, best p50 of 3 runs")
_CASES = ("node_tick_master", "node_tick_slave")
GOAL_US = 5.0


class _Timer:
    """Accumulates the ns the side's own ``step`` takes (installed as the side instance's ``step``)."""

    def __init__(self, side):
        self.acc = 0
        inner = side.step
        pc = time.perf_counter_ns

        def step(k, peer):
            t0 = pc()
            out = inner(k, peer)
            self.acc += pc() - t0
            return out
        side.step = step


def _pair(arch: str = "b"):
    import dataclasses

    from experiments.golden import demo_scenario
    from link.node import Node
    from link.scenario import task_law
    from link.transport import InMemoryTransport
    from master.side import MasterSide
    from slave.side import SlaveSide

    sc = demo_scenario(arch, duration_s=10.0)
    dt = sc.dt_s
    node_p = dataclasses.replace(sc.node, placement="inline", exchange_every=1)
    tm, ts = InMemoryTransport.pair(capacity=1024)
    ms = MasterSide(sc.master, sc.arch, dt, sc.beta, task_law(sc, 0) if sc.arch == "c" else None)
    ss = SlaveSide(sc.slave, sc.arch, dt, sc.alpha, task_law(sc, 1) if sc.arch == "c" else None)
    nm = Node("master", ms, node_p, tm, dt, link_in=sc.link_params("to_master"), seed=2 * sc.seed + 1)
    ns = Node("slave", ss, node_p, ts, dt, link_in=sc.link_params("to_slave"), seed=2 * sc.seed)
    return (_Timer(ms), nm), (_Timer(ss), ns)


def measure(ticks: int = 20_000, warm: int = 2_000, arch: str = "b") -> dict[str, dict]:
    """One run: per-node arrays of tick and side-step ns; returns per-node percentiles in us."""
    (m, nm), (s, ns) = _pair(arch)
    n = warm + ticks
    tot = {"master": np.empty(n, np.int64), "slave": np.empty(n, np.int64)}
    side = {"master": np.empty(n, np.int64), "slave": np.empty(n, np.int64)}
    pc = time.perf_counter_ns
    tm_, ts_, sm_, ss_ = tot["master"], tot["slave"], side["master"], side["slave"]
    for k in range(n):
        a0 = m.acc
        t0 = pc()
        nm.step(k)
        t1 = pc()
        b0 = s.acc
        ns.step(k)
        t2 = pc()
        tm_[k] = t1 - t0
        ts_[k] = t2 - t1
        sm_[k] = m.acc - a0
        ss_[k] = s.acc - b0
    out = {}
    for role in ("master", "slave"):
        t = tot[role][warm:] * 1e-3
        sd = side[role][warm:] * 1e-3
        node = t - sd
        out[role] = {"p50_total_us": float(np.percentile(t, 50)), "p99_total_us": float(np.percentile(t, 99)),
                     "p50_side_us": float(np.percentile(sd, 50)),
                     "p50_node_us": float(np.percentile(node, 50)), "p99_node_us": float(np.percentile(node, 99))}
    return out


def names() -> list[str]:
    return list(_CASES)


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False, repeats: int = 3,
        ticks: int = 20_000) -> list[dict]:
    t0 = time.perf_counter()
    _pair()                      # imports, and compiled code loaded (or compiled) before timing
    start_s = time.perf_counter() - t0
    best: dict[str, dict] = {}
    for _ in range(repeats):
        res = measure(ticks)
        for role, r in res.items():
            if role not in best or r["p50_node_us"] < best[role]["p50_node_us"]:
                best[role] = r
    rows = []
    for role in ("master", "slave"):
        name = f"node_tick_{role}"
        if selected and name not in selected and "node" not in selected:
            continue
        r = best[role]
        rows.append({"name": name, "ticks": ticks, "repeats": repeats, "build_and_load_s": start_s, **r,
                     "goal_p50_node_us": GOAL_US, "meets_floor": None})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["real-time node tick without Zenoh (demo scenario, every-tick exchange), us of CPU per tick",
             f"{'case':<18} {'total p50':>9} {'p99':>7} {'side p50':>9} {'node p50':>9} {'p99':>7}  goal node p50"]
    for r in rows:
        lines.append(f"{r['name']:<18} {r['p50_total_us']:>9.2f} {r['p99_total_us']:>7.2f} {r['p50_side_us']:>9.2f}"
                     f" {r['p50_node_us']:>9.2f} {r['p99_node_us']:>7.2f}  <= {r['goal_p50_node_us']:.0f}")
    if rows:
        lines.append(f"(build + compiled-code load before timing: {rows[0]['build_and_load_s']:.2f} s)")
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m bench.node", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(format_table(run(ticks=a.ticks, repeats=a.repeats)))
