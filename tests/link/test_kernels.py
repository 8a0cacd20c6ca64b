"""Tests of the compiled link and node kernels (link/kernels.py) against oracles from elsewhere.

* the random stream: CPython's own ``random.Random(seed).random()``;
* the link model: the Python model it replaced (``reference_link_model.py``, link/model.py before it was
  compiled), message for message and counter for counter, over every impairment and the fault timeline;
* the wire fast path: ``common.messages.encode_*_fields`` (bytes) and the fuzz oracle of
  ``common.messages_fuzz`` with ``try_decode`` (what the node decodes, and why it rejects);
* the kernels uncompiled (``NUMBA_DISABLE_JIT=1``, a subprocess) against the compiled run of the same scenario.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from common import messages_fuzz as F
from common.messages import (REASONS, MasterMsg, SlaveMsg, _mac, encode_master_fields, encode_slave_fields,
                             try_decode)
from link import kernels as K
from link.model import Link, LinkFault, LinkParams, seed_state
from link.node import Node, NodeParams, decode_frame

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference_link_model as R  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("seed", [0, 1, 7, 2 * 3 + 1, 2**40 + 3, -5])
def test_mt_random_is_cpythons_random_stream(seed):
    ls = np.zeros(K.LK_LEN, np.int64)
    seed_state(ls, seed)
    ref = random.Random(seed)
    mt = ls[K.LK_MT:]
    got = [K.mt_random(mt) for _ in range(2000)]          # > 6 regenerations of the 624-word state
    assert got == [ref.random() for _ in range(2000)]


def _ref_params(p: LinkParams) -> "R.LinkParams":
    faults = tuple(R.LinkFault(**{f: getattr(x, f) for f in ("kind", "at_s", "duration_s", "loss_prob",
                                                            "burst_len", "jitter_ms", "reorder",
                                                            "duplicate_prob", "delay_ms")}) for x in p.faults)
    kw = {f: getattr(p, f) for f in ("dt_s", "delay_ms", "jitter_ms", "jitter_dist", "reorder", "loss_prob",
                                     "ge_good_to_bad_prob", "ge_bad_to_good_prob", "ge_loss_good_prob",
                                     "ge_loss_bad_prob", "duplicate_prob", "outages")}
    return R.LinkParams(**kw, faults=faults)


LINKS = {
    "plain_delay": LinkParams(delay_ms=2.0),
    "loss": LinkParams(delay_ms=20.0, loss_prob=0.01),
    "uniform_jitter_fifo": LinkParams(delay_ms=1.0, jitter_ms=2.5, loss_prob=0.05),
    "everything": LinkParams(delay_ms=1.0, jitter_ms=1.5, jitter_dist="exponential", reorder=True, loss_prob=0.05,
                             ge_good_to_bad_prob=0.01, ge_bad_to_good_prob=0.3, duplicate_prob=0.05,
                             outages=((0.05, 0.01),)),
    "gilbert": LinkParams.gilbert_elliott(0.2, 6.0, delay_ms=0.5, duplicate_prob=0.2),
    "fault_timeline": LinkParams(delay_ms=3.0, loss_prob=0.02, faults=(
        LinkFault(kind="burst_loss", at_s=0.02, duration_s=0.05, loss_prob=0.3, burst_len=5.0),
        LinkFault(kind="jitter", at_s=0.04, duration_s=0.06, jitter_ms=4.0),
        LinkFault(kind="delay", at_s=0.08, duration_s=0.1, delay_ms=7.0),
        LinkFault(kind="duplicate", at_s=0.12, duration_s=0.03, duplicate_prob=0.5),
        LinkFault(kind="outage", at_s=0.2, duration_s=0.01))),
}


@pytest.mark.parametrize("name", list(LINKS))
@pytest.mark.parametrize("seed", [0, 3])
def test_link_releases_what_the_python_model_released(name, seed):
    p = LINKS[name]
    new, old = Link(p, seed), R.Link(_ref_params(p), seed)
    rng = random.Random(seed + 100)
    for k in range(4000):
        msgs = [(k, i) for i in range(rng.choice((0, 1, 1, 1, 2, 3)))] if k < 3500 else []
        assert new.step(msgs, k) == old.step(msgs, k), (name, k)
        if k == 1700 and name == "everything":      # a live change of the ordering rule and the delay
            q = p.replace(reorder=False, delay_ms=0.3)
            new.set_params(q)
            old.set_params(_ref_params(q))
    assert new.counters() == old.counters()
    assert new.delay_ticks == old.delay_ticks


def _node(role: str, **kw) -> Node:
    side = SimpleNamespace(force_limit=0.03, x_meas=0.0, alpha=1.0)
    return Node(role, side, NodeParams(), transport=None, dt_s=1e-4, **kw)


@pytest.mark.parametrize("role", ["master", "slave"])
def test_compiled_frames_are_the_msgpack_encoders_bytes(role):
    rng = random.Random(11)
    for sender in ("m", "slave-1", "x" * 31, "y" * 32, "z" * 64):
        node = _node(role, sender=sender)
        for i in range(300):
            k = rng.choice((0, 5, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**40 + rng.randrange(9)))
            vals = [rng.choice((0.0, -0.0, 1e-310, math.nan, math.inf, -math.inf, 3e4, -2e5, 7e6))
                    if rng.random() < 0.3 else rng.uniform(-2e4, 2e4) for _ in range(3)]
            mode = rng.randrange(4)
            node.ni[K.N_SAFE] = rng.random() < 0.3
            node.ni[K.N_ESTOP] = rng.random() < 0.3
            now = rng.uniform(0.0, 1e6)
            seq = int(node.ni[K.N_SEQ]) + 1
            n = K.node_write(node.ni, node.nf, node._buf, k, now, *vals, mode)
            got = node._buf[:n].tobytes()
            flags = int(node.ni[K.N_ESTOP]) | (2 * int(node.ni[K.N_SAFE]))
            cl = [K._clamp(v, b) for v, b in zip(vals, (1e4, 1e5, 1e6))]
            if role == "master":
                want = encode_master_fields(sender, node.epoch, seq, k, now, *cl, flags)
            else:
                want = encode_slave_fields(sender, node.epoch, seq, k, now, *cl, node.force_limit,
                                           3 if node.ni[K.N_SAFE] else mode, flags)
            assert got == want, (i, vals)


def _node_decode(frame, expected_type, key):
    """What a node makes of a frame (:func:`link.node.decode_frame`: the compiled fast path, else try_decode),
    as a (msg, reason) pair for the fuzz oracle; an accepted frame must be what try_decode accepts."""
    if expected_type not in (MasterMsg, SlaveMsg):
        return try_decode(frame, expected_type, key)      # a node always expects its peer's type
    ri, rf = np.zeros(K.P_LEN, np.int64), np.zeros(K.Q_LEN)
    decode_frame(frame, expected_type, key, ri, rf)
    if ri[K.P_REASON] != K.P_OK:
        return None, list(REASONS)[int(ri[K.P_REASON])]
    sender = b"".join(int(w).to_bytes(8, "little") for w in ri[K.P_SND:K.P_SND + 8])[:ri[K.P_SLEN]]
    common = dict(sender=sender.decode(), epoch=int(ri[K.P_EPOCH]), seq=int(ri[K.P_SEQ]),
                  sent_tick=int(ri[K.P_SENT]), send_time_s=float(rf[K.Q_TIME]), position=float(rf[K.Q_POS]),
                  velocity=float(rf[K.Q_VEL]), force=float(rf[K.Q_FORCE]), flags=int(ri[K.P_FLAGS]))
    if expected_type is MasterMsg:
        msg = MasterMsg(**common)
    else:
        msg = SlaveMsg(**common, force_limit=float(rf[K.Q_LIMIT]), mode=int(ri[K.P_MODE]))
    ref, why = try_decode(frame, expected_type, key)
    assert why is None and F.same_message(ref, msg), (frame, ref, why, msg)
    return msg, None


def test_the_nodes_decoding_passes_the_message_fuzz_oracle():
    rep = F.run_fuzz(20_000, seed=3, decode_fn=_node_decode)
    assert rep.failures == 0, rep


@pytest.mark.parametrize("key", [None, bytes(range(32))])
def test_the_fast_path_takes_the_frames_nodes_send_and_gives_the_same_values(key):
    rng = random.Random(5)
    for _ in range(3000):
        msg = F.random_message(rng)
        frame = (encode_master_fields(msg.sender, msg.epoch, msg.seq, msg.sent_tick, msg.send_time_s, msg.position,
                                      msg.velocity, msg.force, msg.flags) if type(msg) is MasterMsg else
                 encode_slave_fields(msg.sender, msg.epoch, msg.seq, msg.sent_tick, msg.send_time_s, msg.position,
                                     msg.velocity, msg.force, msg.force_limit, msg.mode, msg.flags))
        ri, rf = np.zeros(K.P_LEN, np.int64), np.zeros(K.Q_LEN)
        tag = 1 if type(msg) is MasterMsg else 2
        assert K.wire_decode(frame, tag, ri, rf) == K.P_OK, msg
        assert K.wire_decode(frame, 3 - tag, ri, rf) == K.P_UNDECODED     # the other type: try_decode says why
        if key is not None:
            frame += _mac(key, frame)
        out, why = _node_decode(frame, type(msg), key)
        assert why is None and F.same_message(out, msg)
        other = SlaveMsg if type(msg) is MasterMsg else MasterMsg
        assert _node_decode(frame, other, key) == (None, "unexpected_type")


_SCRIPT = """
import json, sys
import numpy as np
from experiments import golden
from experiments.lockstep import run_nodes
rec = run_nodes(golden.demo_scenario("b", duration_s=0.12))
json.dump({k: [float(x).hex() for x in v] for k, v in rec.items()}, sys.stdout)
"""


def test_the_kernels_run_uncompiled_to_the_same_bits():
    """A short node-policy run (demo scenario, arch b, 0.12 s: the start, the first data, the soft start)
    with NUMBA_DISABLE_JIT=1 equals the compiled run bit for bit."""
    runs = []
    for disable in ("1", "0"):
        env = dict(os.environ, NUMBA_DISABLE_JIT=disable, OPENBLAS_NUM_THREADS="1")
        out = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=900)
        assert out.returncode == 0, out.stderr[-3000:]
        runs.append(json.loads(out.stdout))
    assert runs[0] == runs[1]
