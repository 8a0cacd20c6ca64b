"""A hostile publisher on a side's input key: garbage and valid-looking frames at a fixed rate, as a process.

    python tests/link/garbage.py --connect tcp/127.0.0.1:7447 --key teleop/S/master/state \\
        [--rate-hz 1000] [--duration-s 5] [--start-at MONOTONIC_S] [--old-epoch E] [--seed 7]

It subscribes to the key too, to learn the real sender's epoch and sequence numbers where the Zenoh topology
lets it see them (peer to peer, a third peer connected to the slave does not receive the master's stream: the
slave does not forward it; through a router it would), and cycles through these kinds, one frame per period
(:data:`KINDS`, with the decoder reason or receiver counter each must land in):

==============  ==========================================================  =================================
kind            frame                                                       rejected as
==============  ==========================================================  =================================
random          13..80 random bytes                                         a decoder reason (mostly malformed)
truncated       a real frame cut short                                      too_short / malformed
wrong_version   the real sender's frame with schema 2                       schema_version
nan             the real sender's frame with position NaN                   non_finite
huge            the real sender's frame with position 1e9 rad               out_of_range
wrong_type      a valid SlaveMsg frame                                      unexpected_type
oversized       600 bytes                                                   too_long
wrong_sender    a valid MasterMsg from "intruder": the real epoch, a        receiver: wrong_sender
                sequence number 1000 ahead, position 0.9 rad
stale           a replay of a real frame captured >= 50 ms earlier (only    receiver: stale / duplicate
                when frames were captured)
old_session     with ``--old-epoch E``: the master's frames of an earlier   receiver: stale_epoch
                run (epoch E, sender "master", valid fields), replayed
==============  ==========================================================  =================================

At the end it prints one JSON line: ``{"sent": {kind: count}, "total": N, "captured": M}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import threading
import time
from collections import deque
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: prepared frames per kind (cycled while no live stream is seen)
POOL = 64

KINDS = {
    "random": ("decoder", None), "truncated": ("decoder", ("too_short", "malformed")),
    "wrong_version": ("decoder", ("schema_version",)), "nan": ("decoder", ("non_finite",)),
    "huge": ("decoder", ("out_of_range",)), "wrong_type": ("decoder", ("unexpected_type",)),
    "oversized": ("decoder", ("too_long",)), "wrong_sender": ("receiver", ("wrong_sender",)),
    "stale": ("receiver", ("stale", "duplicate")), "old_session": ("receiver", ("stale_epoch",)),
}


class Capture:
    """The real frames seen on the key (newest first by arrival), with the newest epoch and sequence number."""

    def __init__(self, keep: int = 4000):
        self.lock = threading.Lock()
        self.frames: deque[tuple[float, bytes]] = deque(maxlen=keep)
        self.epoch, self.seq, self.count = 12345, 0, 0
        self._own: deque[bytes] = deque(maxlen=5000)     # what this process published (Zenoh delivers it back)
        self._own_set: set[bytes] = set()

    def sent(self, frame: bytes) -> None:
        with self.lock:
            if len(self._own) == self._own.maxlen:
                self._own_set.discard(self._own[0])
            self._own.append(frame)
            self._own_set.add(frame)

    def on_frame(self, frame: bytes) -> None:
        from common.messages import MasterMsg, try_decode

        msg, _ = try_decode(frame, MasterMsg)
        if msg is None:
            return
        with self.lock:
            if frame in self._own_set:
                return
            if msg.epoch == self.epoch and msg.seq <= self.seq:
                return                                  # our own replay coming back
            self.epoch, self.seq = msg.epoch, msg.seq
            self.frames.append((time.monotonic(), frame))
            self.count += 1

    def old_frame(self, min_age_s: float) -> bytes | None:
        """The newest captured frame at least ``min_age_s`` old (None if there is none yet)."""
        now = time.monotonic()
        old = None
        with self.lock:
            for t, f in self.frames:                    # oldest first
                if now - t < min_age_s:
                    break
                old = f
        return old


def frame_of(kind: str, rng: random.Random, cap: Capture, old_epoch: int | None = None) -> bytes | None:
    from common import messages_fuzz as F
    from common.messages import MasterMsg, SlaveMsg, encode

    with cap.lock:
        epoch, seq = cap.epoch, cap.seq
    now = time.monotonic()
    real = MasterMsg(sender="master", epoch=epoch, seq=seq + 1, sent_tick=seq + 1, send_time_s=now,
                     position=0.5, velocity=0.0, force=0.0)
    if kind == "random":
        return rng.randbytes(rng.randint(13, 80))
    if kind == "truncated":
        f = encode(real)
        return f[: rng.randint(1, len(f) - 1)]
    if kind in ("wrong_version", "nan", "huge"):
        arr = F.raw_fields(real)
        if kind == "wrong_version":
            arr[1] = 2
        else:
            arr[7] = math.nan if kind == "nan" else 1e9        # position
        return F.pack(arr)
    if kind == "wrong_type":
        return encode(SlaveMsg(sender="master", epoch=epoch, seq=seq + 1, sent_tick=seq + 1, send_time_s=now,
                               position=0.5, velocity=0.0, force=0.0, force_limit=1.0, mode=1))
    if kind == "oversized":
        return rng.randbytes(600)
    if kind == "wrong_sender":
        return encode(MasterMsg(sender="intruder", epoch=epoch, seq=seq + 1000, sent_tick=seq + 1000,
                                send_time_s=now, position=0.9, velocity=0.0, force=0.0))
    if kind == "stale":
        return cap.old_frame(0.05)
    if kind == "old_session":
        if old_epoch is None:
            return None
        s = rng.randint(1, 20_000)
        return encode(MasterMsg(sender="master", epoch=old_epoch, seq=s, sent_tick=4 * s, send_time_s=now,
                                position=rng.uniform(0.0, 1.25), velocity=0.0, force=0.0))
    raise ValueError(kind)


def _matched(pub) -> bool:
    try:
        return bool(pub.matching_status.matching)
    except Exception:
        return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="garbage.py", description=__doc__.split("\n")[0])
    ap.add_argument("--connect", required=True, help="Zenoh endpoint, e.g. the slave's listen endpoint")
    ap.add_argument("--key", required=True, help="the key to publish on (the victim's input key)")
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--duration-s", type=float, default=5.0)
    ap.add_argument("--start-at", type=float, default=None, help="CLOCK_MONOTONIC time to start sending")
    ap.add_argument("--old-epoch", type=int, default=None,
                    help="epoch of an earlier run of the real sender, for the old_session replays")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    if not (a.rate_hz > 0 and a.duration_s > 0):
        print("garbage.py: error: --rate-hz and --duration-s must be > 0", file=sys.stderr)
        return 2

    import zenoh

    from link.transport import ZenohEndpointConfig, build_zenoh_config

    rng = random.Random(a.seed)
    cap = Capture()
    # frames prepared before the run (what does not depend on the live stream): generating one costs ~45 us of
    # Python, which a loaded 2-core CI host did not give this process 1000 times a second (1943 of 5000 sent)
    pool = {k: [f for f in (frame_of(k, rng, cap, a.old_epoch) for _ in range(POOL)) if f is not None]
            for k in KINDS if k != "stale"}
    conf, _ = build_zenoh_config(ZenohEndpointConfig(connect=(a.connect,)))
    session = zenoh.open(conf)
    sub = session.declare_subscriber(a.key, lambda s: cap.on_frame(s.payload.to_bytes()))
    # BLOCK, not the sides' DROP: every frame this process counts as sent must reach the victim, so the test can
    # hold the victim's reject counters against it (with DROP a starved Zenoh tx thread drops them uncounted).
    try:        # to other sessions only: its own subscriber (the capture) must not count as the victim matching
        pub = session.declare_publisher(a.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                        allowed_destination=zenoh.Locality.REMOTE)
    except TypeError:
        pub = session.declare_publisher(a.key, congestion_control=zenoh.CongestionControl.BLOCK)
    sent = dict.fromkeys(KINDS, 0)
    kinds = list(KINDS)
    period = 1.0 / a.rate_hz
    try:
        t0 = a.start_at if a.start_at is not None else time.monotonic() + 0.5
        t_end = t0 + a.duration_s
        # Zenoh routes nothing before the victim's subscriber is known here: wait for it (on a loaded machine
        # the connection took longer than a fixed wait, and the frames sent meanwhile went nowhere, uncounted)
        t_wait = time.monotonic()
        while not _matched(pub) and time.monotonic() < max(t0, t_wait + 30.0):
            time.sleep(0.005)
        matched, matched_after_s = _matched(pub), time.monotonic() - t_wait
        while time.monotonic() < t0:
            time.sleep(min(0.01, max(0.0, t0 - time.monotonic())))
        nxt = max(t0, time.monotonic())
        i = 0
        while time.monotonic() < t_end:
            kind = kinds[i % len(kinds)]
            i += 1
            if cap.count == 0 and kind in pool:     # nothing live seen: a prepared frame (same content)
                frames = pool[kind]
                f = frames[(i // len(kinds)) % len(frames)] if frames else None
            else:
                f = frame_of(kind, rng, cap, a.old_epoch)
            if f is not None:
                cap.sent(f)
                pub.put(f)
                sent[kind] += 1
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    finally:
        sub.undeclare()
        pub.undeclare()
        session.close()
    print(json.dumps({"sent": sent, "total": sum(sent.values()), "captured": cap.count, "matched": matched, "matched_after_s": round(matched_after_s, 3)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
