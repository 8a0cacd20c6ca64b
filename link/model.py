"""Emulated one-way communication link: a pure, seeded, tick-based impairment model.

One instance models one direction (master -> slave or slave -> master); the two directions of a
bilateral channel are two independent instances with their own parameters, state and seed.

Time is counted in integer *ticks* of the loop that steps the link (period ``dt_s``, seconds).

Timing convention
    A message handed to :func:`step` at tick ``k`` is released (made available to the peer) by the
    call for tick ``k + 1 + d`` where ``d`` is its delay in whole ticks. A delay of 0 ms therefore
    still means one tick of latency, as in a real sampled loop where a value computed in cycle ``k``
    is read by the peer in cycle ``k + 1``. A message is never released by the call that sent it.

Impairments, applied per message in this order (see :func:`step`):

1. **Outages** (``outages``): a tuple of ``(start_s, duration_s)`` windows, in seconds since tick 0.
   Each window is converted to the half-open tick range ``[round(start_s / dt_s),
   round((start_s + duration_s) / dt_s))``; everything *sent* at a tick in a window is dropped
   (counted as ``dropped_outage``). Messages already in flight when a window opens are still delivered.
   Outage drops consume no random numbers and do not advance the Gilbert-Elliott chain.
2. **Gilbert-Elliott burst loss**: a two-state (good/bad) Markov chain stepped once per message sent
   (outside outages). Message ``n`` is lost with probability ``ge_loss_good_prob`` or
   ``ge_loss_bad_prob`` according to the chain's state at ``n``; the chain then moves good -> bad with
   probability ``ge_good_to_bad_prob`` and bad -> good with ``ge_bad_to_good_prob``. The initial state
   is drawn from the stationary distribution. The chain is inactive (costs nothing) unless
   ``ge_good_to_bad_prob > 0`` or ``ge_loss_good_prob > 0``; switching it off at run time returns it to
   the good state, and switching it on at run time starts it from its current (good) state.
   :meth:`LinkParams.gilbert_elliott` builds the parameters from a mean loss rate and mean burst length.
3. **Bernoulli loss** (``loss_prob``): each surviving message is lost independently. Both losses count
   as ``dropped_loss``; combined, a message is lost if either mechanism loses it.
4. **Delay and jitter**: constant one-way delay ``delay_ms`` converted to whole ticks (nearest tick,
   exact halves round up; see :func:`ms_to_ticks`), plus, if ``jitter_ms > 0``, a random extra delay per
   message: ``uniform`` on ``[0, jitter_ms]`` or ``exponential`` with mean ``jitter_ms``, each draw
   converted to whole ticks the same way. With ``reorder=False`` a message never overtakes an earlier one:
   its release tick is ``max(own release tick, previous message's release tick)``. With ``reorder=True``
   every message keeps its own release tick, so later messages may overtake earlier ones; messages with
   equal release ticks are released in send order.
5. **Duplication** (``duplicate_prob``): a message that survived loss is, with this probability, scheduled
   a second time (counted as ``duplicated``); the copy draws its own jitter and obeys the same ordering rule
   (without reordering it is released at or after the original, never before).

Fault timeline (``faults``): a tuple of :class:`LinkFault` windows ``[at_s, at_s + duration_s)`` (converted
to ticks like outages) during which the parameters in force differ from the base ones. Kinds:

* ``outage``: everything sent in the window is dropped, exactly as an ``outages`` window;
* ``burst_loss``: a Gilbert-Elliott chain with mean loss ``loss_prob`` (<= 0.5) and mean burst length
  ``burst_len`` messages (:meth:`LinkParams.gilbert_elliott`) replaces the base chain; at the window's start
  the chain's state is drawn from its stationary distribution, and it returns to the base chain (good state,
  if the base has none) at the end;
* ``jitter``: ``jitter_ms`` is added to the base jitter (the base distribution), and ``reorder`` (default
  True: jittered messages may overtake) replaces the base ordering rule;
* ``duplicate``: the duplication probability is the larger of the base's and the fault's ``duplicate_prob``;
* ``delay``: ``delay_ms`` (<= 1000 ms) is added to the base delay. When the window ends, messages in flight
  keep their release ticks; without reordering the ones sent after the end queue behind them (a FIFO
  link's delay drops only once the queue has drained; the receiver then takes the newest).

Overlapping windows combine (delays and jitters add, the last burst-loss window listed wins). The parameters in
force change only at window edges, for messages sent from that tick on, as with :func:`set_params`; messages in
flight keep their schedule. :meth:`LinkParams.at_tick` gives the parameters in force at a tick. The timeline
costs one integer comparison per step.

Run-time changes: the step function takes the parameters on every call, so new parameters apply from the
next message sent; :func:`set_params` (or :meth:`Link.set_params`) does the same explicitly. Messages
already in flight keep the release tick they were scheduled with; with ``reorder=False`` messages sent
after a delay decrease still queue behind them.

Compiled (issue 10): the step is :func:`link.kernels.lk_step` (ingest, then release) over the state arrays of
:class:`LinkState`; this module keeps the parameters, their conversion to ticks, the fault timeline's edges
(adopted in Python, once per edge) and, for opaque messages, a dict from each scheduled copy's order to its
message. In-flight messages sit in one binary heap ordered by (release tick, order): without reordering the
rows are pushed in that order already, so it releases exactly what the FIFO deque of the Python model did.
Random numbers are CPython's ``random.Random(seed)`` stream, reproduced bit for bit by
:func:`link.kernels.mt_random` (MT19937 seeded from ``random.Random(seed).getstate()``), drawn in a fixed
order (see :func:`_step`), so a run is exactly reproducible for a seed and a sequence of inputs and equal to
the Python model's; the draws do not depend on ``reorder``. A node (:mod:`link.node`) calls the kernels on
its own state, with decoded frames as the queue's payload rows, and no Python per message.
"""

from __future__ import annotations

import dataclasses
import math
import random
from bisect import bisect_right
from typing import Any, Sequence

import numpy as np

from common.params import ConfigError, Params, param
from link import kernels as K

__all__ = [
    "FAULT_KINDS",
    "JITTER_DISTS",
    "Link",
    "LinkFault",
    "LinkParams",
    "LinkState",
    "init_state",
    "ms_to_ticks",
    "s_to_ticks",
    "set_params",
    "step",
]

JITTER_DISTS = ("uniform", "exponential")

_TICK_EPS = 1e-9  # tolerance (in ticks) so that e.g. 0.15 ms / 0.1 ms counts as the half it is meant to be


def s_to_ticks(seconds: float, dt_s: float) -> int:
    """Convert a duration in seconds to whole ticks of period ``dt_s``: nearest tick, exact halves round up."""
    return int(math.floor(seconds / dt_s + 0.5 + _TICK_EPS))


def ms_to_ticks(ms: float, dt_s: float) -> int:
    """Convert a duration in milliseconds to whole ticks of period ``dt_s`` seconds (see :func:`s_to_ticks`)."""
    return int(math.floor(ms / (dt_s * 1e3) + 0.5 + _TICK_EPS))


FAULT_KINDS = ("outage", "burst_loss", "jitter", "duplicate", "delay")

#: the parameter each link fault kind needs (> 0) and the ones it may set; every other one keeps its default
_FAULT_NEEDS = {"outage": (), "burst_loss": ("loss_prob",), "jitter": ("jitter_ms",),
                "duplicate": ("duplicate_prob",), "delay": ("delay_ms",)}
_FAULT_MAY = {"outage": (), "burst_loss": ("loss_prob", "burst_len"), "jitter": ("jitter_ms", "reorder"),
              "duplicate": ("duplicate_prob",), "delay": ("delay_ms",)}
_FAULT_PARAMS = ("loss_prob", "burst_len", "jitter_ms", "reorder", "duplicate_prob", "delay_ms")

_NEVER = 1 << 62  # "no further fault edge" (a tick no run reaches)


@dataclasses.dataclass(frozen=True)
class LinkFault(Params):
    """One scripted impairment of one link direction during ``[at_s, at_s + duration_s)`` (module docstring,
    "Fault timeline"). Only the parameters of its kind may be given; the others must keep their defaults."""

    kind: str = param("outage", choices=FAULT_KINDS, help="what goes wrong (see the link model's docstring)")
    at_s: float = param(0.0, unit="s", min=0.0, max=1e6, help="start of the fault, s since tick 0")
    duration_s: float = param(1.0, unit="s", min=0.0, min_exclusive=True, max=1e6, help="how long it lasts")
    loss_prob: float = param(0.0, min=0.0, max=0.5, help="burst_loss: mean loss rate of the Gilbert-Elliott chain")
    burst_len: float = param(10.0, unit="messages", min=1.0, max=1e6,
                             help="burst_loss: mean length of a loss burst")
    jitter_ms: float = param(0.0, unit="ms", min=0.0, max=1000.0, help="jitter: extra random delay per message")
    reorder: bool = param(True, help="jitter: let jittered messages overtake earlier ones")
    duplicate_prob: float = param(0.0, min=0.0, max=1.0, help="duplicate: probability a message arrives twice")
    delay_ms: float = param(0.0, unit="ms", min=0.0, max=1000.0, help="delay: extra one-way delay")

    def check(self) -> None:
        if self.kind not in _FAULT_NEEDS:
            return                      # a subclass's own kinds (e.g. process faults) check themselves
        name = type(self).__name__
        for key in _FAULT_NEEDS[self.kind]:
            if not getattr(self, key) > 0:
                raise ConfigError(f"{name}.{key}: kind {self.kind!r} needs {key} > 0, got {getattr(self, key)!r}")
        self._only_own(_FAULT_MAY[self.kind])
        # burst_loss: loss_prob <= 0.5 and burst_len >= 1 make the good -> bad probability
        # burst_len^-1 loss_prob / (1 - loss_prob) <= 1, so every such pair is reachable

    def _only_own(self, allowed: tuple[str, ...]) -> None:
        """ConfigError naming the first parameter set away from its default that this kind does not use."""
        defaults = {f.name: f.default for f in dataclasses.fields(LinkFault)}
        for key in _FAULT_PARAMS:
            if key not in allowed and getattr(self, key) != defaults[key]:
                raise ConfigError(f"{type(self).__name__}.{key}: not used by kind {self.kind!r} "
                                  f"(it uses {', '.join(allowed) or 'no parameters'}); remove it")

    def ticks(self, dt_s: float) -> tuple[int, int]:
        """The fault's half-open tick range ``[first, end)`` for tick period ``dt_s``."""
        return s_to_ticks(self.at_s, dt_s), s_to_ticks(self.at_s + self.duration_s, dt_s)


@dataclasses.dataclass(frozen=True)
class LinkParams(Params):
    """Impairments of one direction of the emulated link (see the module docstring for the semantics)."""

    dt_s: float = param(1e-4, unit="s", min=0.0, min_exclusive=True, max=1.0,
                        help="tick period of the loop that steps the link")
    delay_ms: float = param(0.0, unit="ms", min=0.0, max=60_000.0,
                            help="constant one-way delay, rounded to whole ticks (0 ms = released next tick)")
    jitter_ms: float = param(0.0, unit="ms", min=0.0, max=60_000.0,
                             help="extra random delay per message: maximum (uniform) or mean (exponential)")
    jitter_dist: str = param("uniform", choices=JITTER_DISTS, help="distribution of the jitter")
    reorder: bool = param(False, help="let jittered messages overtake earlier ones")
    loss_prob: float = param(0.0, min=0.0, max=1.0, help="independent (Bernoulli) loss probability per message")
    ge_good_to_bad_prob: float = param(0.0, min=0.0, max=1.0,
                                       help="Gilbert-Elliott: probability per message of moving good -> bad")
    ge_bad_to_good_prob: float = param(1.0, min=0.0, max=1.0,
                                       help="Gilbert-Elliott: probability per message of moving bad -> good")
    ge_loss_good_prob: float = param(0.0, min=0.0, max=1.0, help="Gilbert-Elliott: loss probability in the good state")
    ge_loss_bad_prob: float = param(1.0, min=0.0, max=1.0, help="Gilbert-Elliott: loss probability in the bad state")
    duplicate_prob: float = param(0.0, min=0.0, max=1.0, help="probability that a message is delivered twice")
    outages: tuple[tuple[float, float], ...] = param(
        (), unit="s", help="(start_s, duration_s) windows during which everything sent is dropped")
    faults: tuple[LinkFault, ...] = param((), help="scripted fault windows (outage, burst_loss, jitter, "
                                                       "duplicate, delay) applied on top of these parameters")

    def check(self) -> None:
        windows = []
        for i, w in enumerate(self.outages):
            where = f"{type(self).__name__}.outages[{i}]"
            if isinstance(w, (str, bytes)) or not isinstance(w, Sequence) or len(w) != 2:
                raise ConfigError(f"{where}: expected a pair (start_s, duration_s), got {w!r}")
            pair = []
            for name, v in zip(("start_s", "duration_s"), w):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ConfigError(f"{where}.{name}: expected a number, got {v!r}")
                v = float(v)
                if not math.isfinite(v):
                    raise ConfigError(f"{where}.{name}: must be finite, got {v!r}")
                if v < 0.0:
                    raise ConfigError(f"{where}.{name}: must be >= 0 s, got {v!r}")
                pair.append(v)
            windows.append((pair[0], pair[1]))
        object.__setattr__(self, "outages", tuple(windows))

    # ---- derived quantities (in ticks) -------------------------------------------------------------------

    @property
    def delay_ticks(self) -> int:
        """Constant one-way delay in whole ticks: ``delay_ms`` rounded to the nearest tick (halves up)."""
        return ms_to_ticks(self.delay_ms, self.dt_s)

    @property
    def jitter_ticks(self) -> float:
        """Jitter scale in (fractional) ticks: the uniform maximum or the exponential mean."""
        return self.jitter_ms / (self.dt_s * 1e3)

    @property
    def outage_ticks(self) -> tuple[tuple[int, int], ...]:
        """Outage windows as sorted, merged, non-empty half-open tick ranges ``(first_tick, end_tick)``."""
        spans = sorted([(s_to_ticks(s, self.dt_s), s_to_ticks(s + d, self.dt_s)) for s, d in self.outages]
                       + [f.ticks(self.dt_s) for f in self.faults if f.kind == "outage"])
        merged: list[list[int]] = []
        for a, b in spans:
            if b <= a:
                continue
            if merged and a <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        return tuple((a, b) for a, b in merged)

    @property
    def ge_configured(self) -> bool:
        """True if the Gilbert-Elliott chain is active: it can leave the good state or lose messages in it."""
        return self.ge_good_to_bad_prob > 0.0 or self.ge_loss_good_prob > 0.0

    @property
    def fault_edges(self) -> tuple[int, ...]:
        """Sorted ticks at which the set of active non-outage faults can change (window starts and ends)."""
        edges = set()
        for f in self.faults:
            if f.kind != "outage":
                a, b = f.ticks(self.dt_s)
                if b > a:
                    edges.update((a, b))
        return tuple(sorted(edges))

    def at_tick(self, tick: int) -> "LinkParams":
        """The parameters in force for messages sent at ``tick``: the base ones with the non-outage faults
        active at ``tick`` applied (module docstring, "Fault timeline"); ``faults`` and ``outages`` carried
        unchanged (outages are applied per message by the step). Returns ``self`` when no such fault is active."""
        active = [f for f in self.faults if f.kind != "outage" and f.ticks(self.dt_s)[0] <= tick < f.ticks(self.dt_s)[1]]
        if not active:
            return self
        ch: dict[str, Any] = {}
        delay, jitter = self.delay_ms, self.jitter_ms
        dup = self.duplicate_prob
        for f in active:
            if f.kind == "delay":
                delay += f.delay_ms
            elif f.kind == "jitter":
                jitter += f.jitter_ms
                ch["reorder"] = f.reorder
            elif f.kind == "duplicate":
                dup = max(dup, f.duplicate_prob)
            elif f.kind == "burst_loss":
                r = 1.0 / f.burst_len
                ch.update(ge_good_to_bad_prob=r * f.loss_prob / (1.0 - f.loss_prob), ge_bad_to_good_prob=r,
                          ge_loss_good_prob=0.0, ge_loss_bad_prob=1.0)
        ch.update(delay_ms=min(delay, 60_000.0), jitter_ms=min(jitter, 60_000.0), duplicate_prob=dup)
        return dataclasses.replace(self, **ch)

    @classmethod
    def gilbert_elliott(cls, mean_loss_prob: float, mean_burst_len: float, **others: Any) -> "LinkParams":
        """Parameters of a simple Gilbert channel with a target mean loss rate and mean burst length.

        Uses the classic Gilbert special case: nothing is lost in the good state, everything in the bad
        state (``ge_loss_good_prob = 0``, ``ge_loss_bad_prob = 1``), so a loss burst is a stay in the bad
        state. With ``r = ge_bad_to_good_prob`` and ``p = ge_good_to_bad_prob`` the mean burst length is
        ``1 / r`` messages and the stationary loss rate is ``p / (p + r)``; hence ``r = 1 / mean_burst_len``
        and ``p = r * mean_loss_prob / (1 - mean_loss_prob)``. Requires ``0 <= mean_loss_prob < 1``,
        ``mean_burst_len >= 1`` and a resulting ``p <= 1``. Other fields are passed through ``others``.
        """
        for name, v in (("mean_loss_prob", mean_loss_prob), ("mean_burst_len", mean_burst_len)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{cls.__name__}.gilbert_elliott: {name} must be a finite number, got {v!r}")
        if not 0.0 <= mean_loss_prob < 1.0:
            raise ConfigError(f"{cls.__name__}.gilbert_elliott: mean_loss_prob must be in [0, 1), "
                              f"got {mean_loss_prob!r}")
        if mean_burst_len < 1.0:
            raise ConfigError(f"{cls.__name__}.gilbert_elliott: mean_burst_len must be >= 1 message, "
                              f"got {mean_burst_len!r}")
        r = 1.0 / mean_burst_len
        p = r * mean_loss_prob / (1.0 - mean_loss_prob)
        if p > 1.0:
            raise ConfigError(f"{cls.__name__}.gilbert_elliott: mean_loss_prob={mean_loss_prob!r} is not reachable "
                              f"with mean_burst_len={mean_burst_len!r} (needs mean_burst_len >= "
                              f"mean_loss_prob / (1 - mean_loss_prob))")
        for key in ("ge_good_to_bad_prob", "ge_bad_to_good_prob", "ge_loss_good_prob", "ge_loss_bad_prob"):
            if key in others:
                raise ConfigError(f"{cls.__name__}.gilbert_elliott: {key} is set by the constructor")
        return cls(ge_good_to_bad_prob=p, ge_bad_to_good_prob=r, ge_loss_good_prob=0.0, ge_loss_bad_prob=1.0,
                   **others)


class LinkState:
    """Mutable state of one link direction, owned by the caller: the in-flight queue, the seeded RNG,
    the Gilbert-Elliott chain state and the counters, in the arrays the compiled kernels of
    :mod:`link.kernels` work on (``ls``: int64[LK_LEN], counters, caches in ticks and the Mersenne Twister
    state; ``lf``: float64[LF_LEN], the probabilities and jitter scale in force; ``ow``: the outage windows in
    ticks, flat: first0, end0, first1, ...; ``hi``/``hf``: the in-flight queue, a binary heap of rows (release tick, order, payload), grown when
    full). The random numbers are CPython's ``random.Random(seed).random()`` stream, drawn by
    :func:`link.kernels.mt_random` bit for bit, in :func:`_ingest`'s order.

    Counters (messages): ``sent`` handed to the link, ``dropped_loss`` lost (Bernoulli or Gilbert-Elliott),
    ``dropped_outage`` dropped in an outage window, ``duplicated`` extra copies scheduled, ``delivered``
    released to the receiver (copies included). After the queue drains,
    ``delivered == sent - dropped_loss - dropped_outage + duplicated``.

    ``order`` counts the copies ever scheduled; ``sent`` and ``delivered`` are derived from it. ``params`` is
    the base parameters the state was configured with; ``effective`` the parameters in force now (``params``
    with the active faults applied). The messages themselves (opaque objects) wait in ``store`` by order;
    a caller with fixed-size payloads (the node) keeps them in the queue's payload columns instead
    (``n_int``/``n_float`` columns, ``store`` unused).
    """

    __slots__ = ("params", "effective", "ls", "lf", "ow", "hi", "hf", "sch", "out_i", "out_f", "store",
                 "_edges", "_in_i", "_in_f")

    def __init__(self, n_int: int = 0, n_float: int = 0, capacity: int = 64, ls=None, lf=None) -> None:
        self.ls = np.zeros(K.LK_LEN, np.int64) if ls is None else ls
        self.lf = np.zeros(K.LF_LEN) if lf is None else lf
        self.ow = np.zeros(2, np.int64)
        self.hi = np.zeros((capacity, K.H_PAY + n_int), np.int64)
        self.hf = np.zeros((capacity, n_float))
        self.sch = np.zeros((capacity, 2), np.int64)
        self.out_i = np.zeros((capacity, K.H_PAY + n_int), np.int64)
        self.out_f = np.zeros((capacity, n_float))
        self._in_i = np.zeros((capacity, n_int), np.int64)
        self._in_f = np.zeros((capacity, n_float))
        self.store: dict[int, Any] = {}
        self.params = None  # type: ignore[assignment]
        self.effective = None  # type: ignore[assignment]

    def grow(self, need: int) -> None:
        """Room for at least ``need`` queued messages (and as many inputs and outputs at a time)."""
        cap = self.hi.shape[0]
        while cap < need:
            cap *= 2
        n = int(self.ls[K.LK_N])
        for name in ("hi", "hf", "out_i", "out_f", "sch", "_in_i", "_in_f"):
            old = getattr(self, name)
            new = np.zeros((cap, old.shape[1]), old.dtype)
            new[:n] = old[:n] if name in ("hi", "hf") else 0
            setattr(self, name, new)

    @property
    def order(self) -> int:
        return int(self.ls[K.LK_ORDER])

    @property
    def dropped_loss(self) -> int:
        return int(self.ls[K.LK_DLOSS])

    @property
    def dropped_outage(self) -> int:
        return int(self.ls[K.LK_DOUT])

    @property
    def duplicated(self) -> int:
        return int(self.ls[K.LK_DUPD])

    @property
    def ge_bad(self) -> bool:
        return bool(self.ls[K.LK_GEBAD])

    @property
    def fifo(self) -> bool:
        return bool(self.ls[K.LK_FIFO])

    @property
    def in_flight(self) -> int:
        """Number of messages scheduled but not yet released."""
        return int(self.ls[K.LK_N])

    @property
    def sent(self) -> int:
        """Messages handed to the link (derived: every one was scheduled, or dropped, or is a copy)."""
        return self.order - self.duplicated + self.dropped_loss + self.dropped_outage

    @property
    def delivered(self) -> int:
        """Messages released to the receiver, copies included (derived: scheduled minus in flight)."""
        return self.order - self.in_flight

    def random(self) -> float:
        """The next number of the state's random stream (CPython's ``random.random()`` for the seed)."""
        return K.mt_random(self.ls[K.LK_MT:])

    def counters(self) -> dict[str, int]:
        """The counters as a dict (plus ``in_flight``)."""
        return {"sent": self.sent, "dropped_loss": self.dropped_loss, "dropped_outage": self.dropped_outage,
                "duplicated": self.duplicated, "delivered": self.delivered, "in_flight": self.in_flight}


def seed_state(ls: np.ndarray, seed: int) -> None:
    """Put CPython's ``random.Random(seed)`` Mersenne Twister state into ``ls``'s random-number slots."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"link seed: expected an integer, got {seed!r}")
    ls[K.LK_MT:K.LK_MT + K.MT_LEN] = random.Random(seed).getstate()[1]


def init_state(params: LinkParams, seed: int = 0, n_int: int = 0, n_float: int = 0, ls=None, lf=None) -> LinkState:
    """A fresh state for ``params`` with an RNG seeded by ``seed`` (an int): empty queue, zero counters,
    Gilbert-Elliott chain drawn from its stationary distribution (if the chain is configured). ``n_int`` /
    ``n_float``: payload columns of the queue (0: opaque messages kept in ``store``); ``ls``: an int64 array
    of ``LK_LEN`` (``lf``: float64 of ``LF_LEN``) to hold the state in (views into a caller's state, e.g. the
    node's)."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"link seed: expected an integer, got {seed!r}")
    s = LinkState(n_int, n_float, ls=ls, lf=lf)
    s.ls[:] = 0
    s.lf[:] = 0.0
    seed_state(s.ls, seed)
    s.ls[K.LK_LAST] = -1
    s.ls[K.LK_FIFO] = 1
    _configure(s, params)
    if params.ge_configured:
        total = params.ge_good_to_bad_prob + params.ge_bad_to_good_prob
        pi_bad = params.ge_good_to_bad_prob / total if total > 0.0 else 0.0
        s.ls[K.LK_GEBAD] = s.random() < pi_bad
    return s


def _configure(s: LinkState, p: LinkParams) -> None:
    """Adopt ``p`` for messages sent from now on; in-flight messages keep their release ticks. Its fault
    timeline is applied from the next step on (the first step re-evaluates which faults are active)."""
    if not isinstance(p, LinkParams):
        raise ConfigError(f"link parameters: expected LinkParams, got {type(p).__name__}")
    s.params = p
    spans = p.outage_ticks
    s.ow = np.array([t for span in spans for t in span] or [0, 0], np.int64)
    s.ls[K.LK_NOUT] = len(spans)
    s._edges = p.fault_edges
    s.ls[K.LK_FNEXT] = s._edges[0] if s._edges else _NEVER
    _apply(s, p)


def _advance_faults(s: LinkState, tick: int) -> None:
    """At or past a fault edge: adopt the parameters in force at ``tick`` and find the next edge."""
    edges = s._edges
    i = bisect_right(edges, tick)
    s.ls[K.LK_FNEXT] = edges[i] if i < len(edges) else _NEVER
    eff = s.params.at_tick(tick)
    old = s.effective
    if eff == old:
        return
    ge_old = (old.ge_good_to_bad_prob, old.ge_bad_to_good_prob, old.ge_loss_good_prob, old.ge_loss_bad_prob)
    _apply(s, eff)
    ge_new = (eff.ge_good_to_bad_prob, eff.ge_bad_to_good_prob, eff.ge_loss_good_prob, eff.ge_loss_bad_prob)
    if ge_new != ge_old and eff.ge_configured:
        # a burst-loss window opens (or changes): start its chain from its stationary distribution
        total = eff.ge_good_to_bad_prob + eff.ge_bad_to_good_prob
        s.ls[K.LK_GEBAD] = s.random() < (eff.ge_good_to_bad_prob / total if total > 0.0 else 0.0)


def _apply(s: LinkState, p: LinkParams) -> None:
    """Fill the state's caches from the parameters in force ``p`` (outage windows are the base's). The queue
    is one heap ordered by (release tick, order) whichever the ordering rule: without reordering its rows are
    already in that order, so it releases exactly as a FIFO would."""
    s.effective = p
    ls, lf = s.ls, s.lf
    ls[K.LK_DELAY] = p.delay_ticks
    lf[K.LF_JIT] = p.jitter_ticks
    ls[K.LK_JITEXP] = p.jitter_dist == "exponential"
    lf[K.LF_LOSS] = p.loss_prob
    ge_on = p.ge_configured
    ls[K.LK_GEON] = ge_on
    if not ge_on:
        ls[K.LK_GEBAD] = 0  # an unconfigured chain rests in the good state
    lf[K.LF_PGB] = p.ge_good_to_bad_prob
    lf[K.LF_PBG] = p.ge_bad_to_good_prob
    lf[K.LF_LG] = p.ge_loss_good_prob
    lf[K.LF_LB] = p.ge_loss_bad_prob
    lf[K.LF_DUP] = p.duplicate_prob
    ls[K.LK_PLAIN] = not (p.jitter_ticks > 0.0 or p.loss_prob > 0.0 or ge_on or p.duplicate_prob > 0.0)
    ls[K.LK_FIFO] = not p.reorder


def set_params(target: "LinkState | Link", new_params: LinkParams) -> "LinkState | Link":
    """Change the impairments of a running link (a :class:`LinkState` or a :class:`Link`) in place and
    return it. In-flight messages keep their scheduled release ticks; the new parameters apply to messages
    sent from the next :func:`step` on. For a bare state, pass the same ``new_params`` to later steps."""
    if isinstance(target, Link):
        _configure(target.state, new_params)
        target.params = new_params
    elif isinstance(target, LinkState):
        _configure(target, new_params)
    else:
        raise TypeError(f"set_params: expected a LinkState or Link, got {type(target).__name__}")
    return target


_NO_MESSAGES: tuple = ()


def _step(s: LinkState, messages_in: Sequence[Any], tick: int) -> list:
    """Send the opaque ``messages_in`` at ``tick`` through the kernel and return those released at ``tick``.

    Random numbers are drawn per message in a fixed order (:func:`link.kernels.lk_ingest`): Gilbert-Elliott
    loss then transition (if the chain is configured), Bernoulli loss (if ``loss_prob > 0``), duplication (if
    ``duplicate_prob > 0``), then one jitter draw per scheduled copy (if ``jitter_ms > 0``)."""
    n_in = len(messages_in) if messages_in else 0
    ls = s.ls
    while True:
        r = K.lk_step(ls, s.lf, s.ow, s.hi, s.hf, s._in_i, s._in_f, n_in, tick, s.sch, s.out_i, s.out_f)
        if r >= 0:
            break
        if r == -1:
            _advance_faults(s, tick)
        else:
            s.grow(int(ls[K.LK_N]) + 2 * n_in)
    if n_in:
        store, sch = s.store, s.sch
        for m in range(n_in):
            o, c = sch[m]
            if c:
                msg = messages_in[m]
                store[int(o)] = msg
                if c == 2:
                    store[int(o) + 1] = msg
    if r == 0:
        return []
    pop = s.store.pop
    return [pop(o) for o in s.out_i[:r, K.H_ORD].tolist()]


def step(params: LinkParams, state: LinkState, messages_in: Sequence[Any], tick: int) -> tuple[LinkState, list]:
    """Advance the link by one tick.

    ``messages_in`` are the messages sent at ``tick`` (opaque objects, carried unchanged; an empty list or
    ``None`` for none). Returns ``(state, messages_out)`` where ``messages_out`` is a new list of the messages
    released to the receiver at ``tick``, in release order. ``tick`` is an integer that must not decrease
    between calls; a skipped tick only delays releases to the next call, nothing is lost. If ``params`` is
    not the object the state was last configured with, it is adopted first (as by :func:`set_params`);
    pass the same object every tick to keep the call cheap.
    """
    if params is not state.params:
        _configure(state, params)
    return state, _step(state, messages_in, tick)


class Link:
    """Convenience wrapper owning the parameters and state of one link direction.

    ``Link(params, seed).step(messages_in, tick)`` returns the list of messages released at ``tick``, exactly
    as :func:`step` would. Counters: ``sent``, ``dropped_loss``, ``dropped_outage``, ``duplicated``,
    ``delivered`` (messages) and ``in_flight``.
    """

    __slots__ = ("params", "state")

    def __init__(self, params: LinkParams | None = None, seed: int = 0) -> None:
        self.params = LinkParams() if params is None else params
        self.state = init_state(self.params, seed)

    def step(self, messages_in: Sequence[Any], tick: int) -> list:
        """Send ``messages_in`` at ``tick`` and return the messages released at ``tick`` (see :func:`step`)."""
        s = self.state
        if self.params is not s.params:
            _configure(s, self.params)
        return _step(s, messages_in, tick)

    def set_params(self, new_params: LinkParams) -> None:
        """Change the impairments live, keeping in-flight messages (see :func:`set_params`)."""
        set_params(self, new_params)

    @property
    def sent(self) -> int:
        return self.state.sent

    @property
    def dropped_loss(self) -> int:
        return self.state.dropped_loss

    @property
    def dropped_outage(self) -> int:
        return self.state.dropped_outage

    @property
    def duplicated(self) -> int:
        return self.state.duplicated

    @property
    def delivered(self) -> int:
        return self.state.delivered

    @property
    def in_flight(self) -> int:
        return self.state.in_flight

    @property
    def delay_ticks(self) -> int:
        """The constant one-way delay in force now (ticks), delay faults included."""
        return int(self.state.ls[K.LK_DELAY])

    @property
    def effective(self) -> LinkParams:
        """The parameters in force now: :attr:`params` with the active faults applied."""
        return self.state.effective

    def counters(self) -> dict[str, int]:
        """The counters as a dict (see :class:`LinkState`)."""
        return self.state.counters()
