"""Tests of the emulated link model (link/model.py).

Statistical checks compare against closed-form values computed here from the parameters (not from the
code under test), with a tolerance of Z standard errors of the estimator.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings, strategies as st

from common.params import ConfigError
from link.model import Link, LinkParams, LinkState, init_state, ms_to_ticks, set_params, step

Z = 4.0  # tolerance in standard errors


def run_link(params, n_send, seed=0, extra_ticks=None, link=None):
    """Send message ``k`` (the int) at each tick ``k < n_send``; return ``(link, [(release_tick, msg), ...])``
    collected until the queue drains (or for ``extra_ticks`` more ticks)."""
    link = Link(params, seed) if link is None else link
    out = []
    k = 0
    while k < n_send or (link.in_flight if extra_ticks is None else k < n_send + extra_ticks):
        for m in link.step([k] if k < n_send else [], k):
            out.append((k, m))
        k += 1
    return link, out


def loss_pattern(params, n, seed):
    """1 for each of ``n`` messages that was lost, 0 if delivered (link without jitter/duplication)."""
    _, out = run_link(params, n, seed)
    got = bytearray(n)
    for _, m in out:
        got[m] = 1
    return [1 - g for g in got]


def runs_of_ones(bits):
    """Lengths of the maximal runs of 1s that do not touch either end of ``bits``."""
    runs, n, i = [], len(bits), 0
    while i < n:
        if bits[i]:
            j = i
            while j < n and bits[j]:
                j += 1
            if i > 0 and j < n:
                runs.append(j - i)
            i = j
        else:
            i += 1
    return runs


# ---- delay and timing ----------------------------------------------------------------------------------------


def test_zero_delay_releases_on_the_next_tick_never_the_same():
    link = Link(LinkParams(delay_ms=0.0))
    assert link.step(["a"], 5) == []
    assert link.step([], 6) == ["a"]
    assert link.step([], 7) == []


@pytest.mark.parametrize(
    "dt_s, delay_ms, ticks",
    [
        (1e-4, 0.0, 0),
        (1e-4, 0.1, 1),
        (1e-4, 20.0, 200),
        (1e-4, 0.26, 3),   # 2.6 ticks -> 3
        (1e-4, 0.24, 2),   # 2.4 ticks -> 2
        (1e-4, 0.15, 2),   # exact half (1.5) rounds up despite float error
        (1e-3, 0.5, 1),    # exact half rounds up
        (1e-3, 0.49, 0),
        (1e-3, 7.0, 7),
        (2e-3, 9.0, 5),    # 4.5 -> 5
    ],
)
def test_constant_delay_is_exact_in_ticks(dt_s, delay_ms, ticks):
    p = LinkParams(dt_s=dt_s, delay_ms=delay_ms)
    assert p.delay_ticks == ticks == ms_to_ticks(delay_ms, dt_s)
    _, out = run_link(p, 500)
    assert [m for _, m in out] == list(range(500))
    assert all(t == m + 1 + ticks for t, m in out)


def test_several_messages_per_tick_keep_their_order():
    link = Link(LinkParams(delay_ms=0.3))  # 3 ticks at 0.1 ms
    assert link.step(["a", "b", "c"], 0) == []
    assert link.step(["d"], 1) == []
    assert link.step([], 2) == []
    assert link.step([], 3) == []
    assert link.step([], 4) == ["a", "b", "c"]
    assert link.step([], 5) == ["d"]


def test_messages_are_carried_unchanged():
    payload = {"x": [1, 2, 3]}
    link = Link(LinkParams(delay_ms=1.0, jitter_ms=1.0, duplicate_prob=0.5, reorder=True), seed=3)
    outs = []
    outs += link.step([payload], 0)
    for k in range(1, 100):
        outs += link.step([], k)
    assert outs and all(o is payload for o in outs)


def test_skipped_ticks_release_late_but_lose_nothing():
    link = Link(LinkParams(delay_ms=0.2))  # 2 ticks
    link.step([1], 0)
    link.step([2], 1)
    assert link.step([], 10) == [1, 2]


def test_none_input_means_nothing_sent():
    link = Link(LinkParams())
    assert link.step(None, 0) == []
    assert link.sent == 0


# ---- Bernoulli loss --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("p", [0.01, 0.2, 0.5])
def test_bernoulli_loss_rate_within_binomial_bound(p):
    n = 40_000
    link, out = run_link(LinkParams(loss_prob=p, delay_ms=2.0), n, seed=11)
    lost = n - len(out)
    assert link.dropped_loss == lost and link.sent == n and link.delivered == len(out)
    assert abs(lost / n - p) <= Z * math.sqrt(p * (1 - p) / n)


def test_bernoulli_losses_are_independent():
    # P(lost k+1 | lost k) must equal p; ~n*p conditioning events.
    p, n = 0.3, 40_000
    bits = loss_pattern(LinkParams(loss_prob=p), n, seed=5)
    pairs = sum(1 for a, b in zip(bits, bits[1:]) if a)
    both = sum(1 for a, b in zip(bits, bits[1:]) if a and b)
    assert abs(both / pairs - p) <= Z * math.sqrt(p * (1 - p) / pairs)


def test_loss_extremes():
    link, out = run_link(LinkParams(loss_prob=0.0), 1000)
    assert len(out) == 1000 and link.dropped_loss == 0
    link, out = run_link(LinkParams(loss_prob=1.0), 1000)
    assert out == [] and link.dropped_loss == 1000


# ---- Gilbert-Elliott loss --------------------------------------------------------------------------------------


def ge_oracle(pgb, pbg, k, h):
    """Stationary loss rate and asymptotic variance (per message) of the loss indicator of a two-state
    chain with transition probabilities pgb (good->bad), pbg (bad->good) and loss probabilities k (good),
    h (bad): Var = pi_B h(1-h) + pi_G k(1-k) + (h-k)^2 pi_B pi_G (1+lam)/(1-lam), lam = 1 - pgb - pbg."""
    pi_b = pgb / (pgb + pbg)
    pi_g = 1 - pi_b
    lam = 1 - pgb - pbg
    mean = pi_g * k + pi_b * h
    var = pi_b * h * (1 - h) + pi_g * k * (1 - k) + (h - k) ** 2 * pi_b * pi_g * (1 + lam) / (1 - lam)
    return mean, var


def test_gilbert_elliott_stationary_loss_rate_general_chain():
    pgb, pbg, k, h = 0.02, 0.25, 0.01, 0.7
    n = 100_000
    p = LinkParams(ge_good_to_bad_prob=pgb, ge_bad_to_good_prob=pbg, ge_loss_good_prob=k, ge_loss_bad_prob=h)
    bits = loss_pattern(p, n, seed=21)
    mean, var = ge_oracle(pgb, pbg, k, h)
    assert abs(sum(bits) / n - mean) <= Z * math.sqrt(var / n)


def test_gilbert_elliott_from_mean_loss_and_burst_length():
    target_loss, target_burst = 0.05, 4.0
    p = LinkParams.gilbert_elliott(target_loss, target_burst)
    # Closed form of the simple Gilbert channel: burst length ~ Geometric(r), mean 1/r; pi_B = p/(p+r).
    r = p.ge_bad_to_good_prob
    q = p.ge_good_to_bad_prob
    assert r == pytest.approx(1 / target_burst)
    assert q / (q + r) == pytest.approx(target_loss)
    n = 200_000
    bits = loss_pattern(p, n, seed=8)
    mean, var = ge_oracle(q, r, 0.0, 1.0)
    assert abs(sum(bits) / n - target_loss) <= Z * math.sqrt(var / n)
    bursts = runs_of_ones(bits)
    var_burst = (1 - r) / r ** 2
    assert abs(sum(bursts) / len(bursts) - target_burst) <= Z * math.sqrt(var_burst / len(bursts))
    # good runs between bursts ~ Geometric(q), mean 1/q
    goods = runs_of_ones([1 - b for b in bits])
    var_good = (1 - q) / q ** 2
    assert abs(sum(goods) / len(goods) - 1 / q) <= Z * math.sqrt(var_good / len(goods))


def test_gilbert_elliott_chain_starts_in_its_stationary_distribution():
    # Over many seeds the very first message is lost with the stationary probability pi_B (Gilbert: h=1, k=0).
    p = LinkParams.gilbert_elliott(0.2, 4.0)
    seeds = 4000
    first_lost = 0
    for seed in range(seeds):
        link = Link(p, seed)
        link.step([0], 0)
        first_lost += link.dropped_loss
    assert abs(first_lost / seeds - 0.2) <= Z * math.sqrt(0.2 * 0.8 / seeds)


def test_gilbert_elliott_bursts_are_longer_than_bernoulli_at_same_rate():
    n = 50_000
    ge = loss_pattern(LinkParams.gilbert_elliott(0.1, 8.0), n, seed=2)
    be = loss_pattern(LinkParams(loss_prob=0.1), n, seed=2)
    assert sum(runs_of_ones(ge)) / len(runs_of_ones(ge)) > 3 * sum(runs_of_ones(be)) / len(runs_of_ones(be))


def test_gilbert_elliott_zero_loss_builds_a_lossless_link():
    p = LinkParams.gilbert_elliott(0.0, 3.0)
    link, out = run_link(p, 2000)
    assert len(out) == 2000


# ---- jitter and reordering -------------------------------------------------------------------------------------


def delays(out):
    return [t - m - 1 for t, m in out]


def inversions(seq):
    return sum(1 for a, b in zip(seq, seq[1:]) if b < a)


def test_uniform_jitter_with_reordering_reorders_and_has_the_right_spread():
    n = 20_000
    p = LinkParams(delay_ms=1.0, jitter_ms=2.0, jitter_dist="uniform", reorder=True)  # 10 + U[0, 20] ticks
    _, out = run_link(p, n, seed=4)
    msgs = [m for _, m in out]
    assert sorted(msgs) == list(range(n))
    assert inversions(msgs) > 100
    d = delays(out)
    assert min(d) == 10 and max(d) == 30
    # round(20 U) has mean 10 and variance 400/12 + 1/12 (uniform plus rounding)
    mean = sum(d) / n
    assert abs(mean - 20.0) <= Z * math.sqrt((400 / 12 + 1 / 12) / n)


def test_exponential_jitter_mean():
    n = 20_000
    mu = 5.0  # ticks: 0.5 ms at 0.1 ms
    p = LinkParams(jitter_ms=0.5, jitter_dist="exponential", reorder=True)
    _, out = run_link(p, n, seed=9)
    d = delays(out)
    # E[floor(X + 1/2)] for X ~ Exp(mean mu) = sum_{m>=1} P(X >= m - 1/2) = e^{-1/(2mu)} / (1 - e^{-1/mu})
    expected = math.exp(-0.5 / mu) / (1 - math.exp(-1 / mu))
    assert min(d) == 0
    assert abs(sum(d) / n - expected) <= Z * math.sqrt((mu ** 2 + 1 / 12) / n)


@pytest.mark.parametrize("dist", ["uniform", "exponential"])
def test_jitter_without_reordering_never_reorders_and_is_the_running_max(dist):
    n = 20_000
    base = dict(delay_ms=1.0, jitter_ms=2.0, jitter_dist=dist, loss_prob=0.05)
    _, fifo = run_link(LinkParams(reorder=False, **base), n, seed=6)
    _, free = run_link(LinkParams(reorder=True, **base), n, seed=6)
    msgs = [m for _, m in fifo]
    assert inversions(msgs) == 0
    assert inversions([m for _, m in free]) > 0
    # The random draws do not depend on `reorder`, so with the same seed each message's own release tick is
    # its tick in the reordering run; without reordering it must be the running maximum of those.
    own = {m: t for t, m in free}
    assert set(own) == set(msgs)
    expected, running = [], -1
    for m in sorted(own):
        running = max(running, own[m])
        expected.append((running, m))
    assert fifo == expected
    assert any(own[m] < t for t, m in fifo)  # the rule actually held some messages back


def test_duplicates_without_reordering_never_overtake():
    _, out = run_link(LinkParams(jitter_ms=2.0, duplicate_prob=0.3), 10_000, seed=12)
    msgs = [m for _, m in out]
    assert msgs == sorted(msgs) and len(msgs) > 12_000


# ---- duplication -----------------------------------------------------------------------------------------------


def test_duplication_rate_within_binomial_bound():
    n, p = 40_000, 0.1
    link, out = run_link(LinkParams(duplicate_prob=p, delay_ms=0.5), n, seed=13)
    counts = {}
    for _, m in out:
        counts[m] = counts.get(m, 0) + 1
    assert set(counts) == set(range(n)) and set(counts.values()) <= {1, 2}
    dups = len(out) - n
    assert link.duplicated == dups
    assert abs(dups / n - p) <= Z * math.sqrt(p * (1 - p) / n)
    # without jitter the copy arrives with the original, right after it
    ticks = {}
    for t, m in out:
        ticks.setdefault(m, []).append(t)
    assert all(len(set(v)) == 1 for v in ticks.values())
    assert [m for _, m in out] == sorted(m for _, m in out)


def test_duplicate_copies_get_their_own_jitter():
    n = 5000
    _, out = run_link(LinkParams(duplicate_prob=0.5, jitter_ms=2.0, reorder=True), n, seed=1)
    ticks = {}
    for t, m in out:
        ticks.setdefault(m, []).append(t)
    pairs = [v for v in ticks.values() if len(v) == 2]
    assert len(pairs) > 1000
    assert sum(1 for a, b in pairs if a != b) > 0.8 * len(pairs)


# ---- outages ---------------------------------------------------------------------------------------------------


def test_outage_drops_exactly_the_window_and_spares_in_flight_messages():
    p = LinkParams(dt_s=1e-3, delay_ms=50.0, outages=((0.5, 0.2),))  # ticks [500, 700)
    link, out = run_link(p, 1000)
    got = {m: t for t, m in out}
    assert sorted(set(range(1000)) - set(got)) == list(range(500, 700))
    assert link.dropped_outage == 200 and link.dropped_loss == 0
    assert got[499] == 550 and got[700] == 751
    # messages sent before the window are delivered during it
    assert [m for t, m in out if 500 <= t < 700] == list(range(449, 500))


def test_overlapping_empty_and_fractional_outage_windows():
    p = LinkParams(dt_s=1e-4, outages=((0.0123, 0.0007), (0.01, 0.001), (0.0105, 0.001), (0.02, 0.0)))
    link, out = run_link(p, 300)
    dropped = sorted(set(range(300)) - {m for _, m in out})
    assert dropped == list(range(100, 115)) + list(range(123, 130))
    assert link.dropped_outage == len(dropped)


def test_outage_and_random_losses_are_counted_separately():
    p = LinkParams(loss_prob=0.5, outages=((0.001, 0.001),))  # ticks [10, 20)
    link, out = run_link(p, 1000, seed=3)
    assert link.dropped_outage == 10
    assert link.dropped_loss + link.dropped_outage + len(out) == 1000
    assert not any(10 <= m < 20 for _, m in out)


# ---- determinism -----------------------------------------------------------------------------------------------

EVERYTHING = LinkParams(delay_ms=1.0, jitter_ms=1.5, jitter_dist="exponential", reorder=True, loss_prob=0.05,
                        ge_good_to_bad_prob=0.01, ge_bad_to_good_prob=0.3, duplicate_prob=0.05,
                        outages=((0.05, 0.01),))


def test_same_seed_same_output_different_seed_different_output():
    _, a = run_link(EVERYTHING, 5000, seed=42)
    _, b = run_link(EVERYTHING, 5000, seed=42)
    _, c = run_link(EVERYTHING, 5000, seed=43)
    assert a == b
    assert a != c


def test_pure_step_function_matches_link_wrapper():
    _, via_link = run_link(EVERYTHING, 3000, seed=5)
    state = init_state(EVERYTHING, seed=5)
    via_step, k = [], 0
    while k < 3000 or state.in_flight:
        state2, out = step(EVERYTHING, state, [k] if k < 3000 else [], k)
        assert state2 is state
        via_step += [(k, m) for m in out]
        k += 1
    assert via_step == via_link
    assert isinstance(state, LinkState)


def test_directions_are_independent_instances():
    fwd = Link(LinkParams(delay_ms=1.0), seed=1)
    back = Link(LinkParams(delay_ms=3.0, loss_prob=1.0), seed=2)
    for k in range(100):
        fwd.step([k], k)
        back.step([k], k)
    assert fwd.dropped_loss == 0 and back.dropped_loss == 100


# ---- validation ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(delay_ms=-1.0), "delay_ms"),
        (dict(delay_ms=float("nan")), "delay_ms"),
        (dict(delay_ms=float("inf")), "delay_ms"),
        (dict(loss_prob=1.5), "loss_prob"),
        (dict(loss_prob=-0.1), "loss_prob"),
        (dict(loss_prob=float("nan")), "loss_prob"),
        (dict(jitter_ms=-0.5), "jitter_ms"),
        (dict(jitter_ms=float("nan")), "jitter_ms"),
        (dict(jitter_dist="gaussian"), "jitter_dist"),
        (dict(duplicate_prob=2.0), "duplicate_prob"),
        (dict(dt_s=0.0), "dt_s"),
        (dict(dt_s=float("nan")), "dt_s"),
        (dict(ge_good_to_bad_prob=1.1), "ge_good_to_bad_prob"),
        (dict(ge_bad_to_good_prob=float("nan")), "ge_bad_to_good_prob"),
        (dict(ge_loss_good_prob=-1.0), "ge_loss_good_prob"),
        (dict(ge_loss_bad_prob=3.0), "ge_loss_bad_prob"),
        (dict(reorder="yes"), "reorder"),
        (dict(loss_prob="0.1"), "loss_prob"),
        (dict(outages=((1.0, -1.0),)), "outages"),
        (dict(outages=((float("nan"), 1.0),)), "outages"),
        (dict(outages=((-1.0, 1.0),)), "outages"),
        (dict(outages=((1.0,),)), "outages"),
        (dict(outages=("ab",)), "outages"),
        (dict(outages=((1.0, "x"),)), "outages"),
        (dict(outages=5), "outages"),
    ],
)
def test_invalid_parameters_raise_config_error_naming_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        LinkParams(**kwargs)


def test_outages_given_as_lists_are_normalised():
    p = LinkParams(outages=[[1, 2], (0.5, 0.25)])
    assert p.outages == ((1.0, 2.0), (0.5, 0.25))
    assert p.outage_ticks == ((5000, 7500), (10000, 30000))


@pytest.mark.parametrize(
    "loss, burst, word",
    [(1.0, 3.0, "mean_loss_prob"), (-0.1, 3.0, "mean_loss_prob"), (float("nan"), 3.0, "mean_loss_prob"),
     (0.1, 0.5, "mean_burst_len"), (0.1, float("inf"), "mean_burst_len"), (0.9, 1.0, "not reachable")],
)
def test_gilbert_elliott_constructor_validation(loss, burst, word):
    with pytest.raises(ConfigError, match=word):
        LinkParams.gilbert_elliott(loss, burst)


def test_gilbert_elliott_constructor_passes_other_fields_and_refuses_chain_fields():
    p = LinkParams.gilbert_elliott(0.02, 5.0, delay_ms=20.0, dt_s=1e-3)
    assert p.delay_ticks == 20
    with pytest.raises(ConfigError, match="ge_loss_bad_prob"):
        LinkParams.gilbert_elliott(0.02, 5.0, ge_loss_bad_prob=0.5)


def test_bad_seed_and_bad_params_objects_are_rejected():
    with pytest.raises(ConfigError, match="seed"):
        Link(LinkParams(), seed=1.5)
    with pytest.raises(ConfigError, match="LinkParams"):
        set_params(Link(), {"delay_ms": 3})
    with pytest.raises(TypeError):
        set_params(object(), LinkParams())


# ---- run-time parameter changes --------------------------------------------------------------------------------


def test_delay_decrease_keeps_in_flight_messages_and_fifo_order():
    link = Link(LinkParams(delay_ms=20.0))  # 200 ticks
    out = []
    for k in range(400):
        if k == 100:
            link.set_params(link.params.replace(delay_ms=0.0))
        out += [(k, m) for m in link.step([k], k)]
    got = dict((m, t) for t, m in out)
    assert all(got[m] == m + 201 for m in range(100))        # in flight: original schedule
    assert all(got[m] == 300 for m in range(100, 300))        # queued behind them, released together
    assert [m for _, m in out] == list(range(len(out)))        # never reordered


def test_delay_decrease_with_reordering_lets_new_messages_overtake():
    link = Link(LinkParams(delay_ms=20.0, reorder=True))
    out = []
    for k in range(400):
        if k == 100:
            set_params(link, link.params.replace(delay_ms=0.0))
        out += [(k, m) for m in link.step([k], k)]
    got = dict((m, t) for t, m in out)
    assert all(got[m] == m + 201 for m in range(100))
    assert all(got[m] == m + 1 for m in range(100, 399))


def test_delay_increase_applies_to_new_messages_only():
    link = Link(LinkParams(delay_ms=0.0))
    out = []
    for k in range(100):
        if k == 50:
            link.set_params(LinkParams(delay_ms=1.0))  # 10 ticks
        out += [(k, m) for m in link.step([k], k)]
    got = dict((m, t) for t, m in out)
    assert all(got[m] == m + 1 for m in range(50))
    assert all(got[m] == m + 11 for m in range(50, 89))


def test_loss_switched_on_live_spares_in_flight_messages():
    link = Link(LinkParams(delay_ms=5.0))  # 50 ticks
    out = []
    for k in range(200):
        if k == 30:
            link.set_params(link.params.replace(loss_prob=1.0))
        out += [m for m in link.step([k] if k < 100 else [], k)]
    assert out == list(range(30))
    assert link.dropped_loss == 70


def test_pure_step_adopts_new_params_and_set_params_on_bare_state():
    p0, p1 = LinkParams(delay_ms=1.0), LinkParams(delay_ms=0.0)
    state = init_state(p0, seed=0)
    step(p0, state, ["a"], 0)          # due at tick 11
    step(p1, state, ["b"], 1)          # new params adopted: nominally due at 2, fifo -> 11
    assert state.params is p1
    assert step(p1, state, [], 10)[1] == []
    assert step(p1, state, [], 11)[1] == ["a", "b"]
    assert set_params(state, p0) is state and state.params is p0


def test_toggling_reordering_live_keeps_every_message():
    n = 6000
    link = Link(LinkParams(delay_ms=2.0, jitter_ms=3.0, reorder=True), seed=17)
    out, k = [], 0
    while k < n or link.in_flight:
        if k and k % 1000 == 0 and k < n:
            link.set_params(link.params.replace(reorder=not link.params.reorder))
        out += link.step([k] if k < n else [], k)
        k += 1
    assert sorted(out) == list(range(n))
    assert inversions(out) > 0


# ---- conservation (property-based) -----------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    delay_ms=st.floats(0.0, 3.0),
    jitter_ms=st.floats(0.0, 3.0),
    dist=st.sampled_from(["uniform", "exponential"]),
    reorder=st.booleans(),
    loss=st.floats(0.0, 1.0),
    dup=st.floats(0.0, 1.0),
    pgb=st.floats(0.0, 1.0),
    pbg=st.floats(0.0, 1.0),
    per_tick=st.integers(0, 3),
    seed=st.integers(0, 2 ** 32),
)
def test_conservation_and_ordering(delay_ms, jitter_ms, dist, reorder, loss, dup, pgb, pbg, per_tick, seed):
    p = LinkParams(delay_ms=delay_ms, jitter_ms=jitter_ms, jitter_dist=dist, reorder=reorder, loss_prob=loss,
                   duplicate_prob=dup, ge_good_to_bad_prob=pgb, ge_bad_to_good_prob=pbg,
                   outages=((0.01, 0.005),))
    link = Link(p, seed)
    out, k, n = [], 0, 300
    while k < n or link.in_flight:
        sent = [(k, i) for i in range(per_tick)] if k < n else []
        for m in link.step(sent, k):
            assert m[0] + 1 + p.delay_ticks <= k  # never early
            out.append(m)
        k += 1
    c = link.counters()
    assert c["sent"] == n * per_tick
    assert c["delivered"] == len(out) == c["sent"] - c["dropped_loss"] - c["dropped_outage"] + c["duplicated"]
    assert not any(100 <= m[0] < 150 for m in out)
    if not reorder:
        assert out == sorted(out)


# ---- fault timeline (LinkParams.faults) --------------------------------------------------------------------

from link.model import LinkFault  # noqa: E402

MS = 1e-3  # 1 ms ticks: a tick is a millisecond, a second is 1000 ticks


def _sent_and_released(params, n, seed=0):
    """Send message ``k`` at each tick ``k < n``; return {message: [release ticks]} once the queue drains."""
    link, out = run_link(params, n, seed)
    got: dict[int, list[int]] = {}
    for tick, m in out:
        got.setdefault(m, []).append(tick)
    return link, got


def test_outage_fault_is_the_outage_window():
    base = dict(dt_s=MS, delay_ms=5.0, loss_prob=0.1)
    a = run_link(LinkParams(**base, outages=((1.0, 0.5),)), 3000, seed=4)[1]
    b = run_link(LinkParams(**base, faults=(LinkFault(kind="outage", at_s=1.0, duration_s=0.5),)), 3000, seed=4)[1]
    assert a == b
    assert not any(1000 <= m < 1500 for _, m in b) and any(m < 1000 for _, m in b)


def test_delay_fault_adds_its_delay_inside_the_window_only_and_keeps_order():
    p = LinkParams(dt_s=MS, delay_ms=5.0, faults=(LinkFault(kind="delay", at_s=1.0, duration_s=0.5, delay_ms=300.0),))
    link, got = _sent_and_released(p, 3000)
    assert sorted(got) == list(range(3000))                  # nothing lost, nothing duplicated
    for m, (r,) in got.items():
        if m < 1000:
            assert r == m + 1 + 5
        elif m < 1500:
            assert r == m + 1 + 305
        else:
            # after the window a FIFO link queues behind what is still in flight, then runs at the base delay
            assert r == max(m + 1 + 5, 1499 + 1 + 305)
    assert [r for _, (r,) in sorted(got.items())] == sorted(r for (r,) in got.values())
    assert link.delay_ticks == 5


def test_jitter_fault_reorders_only_inside_its_window():
    p = LinkParams(dt_s=MS, delay_ms=2.0,
                   faults=(LinkFault(kind="jitter", at_s=1.0, duration_s=1.0, jitter_ms=20.0),))
    _, got = _sent_and_released(p, 3000, seed=3)
    inside = [m for m in got if 1000 <= m < 2000]
    assert len(inside) == 1000
    assert all(got[m] == [m + 3] for m in got if m < 1000)
    overtaken = sum(1 for m in inside if got[m][0] > got[m + 1][0])
    assert overtaken > 100                                   # uniform 0-20 ticks of jitter: most pairs cross
    extra = [got[m][0] - (m + 3) for m in inside]
    assert min(extra) >= 0 and max(extra) <= 20
    assert abs(sum(extra) / len(extra) - 10.0) < Z * math.sqrt(20 * 22 / 12 / len(extra))   # uniform on 0..20
    assert all(got[m] == [m + 3] for m in got if m >= 2025)   # base rule again once the window's messages drained


def test_duplicate_fault_rate_inside_the_window_and_none_outside():
    n_win, q = 4000, 0.5
    p = LinkParams(dt_s=MS, faults=(LinkFault(kind="duplicate", at_s=1.0, duration_s=n_win * MS, duplicate_prob=q),))
    link, got = _sent_and_released(p, 1000 + n_win + 1000, seed=9)
    dups = [m for m, r in got.items() if len(r) == 2]
    assert all(1000 <= m < 1000 + n_win for m in dups)
    assert abs(len(dups) / n_win - q) < Z * math.sqrt(q * (1 - q) / n_win)
    assert link.duplicated == len(dups)


def test_burst_loss_fault_mean_loss_and_burst_length_inside_the_window_only():
    loss, burst, n_win = 0.5, 10.0, 20000
    p = LinkParams(dt_s=MS, faults=(LinkFault(kind="burst_loss", at_s=1.0, duration_s=n_win * MS, loss_prob=loss,
                                              burst_len=burst),))
    bits = loss_pattern(p, 1000 + n_win + 1000, seed=11)
    assert not any(bits[:1000]) and not any(bits[1000 + n_win:])
    win = bits[1000:1000 + n_win]
    # the loss indicator of a two-state chain: Var(mean) = pi (1 - pi) / n (1 + lam) / (1 - lam), lam = 1 - p - r
    r = 1.0 / burst
    pgb = r * loss / (1 - loss)
    lam = 1.0 - pgb - r
    se = math.sqrt(loss * (1 - loss) / n_win * (1 + lam) / (1 - lam))
    assert abs(sum(win) / n_win - loss) < Z * se
    runs = runs_of_ones(win)
    se_run = math.sqrt(1 - r) / r / math.sqrt(len(runs))     # geometric run lengths
    assert abs(sum(runs) / len(runs) - burst) < Z * se_run


def test_overlapping_faults_combine_and_at_tick_gives_the_parameters_in_force():
    p = LinkParams(dt_s=MS, delay_ms=10.0, faults=(
        LinkFault(kind="delay", at_s=1.0, duration_s=2.0, delay_ms=100.0),
        LinkFault(kind="delay", at_s=2.0, duration_s=2.0, delay_ms=50.0),
        LinkFault(kind="duplicate", at_s=2.5, duration_s=0.1, duplicate_prob=0.25)))
    assert p.at_tick(999) is p
    assert p.at_tick(1000).delay_ms == 110.0
    assert p.at_tick(2000).delay_ms == 160.0 and p.at_tick(2000).duplicate_prob == 0.0
    assert p.at_tick(2550).duplicate_prob == 0.25
    assert p.at_tick(3000).delay_ms == 60.0
    assert p.at_tick(4000) is p
    assert p.fault_edges == (1000, 2000, 2500, 2600, 3000, 4000)


def test_fault_timeline_is_reproducible_and_survives_a_run_time_parameter_change():
    f = (LinkFault(kind="burst_loss", at_s=0.5, duration_s=1.0, loss_prob=0.3),
         LinkFault(kind="jitter", at_s=0.8, duration_s=0.5, jitter_ms=5.0))
    p = LinkParams(dt_s=MS, delay_ms=3.0, faults=f)
    assert run_link(p, 2000, seed=5)[1] == run_link(p, 2000, seed=5)[1]
    # a change made while the delay window is open: the new base parameters' window still applies
    p1 = LinkParams(dt_s=MS, delay_ms=3.0, faults=(LinkFault(kind="delay", at_s=1.0, duration_s=1.0, delay_ms=50.0),))
    link = Link(p1)
    released = {}
    for k in range(3000):
        if k == 1500:
            link.set_params(dataclasses.replace(p1, delay_ms=7.0))
        for m in link.step([k], k):
            released[m] = k
    assert released[1400] == 1400 + 1 + 53
    assert released[1600] == 1600 + 1 + 57
    assert released[2500] == 2500 + 1 + 7


@pytest.mark.parametrize("kw, fragment", [
    (dict(kind="burst_loss"), "LinkFault.loss_prob: kind 'burst_loss' needs loss_prob > 0"),
    (dict(kind="burst_loss", loss_prob=0.6), "LinkFault.loss_prob: must be <= 0.5"),
    (dict(kind="delay", delay_ms=1500.0), "LinkFault.delay_ms: must be <= 1000.0 ms"),
    (dict(kind="jitter"), "LinkFault.jitter_ms: kind 'jitter' needs jitter_ms > 0"),
    (dict(kind="outage", delay_ms=5.0), "LinkFault.delay_ms: not used by kind 'outage'"),
    (dict(kind="delay", delay_ms=5.0, reorder=False), "LinkFault.reorder: not used by kind 'delay'"),
    (dict(kind="outage", duration_s=0.0), "LinkFault.duration_s: must be > 0.0 s"),
    (dict(kind="outage", at_s=-1.0), "LinkFault.at_s: must be >= 0.0 s"),
    (dict(kind="flood"), "LinkFault.kind: 'flood' is not one of"),
])
def test_link_fault_validation_names_the_field(kw, fragment):
    with pytest.raises(ConfigError) as e:
        LinkFault(**kw)
    assert fragment in str(e.value)
