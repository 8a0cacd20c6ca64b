"""Fuzzing at bench scale: 100,000 cases each for the decoder and for decoder + receiver, with cases/s.

Cases (each one a row):

* ``decode_fuzz`` -- :func:`common.messages_fuzz.run_fuzz`: structured cases (valid frames in every packing,
  one bad field, wrong tag / schema / count, truncated, oversized, trailing bytes, bit flips, wrong keys,
  non-bytes, bad arguments) checked against the independent oracle of :mod:`common.messages_fuzz`.
* ``decode_random_bytes`` -- uniformly random byte strings of 0..600 bytes, unsigned and signed: no exception,
  never an accepted message (a random string that is a valid frame would be a 1-in-2**100 event; with a key,
  the HMAC must fail).
* ``receiver_pipeline`` -- frames through :func:`common.messages.try_decode` into one
  :class:`link.receiver.Receiver` (default parameters, as the side processes use it): the real master's
  stream (with loss gaps and restarts under new epochs), replays of its earlier frames (current and recent
  epochs), valid frames of another sender (any epoch, future sequence numbers), and the decoder fuzz cases'
  frames. The expected decision of every frame is known in advance (a fresh real frame must be accepted, every
  other one rejected), so a receiver or decoder that rejects everything fails as surely as one that accepts
  garbage.

``failures`` must be 0 in every row (``meets_floor``). ``cases_per_s`` is measured on whatever else the machine
runs (noisy on a shared 2-vCPU box). ``python -m bench --only fuzz`` runs just these.
"""

from __future__ import annotations

import random
import time

METHOD = ("100,000 seeded cases per row: common.messages_fuzz.run_fuzz (independent oracle); random bytes; "
          "master stream + replays + other sender + fuzz frames through try_decode and Receiver, each "
          "frame's decision known in advance; single process, wall clock")

CASES = 100_000
SEED = 20261214
_ROWS = ("decode_fuzz", "decode_random_bytes", "receiver_pipeline")


def names() -> list[str]:
    return list(_ROWS)


def _decode_fuzz(n: int) -> dict:
    from common import messages_fuzz as F

    rep = F.run_fuzz(n, seed=SEED)
    return {"cases": rep.cases, "failures": rep.failures, "accepted": rep.accepted,
            "rejected": rep.cases - rep.accepted - rep.failures, "seconds": rep.seconds,
            "reasons_seen": len(rep.by_reason), "examples": rep.examples[:5]}


def _random_bytes(n: int) -> dict:
    from common.messages import REASONS, try_decode

    rng = random.Random(SEED + 1)
    key = bytes(range(32))
    failures, examples = 0, []
    t0 = time.perf_counter()
    for i in range(n):
        frame = rng.randbytes(rng.randint(0, 600))
        k = key if i & 1 else None
        try:
            msg, reason = try_decode(frame, None, k)
        except BaseException as e:  # noqa: BLE001 - counting what escapes is the point
            msg, reason = None, f"raised {type(e).__name__}"
        if msg is not None or reason not in REASONS:
            failures += 1
            if len(examples) < 5:
                examples.append(f"{frame[:40]!r}: {msg!r} {reason!r}")
    return {"cases": n, "failures": failures, "accepted": 0, "rejected": n - failures,
            "seconds": time.perf_counter() - t0, "examples": examples}


def _pipeline(n: int) -> dict:
    from common import messages_fuzz as F
    from common.messages import MasterMsg, encode, try_decode
    from link.receiver import Receiver

    rng = random.Random(SEED + 2)
    rx = Receiver()
    kept = rx.params.retired_epochs_kept
    epoch, seq, tick = 10**15, 0, 0
    epochs = [epoch]                     # the real master's epochs, oldest first
    sent: list[tuple[int, bytes]] = []   # (epoch, frame) of recent real frames, for replays
    failures, examples, accepted = 0, [], 0
    counts = {"real": 0, "restart": 0, "replay": 0, "other_sender": 0, "fuzz": 0}

    def master_frame(sender: str, ep: int, s: int) -> bytes:
        return encode(MasterMsg(sender=sender, epoch=ep, seq=s, sent_tick=tick, send_time_s=tick * 1e-4,
                                position=rng.uniform(-1, 1), velocity=rng.uniform(-5, 5),
                                force=rng.uniform(-10, 10), flags=rng.choice((0, 0, 0, 1, 2))))

    t0 = time.perf_counter()
    while sum(counts.values()) < n:
        tick += 1
        r = rng.random()
        if r < 0.45 or not sent:                     # the real master's next message, sometimes after loss
            kind, want = "real", True
            seq += 1 if rng.random() < 0.9 else rng.randint(2, 2000)
            frame = master_frame("master", epoch, seq)
            sent.append((epoch, frame))
        elif r < 0.47:                               # the master restarted: new epoch, sequence starts over
            kind, want = "restart", True
            epoch += rng.randint(1, 10**9)
            epochs.append(epoch)
            seq = rng.choice((0, 1, rng.randint(0, 10**6)))
            frame = master_frame("master", epoch, seq)
            sent.append((epoch, frame))
        elif r < 0.65:                               # a replay of an earlier real frame
            kind, want = "replay", False
            recent = set(epochs[-1 - kept:])
            choices = [f for e, f in sent[-5000:] if e in recent and f is not sent[-1][1]]
            if not choices:
                continue
            frame = rng.choice(choices)
        elif r < 0.8:                                # valid frames of another sender
            kind, want = "other_sender", False
            frame = master_frame(rng.choice(("intruder", "master2", "Master", "m")),
                                 rng.choice((epoch, epoch + 1, 0, 2**63 - 1, rng.getrandbits(63))),
                                 rng.choice((seq + 1, seq + 10**6, 2**63 - 1, 0, rng.getrandbits(63))))
        else:                                        # the decoder fuzzer's frames (mostly invalid)
            kind, want = "fuzz", False
            case = F.random_case(rng)
            frame = case.frame
            if case.key is not None:
                continue                             # the side decodes unsigned frames
            forged, _ = try_decode(frame, MasterMsg, None)
            if forged is not None and forged.sender == "master":
                continue                             # a valid frame claiming to be the master (a bit flip in a
                                                     # number): unsigned, nothing tells it from the real one
        counts[kind] += 1
        try:
            msg, reason = try_decode(frame, MasterMsg, None)
            got = rx.offer(msg) if msg is not None else False
        except BaseException as e:  # noqa: BLE001
            got, msg = f"raised {type(e).__name__}: {e}", None
        ok = got is want and (not got or (msg.sender == "master" and msg.epoch == epoch and rx.latest is msg
                                          and F.reference_valid(msg)))
        accepted += got is True
        if not ok:
            failures += 1
            if len(examples) < 5:
                examples.append(f"{kind}: want {want}, got {got!r} ({reason}) for {frame[:60]!r}")
        if len(sent) > 20000:
            del sent[:10000]
    cases = sum(counts.values())
    c = rx.counters()
    return {"cases": cases, "failures": failures, "accepted": accepted, "rejected": cases - accepted,
            "seconds": time.perf_counter() - t0, "by_kind": counts, "receiver": c, "examples": examples}


def run(selected=None, steps: int = 0, batch: int = 0, do_profile: bool = False) -> list[dict]:
    rows = []
    for name, fn in (("decode_fuzz", _decode_fuzz), ("decode_random_bytes", _random_bytes),
                     ("receiver_pipeline", _pipeline)):
        if selected and name not in selected:
            continue
        r = fn(CASES)
        r["name"] = name
        r["cases_per_s"] = r["cases"] / r["seconds"] if r["seconds"] > 0 else None
        r["meets_floor"] = r["failures"] == 0
        rows.append(r)
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"{'case':22}{'cases':>9}{'failures':>10}{'accepted':>10}{'rejected':>10}{'s':>8}{'cases/s':>10}"]
    for r in rows:
        lines.append(f"{r['name']:22}{r['cases']:>9}{r['failures']:>10}{r['accepted']:>10}{r['rejected']:>10}"
                     f"{r['seconds']:>8.1f}{r['cases_per_s'] or 0:>10.0f}")
        for ex in r.get("examples", []):
            lines.append(f"    FAIL {ex}")
        if "receiver" in r:
            lines.append("    receiver: " + ", ".join(f"{k}={v}" for k, v in r["receiver"].items()))
    return "\n".join(lines)
