"""The soak's pure analysis (bench/soak.py): binning, load accounting, trend, correlation -- on synthetic data."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import linregress

from bench import soak as S


def test_bin_intervals_splits_by_overlap_and_conserves_counts():
    rows = [{"t0": 0.0, "t1": 50.0, "a": 10.0}, {"t0": 50.0, "t1": 70.0, "a": 20.0},
            {"t0": 70.0, "t1": 130.0, "a": 60.0}]
    b = S.bin_intervals(rows, 60.0, 3)
    assert [x["seconds"] for x in b] == pytest.approx([60.0, 60.0, 10.0])
    assert b[0]["a"] == pytest.approx(10.0 + 20.0 * 10 / 20)
    assert b[1]["a"] == pytest.approx(20.0 * 10 / 20 + 60.0 * 50 / 60)
    assert b[2]["a"] == pytest.approx(10.0)
    assert sum(x["a"] for x in b) == pytest.approx(90.0)
    # bins past n_bins and empty intervals are dropped
    assert S.bin_intervals([{"t0": 5.0, "t1": 5.0, "a": 1.0}, {"t0": 200.0, "t1": 210.0, "a": 1.0}], 60.0, 2) == \
        [{"seconds": 0.0}, {"seconds": 0.0}]


def test_miss_bins_split_held_and_late_without_double_counting():
    dt = 1e-4
    n = 1_200_000                                    # two minutes
    tick = np.arange(n)
    held = np.zeros(n)
    lateness = np.zeros(n)
    held[::1000] = 1.0                               # 600 per minute
    lateness[::1000] = 80.0                          # held and late: counts once, as held
    lateness[500::2000] = 60.0                       # 300 late per minute
    lateness[7::3000] = 40.0                         # under half a period: not a miss
    b = S.MissBins(dt, 60.0)
    for lo in range(0, n, 250_000):                  # fed in chunks, as the tail delivers them
        sl = slice(lo, lo + 250_000)
        b.add({"tick": tick[sl], "timing/held": held[sl], "timing/lateness_us": lateness[sl]})
    t = b.table(3)
    assert t[2] is None
    for m in t[:2]:
        assert m["ticks"] == 600_000
        assert m["held"] == pytest.approx(600 / 600_000)
        assert m["late"] == pytest.approx(300 / 600_000)
        assert m["miss"] == pytest.approx(900 / 600_000)
    assert b.ratios(2) == pytest.approx([900 / 600_000] * 2)


def test_trend_recovers_an_injected_slope_within_its_interval():
    rng = np.random.default_rng(1)
    x = np.arange(1, 10, dtype=float)                # minutes 1..9 of a 10-minute soak
    true = 0.08
    covered = 0
    for _ in range(400):
        y = 1.0 + true * x + rng.normal(0, 0.4, len(x))
        tr = S.trend(x, y)
        assert tr["n"] == 9 and tr["ci"][0] < tr["slope"] < tr["ci"][1]
        assert tr["stderr"] == pytest.approx(linregress(x, y).stderr)
        covered += tr["ci"][0] <= true <= tr["ci"][1]
    assert 0.91 <= covered / 400 <= 0.99             # a 95 % interval covers the truth ~95 % of the time
    tr = S.trend(x, 1.0 + true * x)                  # exact line
    assert tr["slope"] == pytest.approx(true) and tr["ci"] == pytest.approx([true, true])


def test_trend_short_series():
    assert S.trend([1.0], [2.0])["slope"] is None
    tr = S.trend([1.0, 2.0], [2.0, 2.5])
    assert tr["slope"] == pytest.approx(0.5) and tr["ci"] is None
    assert S.verdict(tr, 0.1) == "too short"


def test_verdict():
    assert S.verdict({"ci": [-0.05, 0.09]}, 0.1) == "steady"
    assert S.verdict({"ci": [0.11, 0.3]}, 0.1) == "trend"
    assert S.verdict({"ci": [-0.3, -0.2]}, 0.1) == "trend"
    assert S.verdict({"ci": [-0.05, 0.2]}, 0.1) == "not resolved"


def test_correlation_of_a_linear_function_is_one():
    rng = np.random.default_rng(2)
    load = rng.uniform(0, 150, 20)
    misses = 0.3 + 0.01 * load
    c = S.correlation(misses, load)
    assert c["n"] == 20
    assert c["pearson_r"] == pytest.approx(1.0) and c["spearman_rho"] == pytest.approx(1.0)
    assert c["pearson_p"] < 1e-10
    c = S.correlation(-misses, load)
    assert c["pearson_r"] == pytest.approx(-1.0)
    # unrelated: small; None/nan pairs dropped; constant series: no correlation
    c = S.correlation(rng.normal(size=2000), rng.normal(size=2000))
    assert abs(c["pearson_r"]) < 0.1 and abs(c["spearman_rho"]) < 0.1
    c = S.correlation([1.0, None, 3.0, 4.0, math.nan], [1.0, 2.0, 3.0, 5.0, 6.0])
    assert c["n"] == 3
    assert S.correlation([1.0, 2.0, 3.0], [4.0, 4.0, 4.0])["pearson_r"] is None


def test_adjusted_trend_removes_load_driven_wander():
    rng = np.random.default_rng(3)
    x = np.arange(1, 10, dtype=float)
    load = rng.uniform(0, 150, len(x))               # other load in % of a CPU, wandering
    y = 0.5 + 0.03 * x + 0.01 * load + rng.normal(0, 0.02, len(x))
    raw = S.trend(x, y)
    adj = S.adjusted_trend(x, y, {"other_load": load})
    assert adj["ci"][0] <= 0.03 <= adj["ci"][1]
    assert adj["ci"][1] - adj["ci"][0] < 0.3 * (raw["ci"][1] - raw["ci"][0])
    assert adj["coefficients"]["other_load"] == pytest.approx(0.01, abs=0.002)
    assert adj["r2_added"] > 0.8
    # the same answer as a direct least-squares fit
    beta = np.linalg.lstsq(np.column_stack([np.ones_like(x), x, load]), y, rcond=None)[0]
    assert adj["slope"] == pytest.approx(beta[1])
    # too few points for the parameters: no interval
    assert S.adjusted_trend(x[:3], y[:3], {"other_load": load[:3]})["ci"] is None


def _snap(t, uptime, cpus, procs, pressure=0, loadavg=1.0):
    return {"t": t, "uptime_ticks": uptime, "cpus": cpus, "pressure_us": pressure, "loadavg": loadavg,
            "procs": procs}


def _cpu(busy, steal, total):
    return {"busy": busy, "steal": steal, "total": total}


def test_interval_load_accounting():
    soak_p = {"ppid": 1, "own": 100, "children": 0, "start": 10, "label": "soak",
              "threads": {50: {"own": 100, "start": 10, "cpu": 1, "fifo": False, "nvcsw": 0, "allowed": (0, 1)}}}
    master0 = {"ppid": 50, "own": 1000, "children": 0, "start": 20, "label": "master", "threads": {
        60: {"own": 800, "start": 20, "cpu": 0, "fifo": True, "nvcsw": 40, "allowed": (0,)},
        61: {"own": 200, "start": 20, "cpu": 1, "fifo": False, "nvcsw": 5, "allowed": (1,)}}}
    other0 = {"ppid": 1, "own": 5000, "children": 300, "start": 5, "label": None}
    child0 = {"ppid": 99, "own": 40, "children": 0, "start": 900, "label": None}       # exits in the interval
    prev = _snap(0.0, 1000.0, {0: _cpu(0, 0, 0), 1: _cpu(0, 0, 0)},
                 {50: dict(soak_p), 60: master0, 99: other0, 120: child0}, pressure=1000)
    master1 = {"ppid": 50, "own": 1500, "children": 0, "start": 20, "label": "master", "threads": {
        60: {"own": 1200, "start": 20, "cpu": 0, "fifo": True, "nvcsw": 52, "allowed": (0,)},
        61: {"own": 250, "start": 20, "cpu": 1, "fifo": False, "nvcsw": 9, "allowed": (1,)},
        62: {"own": 30, "start": 1200, "cpu": 1, "fifo": False, "nvcsw": 0, "allowed": (0, 1)}}}   # new thread
    tel = {"ppid": 60, "own": 70, "children": 0, "start": 1100, "label": "master-telemetry",
           "threads": {70: {"own": 70, "start": 1100, "cpu": 0, "fifo": False, "nvcsw": 1, "allowed": (0, 1)}}}
    missed = {"ppid": 1, "own": 999, "children": 0, "start": 500, "label": None}       # existed before: not counted
    other1 = {"ppid": 1, "own": 5400, "children": 300 + 100, "start": 5, "label": None}  # reaped child 120: 100
    soak1 = dict(soak_p, own=130, threads={50: {"own": 130, "start": 10, "cpu": 1, "fifo": False, "nvcsw": 0,
                                                "allowed": (0, 1)}})
    cur = _snap(5.0, 1500.0, {0: _cpu(900, 10, 1000), 1: _cpu(600, 30, 1000)},
                {50: soak1, 60: master1, 70: tel, 99: other1, 130: missed}, pressure=501000, loadavg=2.0)
    r = S.interval_load(prev, cur, ("master", "slave"))
    assert r["seconds"] == 5.0
    assert r["ours_master"] == 500 and r["ours_master-loop"] == 400 and r["ours_master-threads"] == 100
    assert r["ours_master-telemetry"] == 70 and r["ours_soak"] == 30
    assert r["ours"] == 600
    assert r["ours_cpu0"] == 400 + 70                # pinned loop + unpinned telemetry (last CPU 0)
    assert r["ours_approx_cpu0"] == 70
    assert r["ours_cpu1"] == 50 + 30 + 30            # pinned zenoh + new thread + soak
    assert r["ours_unplaced"] == 500 - (400 + 50 + 30)   # master's exited threads
    assert r["nvcsw_master"] == 12 and r["nvcsw_slave"] == 0
    assert r["other_procs"] == 400 + (100 - 40)      # its own growth + reaped child less what we saw of it
    assert r["pressure_us"] == 500000 and r["loadavg_s"] == 10.0
    rates = S.load_rates(S.bin_intervals([r], 60.0, 1)[0], {"master": 0, "slave": None})
    assert rates["other_load"] == pytest.approx(100 * 460 / 1000)
    assert rates["steal"] == pytest.approx(100 * 40 / 2000)
    assert rates["steal_cpu0"] == pytest.approx(1.0) and rates["master_steal_loop_cpu"] == pytest.approx(1.0)
    assert rates["other_stat_cpu0"] == pytest.approx(100 * (900 - 470) / 1000)
    assert rates["master_loop_nvcsw"] == pytest.approx(12 / 5.0)
    assert rates["cpu_pressure"] == pytest.approx(10.0) and rates["loadavg"] == pytest.approx(2.0)
    assert rates["telemetry"] == pytest.approx(7.0) and rates["side_threads"] == pytest.approx(10.0)
    assert rates["slave_steal_loop_cpu"] is None


def test_procsampler_labels_this_process():
    import os

    s = S.ProcSampler(os.getpid(), {}).snapshot(0.0)
    me = s["procs"][os.getpid()]
    assert me["label"] == "soak" and os.getpid() in me["threads"]
    assert s["cpus"] and all(v["total"] >= v["busy"] for v in s["cpus"].values())
    assert S._cpu_list("0-2,5") == (0, 1, 2, 5)


def _synthetic_run(minutes=10, trend_pp=0.0, load_gain=0.01, seed=4):
    """Miss bins and interval loads of a fake run: misses per minute = 0.5 % + trend + gain x other load."""
    rng = np.random.default_rng(seed)
    sample_s = 5.0
    n = int(minutes * 60 / sample_s)
    other = rng.uniform(0, 150, minutes)           # per minute, % of one CPU
    intervals = []
    for i in range(n):
        m = int(i * sample_s // 60)
        j = 2 * sample_s * 100                       # jiffies of both CPUs in the interval
        intervals.append({"t0": i * sample_s, "t1": (i + 1) * sample_s, "jiffies_cpu0": j / 2, "jiffies_cpu1": j / 2,
                          "busy_cpu0": j / 4, "busy_cpu1": j / 4, "steal_cpu0": 1, "steal_cpu1": 1,
                          "ours_cpu0": 0, "ours_cpu1": 0, "other_procs": other[m] / 100 * j / 2, "ours": 0,
                          "nvcsw_master": 10, "nvcsw_slave": 10, "pressure_us": 0, "loadavg_s": sample_s})
    bins, fine = {}, {}
    for role in ("master", "slave"):
        b, f = S.MissBins(1e-4, 60.0), S.MissBins(1e-4, sample_s)
        for mi in range(minutes):
            ratio = (0.5 + trend_pp * mi + load_gain * other[mi]) / 100
            tick = np.arange(mi * 600_000, (mi + 1) * 600_000)
            held = np.zeros(len(tick))
            held[:: max(1, int(round(1 / ratio)))] = 1.0
            cols = {"tick": tick, "timing/held": held, "timing/lateness_us": np.zeros(len(tick))}
            b.add(cols)
            f.add(cols)
        bins[role], fine[role] = b, f
    return bins, fine, intervals, other


def test_analyse_misses_finds_the_load_and_the_trend(tmp_path):
    bins, fine, intervals, other = _synthetic_run(trend_pp=0.05)
    loads = [S.load_rates(b, {"master": 0, "slave": 1}) for b in S.bin_intervals(intervals, 60.0, 10)]
    an = S.analyse_misses(bins["master"].table(10), loads, "master", first=1)
    assert an["bins"] == list(range(1, 10))
    c = an["correlations"]["other_load"]
    assert c["n"] == 9 and c["pearson_r"] > 0.95 and c["spearman_rho"] > 0.9
    assert an["correlations"]["steal"]["pearson_r"] is None            # constant: no correlation
    adj = an["adjusted"]
    assert adj["covariates"] == ["other_load"]                          # steal constant: left out
    assert adj["ci"][0] <= 0.05 <= adj["ci"][1] and adj["ci"][1] - adj["ci"][0] < 0.05
    assert S.verdict(adj, 0.1) == "steady"


def test_summarise_and_table_on_a_synthetic_run(tmp_path):
    bins, fine, intervals, other = _synthetic_run(trend_pp=0.0, load_gain=0.0)
    procs = {}
    for role in ("master", "slave"):
        (tmp_path / role).mkdir()
        (tmp_path / role / "summary.json").write_text(json.dumps({"ticks_run": 6_000_000, "ticks_logged": 6_000_000}))
        procs[role] = SimpleNamespace(returncode=0)
    names = [*procs, *(f"{r}-telemetry" for r in procs)]
    samples = {n: [(t, 280.0) for t in np.arange(0, 600, 5.0)] for n in names}
    # a telemetry child growing 1 MB/min fails the memory goal as a side would
    growing = dict(samples, **{"slave-telemetry": [(t, 120.0 + t / 60.0) for t in np.arange(0, 600, 5.0)]})
    g = S._summarise(tmp_path, 600.0, 5.0, procs, growing, bins, fine, intervals, {"master": 0, "slave": 1})
    assert g["flat_memory"] is True and g["flat_memory_telemetry"] is False and g["meets_floor"] is False
    r = S._summarise(tmp_path, 600.0, 5.0, procs, samples, bins, fine, intervals, {"master": 0, "slave": 1})
    json.dumps(r, allow_nan=False)
    m = r["misses"]["master"]
    assert m["trend"]["slope"] == pytest.approx(0.0, abs=1e-3)
    assert m["trend_verdict"] == "steady" and r["steady_misses"] is True and r["meets_floor"] is True
    assert r["steady_misses_old_criterion"] is True
    assert len(r["load_per_minute"]) == 10 and len(r["load_per_interval"]) == 120
    assert r["load_per_minute"][3]["other_load"] == pytest.approx(other[3], rel=1e-3)
    text = S.format_table([r])
    assert "steady" in text and "former criterion" in text and "misses vs load per minute" in text
    # a 2-minute run: no trend, not judged on it
    r2 = S._summarise(tmp_path, 120.0, 5.0, procs, samples, bins, fine, intervals[:24], {"master": 0, "slave": 1})
    assert r2["steady_misses"] is None and r2["misses"]["master"]["trend_verdict"] == "too short"
    assert "not judged" in S.format_table([r2])
