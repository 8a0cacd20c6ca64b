"""Tests of the newest-wins receiver (link/receiver.py).

Besides the worked examples, a Hypothesis state machine (:class:`ReceiverMachine`) drives one receiver with
random streams (stale, duplicate and future sequence numbers, huge jumps, epochs old and new, other senders,
malformed objects, resets) and checks every counter, the held message and the session after each step against
:class:`ReceiverModel`, a second implementation written from the module docstring with plain sets (no bit
window), so that the two can disagree.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from common.params import ConfigError
from link.model import Link, LinkParams
from link.receiver import Receiver, ReceiverParams


@dataclass(frozen=True)
class Msg:
    seq: Any
    sent_tick: Any
    epoch: Any = 0
    value: Any = None
    sender: Any = None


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
    assert rx.counters() == dict(accepted=3, stale=0, duplicate=0, invalid=0, wrong_sender=0, stale_epoch=0,
                                 epoch_changes=0, gaps=0)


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


FUZZ = settings(max_examples=1000, deadline=None, database=None)


@FUZZ
@given(st.lists(st.one_of(
    st.tuples(st.integers(-5, 60), st.integers(0, 2), st.sampled_from(["m", "m", "m", "x", None])).map(
        lambda t: Msg(t[0], 0, t[1], sender=t[2])),
    st.sampled_from(ODD)), max_size=50))
def test_fuzz_counters_add_up_and_never_raise(msgs):
    rx = Receiver(ReceiverParams(seq_window=16, retired_epochs_kept=1))
    for m in msgs:
        rx.offer(m)
    c = rx.counters()
    assert (c["accepted"] + c["stale"] + c["duplicate"] + c["invalid"] + c["wrong_sender"] + c["stale_epoch"]
            == len(msgs))
    assert c["gaps"] >= 0


@FUZZ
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


# ---- senders ---------------------------------------------------------------------------------------------------


def test_the_first_sender_is_kept_and_others_are_rejected():
    rx = Receiver()
    assert rx.peer is None
    assert rx.offer(Msg(0, 0, 1, sender="master"))
    assert rx.peer == "master"
    # another sender cannot start a session, retire the epoch or move the sequence, whatever its numbers
    for m in (Msg(1, 1, 1, sender="intruder"), Msg(10**9, 0, 1, sender="intruder"), Msg(0, 0, 2, sender="x"),
              Msg(5, 5, 1, sender=None), Msg(5, 5, 1, sender="Master")):
        assert not rx.offer(m)
    assert rx.wrong_sender == 5 and rx.epoch == 1 and rx.newest_seq == 0 and rx.epoch_changes == 0
    assert rx.offer(Msg(1, 1, 1, sender="master")) and rx.gaps == 0
    assert rx.offer(Msg(0, 9, 2, sender="master"))           # the same peer restarted: a new session
    assert rx.epoch_changes == 1 and rx.peer == "master"
    rx.reset()
    assert rx.peer is None and rx.wrong_sender == 0
    assert rx.offer(Msg(0, 0, 1, sender="other")) and rx.peer == "other"


def test_a_configured_sender_is_the_only_one_accepted_even_first():
    rx = Receiver(ReceiverParams(sender="master"))
    assert rx.peer == "master"
    assert not rx.offer(Msg(0, 0, 1, sender="intruder")) and not rx.offer(Msg(0, 0, 1))
    assert rx.wrong_sender == 2 and not rx.has_data
    assert rx.offer(Msg(0, 0, 1, sender="master"))
    rx.reset()
    assert rx.peer == "master"
    for bad in ("a b", "x" * 65, "é", "\n"):
        with pytest.raises(ConfigError, match="sender"):
            ReceiverParams(sender=bad)


def test_messages_without_a_sender_form_one_anonymous_peer():
    rx = Receiver()
    assert rx.offer(NoEpoch(0, 0)) and rx.peer is None
    assert rx.offer(Msg(1, 1)) and not rx.offer(Msg(2, 2, sender="m"))
    assert rx.wrong_sender == 1
    assert not Receiver().offer(Msg(0, 0, sender=b"master"))   # not a str: invalid, not a sender


def test_decoded_frames_from_a_second_sender_never_reach_the_side():
    """Through the wire format: a second process on the key (valid frames, other id) is dropped."""
    from common.messages import MasterMsg, encode, try_decode

    def frame(sender, epoch, seq):
        return encode(MasterMsg(sender=sender, epoch=epoch, seq=seq, sent_tick=seq, send_time_s=1.0,
                                position=1e-3 * seq, velocity=0.0, force=0.0))

    rx = Receiver()
    frames = []
    for k in range(1, 200):
        frames.append(frame("master", 1000, k))
        frames.append(frame("intruder", 999 + k, 10**6 + k))      # new epochs and future sequence numbers
    for f in frames:
        msg, reason = try_decode(f, MasterMsg)
        assert reason is None
        rx.offer(msg)
    assert rx.accepted == 199 and rx.wrong_sender == 199 and rx.latest.sender == "master"
    assert rx.newest_seq == 199 and rx.epoch_changes == 0 and rx.gaps == 0


# ---- state machine against an independent model ----------------------------------------------------------------


class ReceiverModel:
    """The acceptance rules of the module docstring restated with unbounded sets (no bit window, no floor
    variable): received sequence numbers are kept in a set, and the window only limits what the receiver may
    remember (a number more than ``seq_window - 1`` below the newest is never a duplicate, and never closes a
    gap)."""

    def __init__(self, p: ReceiverParams):
        self.p = p
        self.reset()

    def reset(self):
        self.peer = self.p.sender or None
        self.session = None              # (epoch, first seq) of the current session
        self.newest = None
        self.received: set = set()       # sequence numbers of the current session within the window
        self.retired: list = []
        self.past_gaps = 0
        self.latest = None
        self.c = dict(accepted=0, stale=0, duplicate=0, invalid=0, wrong_sender=0, stale_epoch=0, epoch_changes=0)

    def gaps(self) -> int:
        if self.session is None:
            return self.past_gaps
        first = self.session[1]
        got = sum(1 for s in self.received if first <= s <= self.newest)
        return self.past_gaps + (self.newest - first + 1) - got

    def _start(self, msg, epoch, seq):
        self.session = (epoch, seq)
        self.newest = seq
        self.received = {seq}
        self._accept(msg)

    def _accept(self, msg):
        self.latest = msg
        self.c["accepted"] += 1

    def offer(self, msg, valid: bool, sender, epoch, seq) -> bool:
        if not valid:
            self.c["invalid"] += 1
            return False
        if (self.session is not None or self.p.sender) and sender != self.peer:
            self.c["wrong_sender"] += 1
            return False
        if self.session is None:
            self.peer = sender
            self._start(msg, epoch, seq)
            return True
        cur = self.session[0]
        if epoch != cur:
            k = self.p.retired_epochs_kept
            kept = self.retired[-k:] if k else []   # the last k epochs left behind
            if epoch in kept or (self.p.epoch_rule == "increases" and epoch < cur):
                self.c["stale_epoch"] += 1
                return False
            self.past_gaps = self.gaps()
            self.retired.append(cur)
            self.c["epoch_changes"] += 1
            self._start(msg, epoch, seq)
            return True
        if seq > self.newest:
            self.newest = seq
            self.received.add(seq)
            self._accept(msg)
            return True
        remembered = self.newest - seq < self.p.seq_window
        if remembered and seq in self.received:
            self.c["duplicate"] += 1
            return False
        if remembered:
            self.received.add(seq)
        self.c["stale"] += 1
        return False


_HUGE = 2**63 - 1
_INVALID = ODD + [Msg(1, 0, 1, sender=5), Msg(1, 0, 1, sender=b"master"), Msg(True, 0, 1, sender="master")]


class ReceiverMachine(RuleBasedStateMachine):
    """Random streams into one :class:`Receiver`, checked step by step against :class:`ReceiverModel`."""

    @initialize(window=st.sampled_from([1, 2, 3, 8, 64, 1024]), kept=st.sampled_from([0, 1, 2, 8]),
                rule=st.sampled_from(["differs", "increases"]), sender=st.sampled_from(["", "", "master"]))
    def setup(self, window, kept, rule, sender):
        self.p = ReceiverParams(seq_window=window, retired_epochs_kept=kept, epoch_rule=rule, sender=sender)
        self.rx = Receiver(self.p)
        self.model = ReceiverModel(self.p)
        self.tick = 0

    def _offer(self, msg, valid, sender, epoch, seq):
        self.tick += 1
        got = self.rx.offer(msg)
        want = self.model.offer(msg, valid, sender, epoch, seq)
        assert got is want, (msg, got, want)

    @rule(sender=st.sampled_from(["master"] * 6 + ["intruder", None]),
          epoch=st.sampled_from([0, 1, 2, 3, 7, -1, _HUGE]),
          delta=st.one_of(st.integers(-70, 3), st.sampled_from([4, 63, 64, 65, 1023, 1024, 1025, 10**6])),
          absolute=st.sampled_from([None] * 6 + [0, -5, _HUGE]))
    def offer_message(self, sender, epoch, delta, absolute):
        """Stale, duplicate, next and future sequence numbers relative to the newest, or absolute ones."""
        base = self.model.newest if self.model.newest is not None else 0
        seq = absolute if absolute is not None else base + delta
        self._offer(Msg(seq, self.tick, epoch, value=self.tick, sender=sender), True, sender, epoch, seq)

    @rule(seq=st.integers(0, 5))
    def offer_without_epoch(self, seq):
        self._offer(NoEpoch(seq, self.tick), True, None, 0, seq)

    @rule(i=st.integers(0, len(_INVALID) - 1))      # by index: some of them cannot even be printed
    def offer_invalid(self, i):
        self._offer(_INVALID[i], False, None, None, None)

    @precondition(lambda self: self.model.session is not None)
    @rule(back=st.integers(0, 5))
    def replay_recent(self, back):
        """A replay of a recent sequence number of the current session, from the right sender."""
        epoch, seq = self.model.session[0], self.model.newest - back
        self._offer(Msg(seq, self.tick, epoch, sender=self.model.peer), True, self.model.peer, epoch, seq)

    @rule()
    def reset(self):
        self.rx.reset()
        self.model.reset()

    @invariant()
    def agrees_with_the_model(self):
        if not hasattr(self, "rx"):
            return
        c = self.rx.counters()
        assert c == {**self.model.c, "gaps": self.model.gaps()}, (c, self.model.c, self.model.gaps())
        assert self.rx.latest is self.model.latest
        assert self.rx.peer == self.model.peer
        assert self.rx.newest_seq == self.model.newest
        assert self.rx.epoch == (self.model.session[0] if self.model.session else None)
        assert self.rx.has_data == (self.model.session is not None)
        if self.model.latest is not None:
            assert self.rx.age(self.tick + 3) == self.tick + 3 - self.model.latest.sent_tick
        else:
            assert self.rx.age(self.tick) is None


ReceiverMachine.TestCase.settings = settings(max_examples=1000, stateful_step_count=20, deadline=None,
                                             database=None, suppress_health_check=[HealthCheck.too_slow])
test_receiver_state_machine = ReceiverMachine.TestCase


def test_the_model_can_tell_a_broken_receiver(monkeypatch):
    """The state machine fails when the receiver breaks a rule (so the oracle is not vacuous): here a receiver
    that remembers only its newest sequence number, so a late duplicate looks stale."""
    import link.receiver as R

    real_init = R.Receiver.__init__

    def forgetful(self, params=None):
        real_init(self, params)
        self._window_mask = 1
    monkeypatch.setattr(R.Receiver, "__init__", forgetful)
    case = ReceiverMachine.TestCase("runTest")
    case.settings = settings(max_examples=300, stateful_step_count=30, deadline=None, database=None,
                             phases=[Phase.generate])          # no shrinking: only that it fails matters
    with pytest.raises(AssertionError):
        case.runTest()
