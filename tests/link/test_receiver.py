"""Tests of the newest-wins receiver (link/receiver.py)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from common.params import ConfigError
from link.model import Link, LinkParams
from link.receiver import Receiver, ReceiverParams


@dataclass(frozen=True)
class Msg:
    seq: Any
    sent_tick: Any
    epoch: Any = 0
    value: Any = None


class NoEpoch:
    __slots__ = ("seq", "sent_tick")

    def __init__(self, seq, sent_tick):
        self.seq, self.sent_tick = seq, sent_tick


def feed(rx, seqs, epoch=0):
    return [rx.offer(Msg(s, s, epoch, f"v{s}")) for s in seqs]


def test_in_order_messages_are_accepted_and_held():
    rx = Receiver()
    assert rx.latest is None and not rx.has_data and rx.age(10) is None
    assert feed(rx, [0, 1, 2]) == [True, True, True]
    assert rx.latest.value == "v2" and rx.newest_seq == 2 and rx.has_data
    # nothing arrives (loss): the last value is held
    assert rx.receive([]) is rx.latest and rx.latest.value == "v2"
    assert rx.receive(None).value == "v2"
    assert rx.counters() == dict(accepted=3, stale=0, duplicate=0, invalid=0, stale_epoch=0, epoch_changes=0,
                                 gaps=0)


def test_duplicates_are_dropped_and_counted():
    rx = Receiver()
    assert feed(rx, [0, 1, 1, 2, 1, 2, 0]) == [True, True, False, True, False, False, False]
    assert rx.duplicate == 4 and rx.stale == 0 and rx.accepted == 3
    assert rx.latest.value == "v2"


def test_reordered_messages_are_stale_and_close_their_gap():
    rx = Receiver()
    assert feed(rx, [0, 3]) == [True, True]
    assert rx.gaps == 2
    assert feed(rx, [1]) == [False]       # late: dropped, but it was not lost
    assert rx.stale == 1 and rx.gaps == 1
    assert feed(rx, [1]) == [False]       # now a duplicate
    assert rx.duplicate == 1 and rx.gaps == 1
    assert feed(rx, [4, 2, 6]) == [True, False, True]
    assert rx.gaps == 1 and rx.stale == 2 and rx.latest.value == "v6"   # 5 missing


def test_gaps_count_lost_sequence_numbers():
    rx = Receiver()
    feed(rx, [10, 11, 15, 16, 20])
    assert rx.gaps == 3 + 3
    assert rx.accepted == 5


def test_beyond_the_window_or_below_the_session_start_is_stale():
    rx = Receiver(ReceiverParams(seq_window=4))
    feed(rx, [5, 15])
    assert rx.gaps == 9
    feed(rx, [8, 4])                      # 8 is 7 back (> window), 4 precedes the session start
    assert rx.stale == 2 and rx.duplicate == 0 and rx.gaps == 9
    feed(rx, [13, 13])
    assert rx.stale == 3 and rx.duplicate == 1 and rx.gaps == 8
    rx = Receiver()
    feed(rx, [5, 7])
    assert rx.gaps == 1
    feed(rx, [3, 3])                      # within the window but before the session's first message
    assert rx.stale == 1 and rx.duplicate == 1 and rx.gaps == 1


def test_age_is_ticks_since_the_held_message_was_sent():
    rx = Receiver()
    rx.offer(Msg(0, 100))
    assert rx.age(100) == 0 and rx.age(107) == 7
    rx.offer(Msg(1, 103))
    assert rx.age(107) == 4
    rx.offer(Msg(1, 106))                 # duplicate seq: ignored, age unchanged
    assert rx.age(107) == 4


def test_age_through_a_link_is_delay_plus_one_and_grows_during_loss():
    d = 20
    link = Link(LinkParams(dt_s=1e-3, delay_ms=float(d), outages=((0.1, 0.01),)))  # no sends in [100, 110)
    rx = Receiver()
    ages = {}
    for k in range(300):
        rx.receive(link.step([Msg(k, k)], k))
        ages[k] = rx.age(k)
    assert all(ages[k] is None for k in range(d + 1))
    assert ages[d + 1] == d + 1
    assert all(ages[k] == d + 1 for k in range(d + 1, 100 + d + 1))
    # messages 100..109 were dropped: at ticks 121..130 the receiver still holds message 99
    assert [ages[k] for k in range(121, 131)] == list(range(d + 2, d + 12))
    assert ages[131] == d + 1
    assert rx.gaps == 10


def test_receiver_over_a_lossy_reordering_link():
    n = 20_000
    link = Link(LinkParams(delay_ms=1.0, jitter_ms=1.0, reorder=True, loss_prob=0.1, duplicate_prob=0.05), seed=3)
    rx = Receiver()
    delivered, k = [], 0
    while k < n or link.in_flight:
        out = link.step([Msg(k, k)] if k < n else [], k)
        delivered += [m.seq for m in out]
        rx.receive(out)
        k += 1
    assert rx.accepted + rx.stale + rx.duplicate == len(delivered)
    assert rx.duplicate == link.duplicated          # the second copy to arrive is always a duplicate
    first, last = delivered[0], max(delivered)
    assert rx.gaps == len(set(range(first, last + 1)) - set(delivered))
    assert rx.newest_seq == last
    # accepted sequence numbers are strictly increasing: replay and check
    rx2, acc = Receiver(), []
    for s in delivered:
        if rx2.offer(Msg(s, s)):
            acc.append(s)
    assert acc == sorted(set(acc)) and acc[-1] == last


# ---- epochs ----------------------------------------------------------------------------------------------------


def test_new_epoch_starts_a_new_session():
    rx = Receiver()
    feed(rx, range(50), epoch=1)
    assert rx.epoch == 1
    assert feed(rx, [0], epoch=2) == [True]       # restarted sender: seq starts over
    assert rx.epoch == 2 and rx.newest_seq == 0 and rx.epoch_changes == 1
    assert rx.gaps == 0
    assert feed(rx, [1, 3], epoch=2) == [True, True]
    assert rx.gaps == 1
    assert feed(rx, [3, 2], epoch=2) == [False, False]
    assert rx.gaps == 0
    # a session may start at any sequence number; nothing before its first message counts as a gap
    assert feed(rx, [100, 102], epoch=3) == [True, True]
    assert feed(rx, [99, 101], epoch=3) == [False, False]
    assert rx.gaps == 0 and rx.stale == 3


def test_same_epoch_never_resets_the_sequence():
    rx = Receiver()
    feed(rx, range(50), epoch=7)
    assert feed(rx, [0, 1], epoch=7) == [False, False]
    assert rx.epoch_changes == 0 and rx.latest.value == "v49"


def test_late_messages_of_a_retired_epoch_are_rejected():
    rx = Receiver()
    feed(rx, range(10), epoch=1)
    feed(rx, [0], epoch=2)
    assert feed(rx, [10, 11], epoch=1) == [False, False]   # still in flight from the old session
    assert rx.stale_epoch == 2 and rx.epoch == 2 and rx.epoch_changes == 1
    assert feed(rx, [1], epoch=2) == [True]


def test_without_epoch_memory_any_different_epoch_is_a_new_session():
    rx = Receiver(ReceiverParams(retired_epochs_kept=0))
    feed(rx, range(10), epoch=1)
    feed(rx, [0], epoch=2)
    assert feed(rx, [10], epoch=1) == [True]
    assert rx.epoch == 1 and rx.epoch_changes == 2


def test_epoch_memory_is_bounded():
    rx = Receiver(ReceiverParams(retired_epochs_kept=2))
    for e in (1, 2, 3, 4):
        feed(rx, [0], epoch=e)
    assert feed(rx, [5], epoch=2) == [False]      # remembered (3 and 2 are the last two retired)
    assert feed(rx, [5], epoch=1) == [True]       # forgotten: treated as new
    assert rx.epoch == 1


def test_increasing_epoch_rule_rejects_any_older_epoch():
    rx = Receiver(ReceiverParams(epoch_rule="increases", retired_epochs_kept=0))
    feed(rx, [0, 1], epoch=10)
    assert feed(rx, [5], epoch=9) == [False]      # older session (or a replay): rejected
    assert feed(rx, [0], epoch=12) == [True]
    assert feed(rx, [9], epoch=10) == [False]
    assert rx.stale_epoch == 2 and rx.epoch == 12 and rx.epoch_changes == 1
    with pytest.raises(ConfigError, match="epoch_rule"):
        ReceiverParams(epoch_rule="newest")


def test_epochs_need_not_be_ordered_and_default_to_zero():
    rx = Receiver()
    feed(rx, [0, 1], epoch=99)
    assert feed(rx, [0], epoch=-5) == [True]
    rx2 = Receiver()
    assert rx2.offer(NoEpoch(3, 3)) and rx2.epoch == 0
    assert not rx2.offer(Msg(3, 3, 0))  # same session (epoch 0), duplicate


def test_reset_forgets_everything():
    rx = Receiver()
    feed(rx, [0, 5], epoch=1)
    rx.reset()
    assert rx.latest is None and rx.epoch is None and rx.gaps == 0 and rx.accepted == 0
    assert feed(rx, [0], epoch=1) == [True]


# ---- odd input -------------------------------------------------------------------------------------------------


class Raises:
    @property
    def seq(self):
        raise RuntimeError("boom")

    sent_tick = 0


class WeirdGetattr:
    def __getattr__(self, name):
        raise KeyError(name)


class BadIndex:
    def __index__(self):
        raise ValueError("no")


ODD = [
    None, 5, "seq", b"x", 1.5, [1, 2], {"seq": 1, "sent_tick": 0}, object(), Raises(), WeirdGetattr(),
    NoEpoch(None, 0), NoEpoch(1, None), NoEpoch("1", 0), NoEpoch(1.0, 0), NoEpoch(True, 0), NoEpoch(1, 2.5),
    NoEpoch(BadIndex(), 0), Msg(1, 0, epoch="a"), Msg(1, 0, epoch=None), Msg(1, 0, epoch=1.0),
    Msg(float("nan"), 0), Msg(1, 0, epoch=False),
]


@pytest.mark.parametrize("msg", ODD, ids=lambda m: type(m).__name__)
def test_odd_messages_are_rejected_and_counted_never_raised(msg):
    rx = Receiver()
    rx.offer(Msg(0, 0, 0, "good"))
    assert rx.offer(msg) is False
    assert rx.invalid == 1 and rx.latest.value == "good" and rx.accepted == 1


def test_odd_batches_never_raise():
    rx = Receiver()
    rx.receive([Msg(0, 0)])

    def broken():
        yield Msg(1, 1)
        raise RuntimeError("source died")

    assert rx.receive(broken()).seq == 1
    assert rx.invalid == 1
    assert rx.receive(42).seq == 1                 # not iterable
    assert rx.receive(np.array([1, 2])).seq == 1   # truthiness would raise; items are invalid
    assert rx.receive(ODD).seq == 1
    assert rx.invalid == 2 + 2 + len(ODD)


def test_numpy_integers_are_integers():
    rx = Receiver()
    assert rx.offer(Msg(np.int64(4), np.int32(7), np.uint8(1)))
    assert rx.newest_seq == 4 and rx.age(10) == 3 and rx.epoch == 1


def test_receiver_params_validation():
    with pytest.raises(ConfigError, match="seq_window"):
        ReceiverParams(seq_window=0)
    with pytest.raises(ConfigError, match="retired_epochs_kept"):
        ReceiverParams(retired_epochs_kept=-1)
    with pytest.raises(TypeError):
        Receiver({"seq_window": 3})


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(
    st.tuples(st.integers(-5, 60), st.integers(0, 2)).map(lambda t: Msg(t[0], 0, t[1])),
    st.sampled_from(ODD)), max_size=80))
def test_fuzz_counters_add_up_and_never_raise(msgs):
    rx = Receiver(ReceiverParams(seq_window=16, retired_epochs_kept=1))
    for m in msgs:
        rx.offer(m)
    c = rx.counters()
    assert c["accepted"] + c["stale"] + c["duplicate"] + c["invalid"] + c["stale_epoch"] == len(msgs)
    assert c["gaps"] >= 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 40), max_size=80))
def test_single_session_gaps_and_acceptance_match_an_oracle(seqs):
    rx = Receiver()  # window larger than any jump here
    accepted = [s for s in seqs if rx.offer(Msg(s, 0))]
    newest, expect = None, []
    for s in seqs:
        if newest is None or s > newest:
            expect.append(s)
            newest = s
    assert accepted == expect
    if seqs:
        first = seqs[0]
        received = {s for s in seqs if s >= first}
        assert rx.gaps == len(set(range(first, max(seqs) + 1)) - received)
        distinct = len(set(seqs))
        assert rx.duplicate == len(seqs) - distinct
