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
from collections import deque
from typing import Any, Iterable

from common.params import ConfigError, Params, param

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
    """

    __slots__ = ("params", "_increasing", "_window_mask", "_seen", "_floor", "latest", "epoch", "newest_seq",
                 "latest_sent_tick", "peer", "_retired", "accepted", "stale", "duplicate", "invalid",
                 "wrong_sender", "stale_epoch", "epoch_changes", "gaps")

    def __init__(self, params: ReceiverParams | None = None) -> None:
        self.params = ReceiverParams() if params is None else params
        if not isinstance(self.params, ReceiverParams):
            raise TypeError(f"Receiver: expected ReceiverParams, got {type(self.params).__name__}")
        self._window_mask = (1 << self.params.seq_window) - 1
        self._increasing = self.params.epoch_rule == "increases"
        self.reset()

    def reset(self) -> None:
        """Forget the held message, the session and all counters."""
        self.latest: Any = None
        self.epoch: int | None = None
        self.newest_seq: int | None = None
        self.latest_sent_tick: int | None = None
        self.peer: str | None = self.params.sender or None
        self._seen = 0  # bit i set: sequence number newest_seq - i received
        self._floor = 0  # first sequence number of the current session (nothing below it is a gap)
        self._retired: deque[int] = deque(maxlen=self.params.retired_epochs_kept)
        self.accepted = self.stale = self.duplicate = self.invalid = self.wrong_sender = 0
        self.stale_epoch = self.epoch_changes = self.gaps = 0

    # ---- input -------------------------------------------------------------------------------------------

    def offer(self, msg: Any) -> bool:
        """Consider one message; return True if it was accepted (it is now :attr:`latest`). Never raises."""
        try:
            seq = _as_int(msg.seq)
            sent = _as_int(msg.sent_tick)
            epoch = _as_int(getattr(msg, "epoch", 0))
            sender = getattr(msg, "sender", None)
        except Exception:
            self.invalid += 1
            return False
        if (seq is _NOT_INT or sent is _NOT_INT or epoch is _NOT_INT
                or (sender is not None and type(sender) is not str)):
            self.invalid += 1
            return False
        newest = self.newest_seq
        if sender != self.peer and (newest is not None or self.params.sender):
            self.wrong_sender += 1
            return False
        if newest is None:
            self.peer = sender
            self.epoch = epoch
            self._floor = seq
            return self._take(msg, seq, sent, 1)
        if epoch != self.epoch:
            if epoch in self._retired or (self._increasing and epoch < self.epoch):
                self.stale_epoch += 1
                return False
            self._retired.append(self.epoch)  # type: ignore[arg-type]
            self.epoch = epoch
            self.epoch_changes += 1
            self._floor = seq
            return self._take(msg, seq, sent, 1)
        if seq > newest:
            shift = seq - newest
            self.gaps += shift - 1
            if shift >= self.params.seq_window:
                seen = 1
            else:
                seen = ((self._seen << shift) | 1) & self._window_mask
            return self._take(msg, seq, sent, seen)
        back = newest - seq
        if back < self.params.seq_window:
            bit = 1 << back
            if self._seen & bit:
                self.duplicate += 1
                return False
            self._seen |= bit
            if seq >= self._floor:
                self.gaps -= 1
        self.stale += 1
        return False

    def _take(self, msg: Any, seq: int, sent: int, seen: int) -> bool:
        self.latest = msg
        self.newest_seq = seq
        self.latest_sent_tick = sent
        self._seen = seen
        self.accepted += 1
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
            self.invalid += 1
        return self.latest

    # ---- output ------------------------------------------------------------------------------------------

    @property
    def has_data(self) -> bool:
        """True once a message has been accepted."""
        return self.newest_seq is not None

    def age(self, now_tick: int) -> int | None:
        """Age of the held data in ticks, ``now_tick - sent_tick`` of the accepted message (``None`` before
        the first). Through a link with a delay of ``d`` ticks the freshest possible age is ``d + 1``."""
        sent = self.latest_sent_tick
        if sent is None:
            return None
        return now_tick - sent

    def counters(self) -> dict[str, int]:
        """The counters as a dict."""
        return {"accepted": self.accepted, "stale": self.stale, "duplicate": self.duplicate,
                "invalid": self.invalid, "wrong_sender": self.wrong_sender, "stale_epoch": self.stale_epoch,
                "epoch_changes": self.epoch_changes, "gaps": self.gaps}
