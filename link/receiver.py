"""Receiving end of a link direction: newest-wins sample-and-hold with staleness, duplicate, gap, age,
sender and session (epoch) tracking.

Message interface
    A message is any object with integer **attributes** ``seq`` (sequence number, incremented by one per
    message by the sender), ``sent_tick`` (tick at which it was sent) and, optionally, ``epoch`` (an integer
    identifying the sender's session, new each time the sending process starts; treated as ``0`` when the
    attribute is absent) and, optionally, ``sender`` (an exact ``str``, the sender id; ``None`` when absent).
    Mappings are not looked into: a ``dict`` has no such attributes and is rejected.
    Integers are Python ``int`` or anything implementing ``__index__`` (e.g. numpy integers); ``bool``,
    floats, strings and ``None`` are not integers here. Any other object (a sender that is neither a ``str``
    nor ``None`` included), or one whose attribute access raises, is rejected and counted as ``invalid``; the
    receiver never raises on a message.

Sender rule, checked first: a receiver listens to **one** peer. With ``ReceiverParams.sender`` set, only
messages from that sender id are considered; otherwise the sender of the first message accepted (after
construction or :meth:`Receiver.reset`) is kept for the receiver's life, across the peer's restarts (a
restarted peer has a new epoch but the same sender id). A message from any other sender is rejected and
counted as ``wrong_sender``; it never starts a session, retires an epoch or moves the sequence. This keeps a
second, misconfigured sender on the same key from taking over; it is not authentication (a forger can claim
any id: only the signature that :func:`common.messages.decode` checks with a key rules that out).

Acceptance rule, for a valid message from the right sender with epoch ``e`` and sequence number ``s``:

1. No session yet (nothing accepted since construction or :meth:`Receiver.reset`): accept; ``e`` becomes the
   current epoch.
2. ``e`` differs from the current epoch: if ``e`` is one of the last ``retired_epochs_kept`` epochs this
   receiver has left behind, reject it (``stale_epoch``: a late message from a previous session of the
   peer, still in flight after the peer restarted). Otherwise it is a new session: accept, retire the
   current epoch, make ``e`` current and restart sequence tracking at ``s`` (no gap is counted across
   sessions; ``epoch_changes`` is incremented). Epochs need not be ordered, only new per start; with
   ``retired_epochs_kept = 0`` every message with a different epoch starts a new session. With
   ``epoch_rule = "increases"`` (for senders whose epochs grow, e.g. taken from a clock at start-up) an
   epoch lower than the current one is also rejected as ``stale_epoch``, which makes ``(epoch, seq)``
   strictly increasing over accepted messages (replay protection). Under ``"differs"`` a replayed frame of
   an earlier run of the peer (an epoch this receiver never saw) starts a new session and retires the live
   epoch, which locks the live peer out: senders with clock-based epochs are best received with
   ``"increases"``.
3. Same epoch, ``s`` greater than the newest accepted ``n``: accept; the ``s - n - 1`` skipped sequence
   numbers are added to ``gaps``.
4. Same epoch, ``s <= n``: drop. If ``s`` was already received (tracked for the last ``seq_window``
   sequence numbers) it is a ``duplicate``; otherwise it is ``stale`` (arrived after a newer message
   overtook it), and, when it fills a gap within the window, that gap is no longer counted in ``gaps``
   (sequence numbers below the first one accepted in the session were never counted as gaps). Beyond the
   window a dropped message always counts as ``stale``.

So ``gaps`` is the number of sequence numbers of the current and past sessions that have not been received
(lost, or still in flight beyond ``seq_window``). The accepted message is held until a newer one is accepted
(sample-and-hold on loss); :meth:`Receiver.age` gives its age in ticks, ``now_tick - sent_tick``, which
assumes the sender's ticks and ``now_tick`` share one timebase (lockstep simulation or synchronised clocks).
"""

from __future__ import annotations

import dataclasses
import operator
from typing import Any, Iterable

import numpy as np

from common.params import ConfigError, Params, param
from link import kernels as K

__all__ = ["Receiver", "ReceiverParams"]


@dataclasses.dataclass(frozen=True)
class ReceiverParams(Params):
    """Bookkeeping limits of a :class:`Receiver`."""

    seq_window: int = param(1024, unit="messages", min=1, max=65536,
                            help="how many recent sequence numbers are remembered to tell duplicates from "
                                 "late messages and to close gaps")
    retired_epochs_kept: int = param(8, unit="epochs", min=0, max=1024,
                                     help="previous epochs of the peer whose late messages are rejected")
    epoch_rule: str = param("differs", choices=("differs", "increases"),
                            help="which epoch starts a new session: any other one, or only a greater one")
    sender: str = param("", help="the only sender id accepted (1..64 visible ASCII characters); empty: the "
                                 "sender of the first message accepted is kept")

    def check(self) -> None:
        s = self.sender
        if s and not (len(s) <= 64 and s.isascii() and s.isprintable() and " " not in s):
            raise ConfigError(f"ReceiverParams.sender: must be empty or 1..64 visible ASCII characters "
                              f"without spaces, got {s!r}")


_NOT_INT = object()
_I64_MIN, _I64_MAX = -(1 << 63), (1 << 63) - 1
_SEQ_MAX = 1 << 61     # sequence numbers whose differences (gaps) int64 holds; beyond: object arrays


def _as_int(v: Any) -> Any:
    """``v`` as an int if it is an integer other than bool, else the sentinel ``_NOT_INT``."""
    if type(v) is int:
        return v
    if isinstance(v, bool):
        return _NOT_INT
    try:
        return operator.index(v)
    except Exception:
        return _NOT_INT


class Receiver:
    """Newest-wins receiver for one link direction (see the module docstring for the rules).

    Counters (messages unless noted): ``accepted``, ``stale``, ``duplicate``, ``invalid``, ``wrong_sender``,
    ``stale_epoch`` (late messages of a retired epoch), ``epoch_changes`` (sessions started after the first),
    and ``gaps`` (sequence numbers not received). Every offered message lands in exactly one of ``accepted``,
    ``stale``, ``duplicate``, ``invalid``, ``wrong_sender`` and ``stale_epoch``. :attr:`peer` is the sender
    id kept (``None`` before the first message unless ``ReceiverParams.sender`` is set).

    The rules are the compiled kernel :func:`link.kernels.rx_offer` over the state arrays ``state``, ``seen``
    and ``retired`` (layout in :mod:`link.kernels`); this class checks a message's types, compares its sender,
    and holds the accepted object. Integers beyond int64 (never on the wire) switch the state to object arrays
    and run the same kernel uncompiled, so Python's unbounded integers keep their exact meaning.
    """

    __slots__ = ("params", "state", "seen", "retired", "latest", "peer", "_offer", "_big")

    def __init__(self, params: ReceiverParams | None = None) -> None:
        self.params = ReceiverParams() if params is None else params
        if not isinstance(self.params, ReceiverParams):
            raise TypeError(f"Receiver: expected ReceiverParams, got {type(self.params).__name__}")
        self.reset()

    def reset(self) -> None:
        """Forget the held message, the session and all counters."""
        p = self.params
        self.state, self.seen, self.retired = K.rx_new(p.seq_window, p.retired_epochs_kept,
                                                       p.epoch_rule == "increases", bool(p.sender))
        self._offer = K.rx_offer
        self._big = False
        self.latest: Any = None
        self.peer: str | None = p.sender or None

    @classmethod
    def over(cls, params: ReceiverParams, state: np.ndarray, seen: np.ndarray, retired: np.ndarray) -> "Receiver":
        """A receiver whose state lives in the given int64 arrays (views into a caller's state, e.g. the
        node's, which offers messages to :func:`link.kernels.rx_offer` itself and holds no message objects:
        :attr:`latest` stays None there)."""
        rx = cls(params)
        state[:] = rx.state
        seen[:] = rx.seen
        retired[:] = rx.retired
        rx.state, rx.seen, rx.retired = state, seen, retired
        return rx

    def _to_object(self) -> None:
        """From now until :meth:`reset`: state in object arrays, the kernel run uncompiled (exact big ints)."""
        self.state = np.array([int(v) for v in self.state], dtype=object)
        self.seen = np.array([int(v) for v in self.seen], dtype=object)
        self.retired = np.array([int(v) for v in self.retired], dtype=object)
        self._offer = getattr(K.rx_offer, "py_func", K.rx_offer)
        self._big = True

    @property
    def _window_mask(self) -> int:
        """The remembered window as a bit mask (``2**len(seen) - 1``); setting it resizes the ring (tests)."""
        return (1 << len(self.seen)) - 1

    @_window_mask.setter
    def _window_mask(self, mask: int) -> None:
        n = max(1, int(mask).bit_length())
        self.seen = np.array([i + 1 for i in range(n)], dtype=self.seen.dtype)

    # ---- input -------------------------------------------------------------------------------------------

    def offer(self, msg: Any) -> bool:
        """Consider one message; return True if it was accepted (it is now :attr:`latest`). Never raises."""
        try:
            seq = _as_int(msg.seq)
            sent = _as_int(msg.sent_tick)
            epoch = _as_int(getattr(msg, "epoch", 0))
            sender = getattr(msg, "sender", None)
        except Exception:
            self.state[K.RX_INVALID] += 1
            return False
        if (seq is _NOT_INT or sent is _NOT_INT or epoch is _NOT_INT
                or (sender is not None and type(sender) is not str)):
            self.state[K.RX_INVALID] += 1
            return False
        if not self._big and not (-_SEQ_MAX <= seq <= _SEQ_MAX and _I64_MIN <= sent <= _I64_MAX
                                  and _I64_MIN <= epoch <= _I64_MAX):
            self._to_object()
        first = self.state[K.RX_HAS] == 0
        if not self._offer(self.state, self.seen, self.retired, epoch, seq, sent, sender == self.peer):
            return False
        self.latest = msg
        if first:
            self.peer = sender
        return True

    def receive(self, messages: Iterable[Any] | None) -> Any:
        """Offer each message of ``messages`` (e.g. one tick's output of the link) in order and return the
        held message afterwards (``None`` if nothing was ever accepted). ``None`` or an empty list holds the
        last value. A non-iterable argument is counted as one ``invalid`` message. Never raises."""
        if messages is None:
            return self.latest
        try:
            for m in messages:
                self.offer(m)
        except Exception:
            self.state[K.RX_INVALID] += 1
        return self.latest

    # ---- output ------------------------------------------------------------------------------------------

    @property
    def has_data(self) -> bool:
        """True once a message has been accepted."""
        return bool(self.state[K.RX_HAS])

    @property
    def epoch(self) -> int | None:
        """The current session's epoch (``None`` before the first message)."""
        return int(self.state[K.RX_EPOCH]) if self.state[K.RX_HAS] else None

    @property
    def newest_seq(self) -> int | None:
        """The newest accepted sequence number (``None`` before the first message)."""
        return int(self.state[K.RX_NEWEST]) if self.state[K.RX_HAS] else None

    @property
    def latest_sent_tick(self) -> int | None:
        """``sent_tick`` of the held message (``None`` before the first message)."""
        return int(self.state[K.RX_SENT]) if self.state[K.RX_HAS] else None

    def age(self, now_tick: int) -> int | None:
        """Age of the held data in ticks, ``now_tick - sent_tick`` of the accepted message (``None`` before
        the first). Through a link with a delay of ``d`` ticks the freshest possible age is ``d + 1``."""
        sent = self.latest_sent_tick
        if sent is None:
            return None
        return now_tick - sent

    def counters(self) -> dict[str, int]:
        """The counters as a dict."""
        s = self.state
        return {name: int(s[i]) for name, i in K.RX_COUNTERS}


def _counter(name: str, slot: int) -> property:
    return property(lambda self: int(self.state[slot]), doc=f"counter: {name}")


for _name, _slot in K.RX_COUNTERS:
    setattr(Receiver, _name, _counter(_name, _slot))
del _name, _slot
