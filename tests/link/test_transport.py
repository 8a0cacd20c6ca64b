"""Tests of the transports (link/transport.py): the in-memory pair, Zenoh configuration, and real Zenoh sessions
on loopback (explicit endpoints, scouting off, free ports picked at run time)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import zenoh

from common.messages import MasterMsg, SlaveMsg, encode, try_decode
from common.params import ConfigError
from link.transport import (
    InMemoryTransport,
    Transport,
    ZenohEndpointConfig,
    ZenohTransport,
    build_zenoh_config,
    keys,
    validate_endpoint,
)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from proc_helpers import listening_tcp_ports  # noqa: E402


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout_s: float = 5.0, poll_s: float = 0.002) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


@pytest.fixture(params=["channel", "callback"])
def zpair(request):
    """Two Zenoh transports in this process: ``a`` listens on a free loopback port, ``b`` connects to it; once
    per receive mode (Zenoh's native ring polled by drain, and the Python callback)."""
    made = []

    def make(capacity_a: int = 1024, capacity_b: int = 1024):
        ep = f"tcp/127.0.0.1:{free_port()}"
        k = keys("test")
        a = ZenohTransport(ZenohEndpointConfig(listen=(ep,)), k.master, k.slave, capacity=capacity_a,
                           receive=request.param)
        made.append(a)
        b = ZenohTransport(ZenohEndpointConfig(connect=(ep,)), k.slave, k.master, capacity=capacity_b,
                           receive=request.param)
        made.append(b)
        assert a.wait_matched(5.0) and b.wait_matched(5.0)
        return a, b

    yield make
    for t in made:
        t.close()


# ------------------------------------------------------------------------------------------------ keys
def test_keys_follow_the_documented_layout():
    k = keys("lab-1_A")
    assert k.master == "teleop/lab-1_A/master/state" and k.slave == "teleop/lab-1_A/slave/state"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "sp ace", "é", "a$b", None, 3])
def test_keys_reject_bad_session_names(bad):
    with pytest.raises(ConfigError, match="session name"):
        keys(bad)


# ------------------------------------------------------------------------------------------------ endpoints
@pytest.mark.parametrize("ep,expected", [
    ("tcp/127.0.0.1:7447", ("tcp", "127.0.0.1", 7447)),
    ("udp/[::1]:1", ("udp", "[::1]", 1)),
    ("tls/robot.example.org:65535", ("tls", "robot.example.org", 65535)),
    ("quic/localhost:7447", ("quic", "localhost", 7447)),
    ("tcp/0.0.0.0:7447#iface=lo", ("tcp", "0.0.0.0", 7447)),
])
def test_valid_endpoints_parse(ep, expected):
    assert validate_endpoint(ep) == expected


@pytest.mark.parametrize("ep,fragment", [
    ("tcp/127.0.0.1", "PROTO/HOST:PORT"),
    ("127.0.0.1:7447", "PROTO/HOST:PORT"),
    ("tcp/127.0.0.1:0", "port '0'"),
    ("tcp/127.0.0.1:65536", "port '65536'"),
    ("tcp/127.0.0.1:http", "port 'http'"),
    ("http/127.0.0.1:80", "protocol 'http'"),
    ("tcp/300.1.2.3:7447", "not an IPv4 address"),
    ("tcp/[zz::1]:7447", "not an IPv6 address"),
    ("tcp/bad_host!:7447", "not a host name"),
])
def test_invalid_endpoints_name_the_problem(ep, fragment):
    with pytest.raises(ConfigError) as e:
        ZenohEndpointConfig(connect=("tcp/127.0.0.1:7447", ep))
    assert repr(ep) in str(e.value) and fragment in str(e.value) and "connect[1]" in str(e.value)


def test_endpoint_config_cross_checks():
    with pytest.raises(ConfigError, match="mode"):
        ZenohEndpointConfig(mode="router")
    with pytest.raises(ConfigError, match="client does not accept"):
        ZenohEndpointConfig(mode="client", listen=("tcp/127.0.0.1:7447",), connect=("tcp/127.0.0.1:7448",))
    with pytest.raises(ConfigError, match="listed twice"):
        ZenohEndpointConfig(listen=("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7447"))
    with pytest.raises(ConfigError, match="expected a string"):
        ZenohEndpointConfig(listen=(7447,))
    assert ZenohEndpointConfig(listen=["tcp/127.0.0.1:7447"]).listen == ("tcp/127.0.0.1:7447",)


# ------------------------------------------------------------------------------------------------ zenoh config
def _get(zc, key):
    return json.loads(zc.get_json(key))


def test_build_config_explicit_endpoints_no_scouting():
    zc, warnings = build_zenoh_config(ZenohEndpointConfig(listen=("tcp/127.0.0.1:7447",),
                                                          connect=("tcp/127.0.0.1:7448",)))
    assert _get(zc, "mode") == "peer"
    assert _get(zc, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(zc, "connect/endpoints") == ["tcp/127.0.0.1:7448"]
    assert _get(zc, "scouting/multicast/enabled") is False
    assert _get(zc, "scouting/gossip/enabled") is False
    assert _get(zc, "transport/link/tx/queue/size/real_time") == 16
    assert _get(zc, "transport/link/tx/queue/congestion_control/drop/wait_before_drop") == 100
    assert warnings == []


def test_empty_listen_is_written_as_an_empty_list():
    # Zenoh's own default for a peer is tcp/[::]:0: every interface, random port.
    assert _get(zenoh.Config(), "listen/endpoints") != []
    zc, _ = build_zenoh_config(ZenohEndpointConfig(connect=("tcp/127.0.0.1:7448",)))
    assert _get(zc, "listen/endpoints") == []
    zc, _ = build_zenoh_config(ZenohEndpointConfig(mode="client", connect=("tcp/127.0.0.1:7448",)))
    assert _get(zc, "mode") == "client" and _get(zc, "listen/endpoints") == []


@pytest.mark.parametrize("ep,warns", [
    ("tcp/0.0.0.0:7447", True), ("udp/[::]:7447", True), ("tcp/10.1.2.3:7447", True),
    ("tcp/127.0.0.1:7447", False), ("tcp/[::1]:7447", False), ("tcp/localhost:7447", False),
    ("tls/0.0.0.0:7447", False), ("quic/0.0.0.0:7447", False),
])
def test_warning_for_unencrypted_non_loopback_listener(ep, warns):
    _, warnings = build_zenoh_config(ZenohEndpointConfig(listen=(ep,)))
    assert bool(warnings) == warns
    if warns:
        assert ep in warnings[0] and "unencrypted" in warnings[0]
    if ep == "tcp/0.0.0.0:7447":
        assert "every interface" in warnings[0]


def test_warning_for_a_peer_that_cannot_reach_anyone():
    _, warnings = build_zenoh_config(ZenohEndpointConfig())
    assert len(warnings) == 1 and "neither listen nor connect" in warnings[0]
    _, warnings = build_zenoh_config(ZenohEndpointConfig(mode="client"))
    assert "no connect endpoint" in warnings[0]


def test_config_file_missing_or_invalid_names_the_file(tmp_path):
    missing = tmp_path / "nope.json5"
    with pytest.raises(ConfigError, match="nope.json5.*no such file"):
        build_zenoh_config(ZenohEndpointConfig(config_file=str(missing)))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: [ }")
    with pytest.raises(ConfigError, match="bad.json5.*cannot be loaded"):
        build_zenoh_config(ZenohEndpointConfig(config_file=str(bad)))
    bad_ep = tmp_path / "badep.json5"
    bad_ep.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:99999"] } }')
    with pytest.raises(ConfigError, match="badep.json5.*listen/endpoints\\[0\\].*99999"):
        build_zenoh_config(ZenohEndpointConfig(config_file=str(bad_ep)))


def test_config_file_is_loaded_then_overridden(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("""{
      // a comment: this is JSON5
      mode: "client",
      listen: { endpoints: ["tcp/0.0.0.0:7447"] },
      connect: { endpoints: ["tcp/127.0.0.1:7000"] },
      scouting: { multicast: { enabled: true } },
      transport: { unicast: { lowlatency: false, max_links: 1 } },
    }""")
    zc, warnings = build_zenoh_config(ZenohEndpointConfig(config_file=str(f)))
    assert _get(zc, "mode") == "peer"                                   # flag default overrides the file
    assert _get(zc, "listen/endpoints") == ["tcp/0.0.0.0:7447"]         # kept: no listen flag given
    assert _get(zc, "connect/endpoints") == ["tcp/127.0.0.1:7000"]      # kept: no connect flag given
    assert _get(zc, "scouting/multicast/enabled") is False              # always off
    assert _get(zc, "transport/unicast/max_links") == 1                 # other file keys untouched
    assert any("tcp/0.0.0.0:7447" in w for w in warnings)
    zc, warnings = build_zenoh_config(ZenohEndpointConfig(config_file=str(f), listen=("tcp/127.0.0.1:7001",),
                                                          connect=("tcp/127.0.0.1:7002",)))
    assert _get(zc, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert _get(zc, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    assert warnings == []


def test_config_file_without_listen_gets_no_listener(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ connect: { endpoints: ["tcp/127.0.0.1:7000"] } }')
    zc, _ = build_zenoh_config(ZenohEndpointConfig(config_file=str(f)))
    assert _get(zc, "listen/endpoints") == []


def test_bad_key_expressions_are_config_errors():
    with pytest.raises(ConfigError, match="pub_key"):
        ZenohTransport(ZenohEndpointConfig(), "teleop//x", "teleop/x")


# ------------------------------------------------------------------------------------------------ in memory
def test_in_memory_pair_is_a_transport_and_exchanges_both_ways_in_order():
    a, b = InMemoryTransport.pair()
    assert isinstance(a, Transport) and isinstance(b, Transport)
    assert a.drain() == [] and b.drain() == []
    for i in range(5):
        a.publish(b"m%d" % i)
        b.publish(b"s%d" % i)
    assert b.drain() == [b"m%d" % i for i in range(5)]
    assert a.drain() == [b"s%d" % i for i in range(5)]
    assert b.drain() == []
    assert (a.sent, a.received, a.dropped_overflow) == (5, 5, 0)
    a.publish(bytearray(b"x"))
    assert b.drain() == [b"x"] and type(b"x") is bytes


def test_in_memory_overflow_drops_oldest_and_counts():
    a, b = InMemoryTransport.pair(capacity=4)
    for i in range(10):
        a.publish(bytes([i]))
    assert b.pending == 4
    assert b.drain() == [bytes([i]) for i in (6, 7, 8, 9)]
    assert (b.received, b.dropped_overflow) == (10, 6)


def test_in_memory_close_is_idempotent_and_silences_both_ways():
    a, b = InMemoryTransport.pair()
    a.publish(b"before")
    b.close()
    b.close()
    assert b.closed and b.drain() == []
    a.publish(b"after")      # to a closed peer: counted as sent, never delivered
    b.publish(b"nothing")    # on a closed end: no-op
    assert a.drain() == [] and a.sent == 2 and b.sent == 0
    with pytest.raises(TypeError, match="bytes"):
        a.publish("not encoded")
    with pytest.raises(ConfigError, match="capacity"):
        InMemoryTransport(capacity=0)


def test_in_memory_carries_real_messages():
    a, b = InMemoryTransport.pair()
    m = MasterMsg(sender="master", epoch=1, seq=7, sent_tick=7, send_time_s=0.1, position=0.5, velocity=0.0,
                  force=-1.0)
    a.publish(encode(m))
    (frame,) = b.drain()
    got, reason = try_decode(frame, MasterMsg)
    assert reason is None and got == m


# ------------------------------------------------------------------------------------------------ real zenoh
def test_zenoh_two_sessions_exchange_both_ways(zpair):
    a, b = zpair()
    assert isinstance(a, Transport)
    assert a.zenoh_id != b.zenoh_id and len(a.zenoh_id) >= 16
    assert b.zenoh_id in a.peers() and a.zenoh_id in b.peers()
    for i in range(20):                # one frame per 0.1 ms tick, as a node sends (not an unpaced burst)
        a.publish(b"a%d" % i)
        b.publish(b"b%d" % i)
        time.sleep(1e-4)
    assert wait_until(lambda: b.pending >= 20 and a.pending >= 20, 3.0)
    assert b.drain() == [b"a%d" % i for i in range(20)]
    assert a.drain() == [b"b%d" % i for i in range(20)]
    assert (a.sent, a.received, a.dropped_overflow, a.publish_errors) == (20, 20, 0, 0)


def test_zenoh_loopback_delivers_at_least_99_percent_in_order_at_1khz(zpair):
    a, b = zpair()
    n, period = 2000, 1e-3
    got: list[bytes] = []
    drain_times: list[float] = []
    nxt = time.monotonic()
    for i in range(n):
        a.publish(encode(MasterMsg(sender="master", epoch=1, seq=i, sent_tick=i, send_time_s=time.monotonic(),
                                   position=0.001 * i, velocity=0.0, force=0.0)))
        t0 = time.perf_counter()
        got.extend(b.drain())
        drain_times.append(time.perf_counter() - t0)
        nxt += period
        rest = nxt - time.monotonic()
        if rest > 0:
            time.sleep(rest)
    wait_until(lambda: b.pending + len(got) >= n, 1.0)
    got.extend(b.drain())
    seqs = []
    for frame in got:
        msg, reason = try_decode(frame, MasterMsg)
        assert reason is None, reason          # intact
        seqs.append(msg.seq)
    assert len(seqs) >= 0.99 * n
    assert seqs == sorted(set(seqs))           # in order, no duplicates
    drain_times.sort()
    assert drain_times[len(drain_times) // 2] < 100e-6    # typical drain: microseconds
    assert drain_times[-1] < 50e-3                        # never waits for the network (slack: preemption)


def test_zenoh_drain_never_blocks_when_nothing_arrives(zpair):
    a, b = zpair()
    t0 = time.perf_counter()
    for _ in range(10000):
        assert b.drain() == []
    assert (time.perf_counter() - t0) / 10000 < 20e-6


def test_zenoh_overflow_drops_oldest_and_counts(zpair):
    a, b = zpair(capacity_b=16)
    n = 200
    for i in range(n):                 # at the product's rate; b does not drain meanwhile
        a.publish(b"%04d" % i)
        time.sleep(1e-4)
    if b.receive == "callback":
        wait_until(lambda: b.received >= n, 1.0)
    else:
        time.sleep(0.3)                # the ring cannot be looked at without taking from it
    frames = b.drain()
    # what zenoh delivered: DROP congestion control sheds frames when the machine is busy (seen: 92 % while two
    # SCHED_FIFO 10 kHz processes ran beside the suite); delivery rates belong to `make bench`, and this test
    # is about the overflow rule below, which needs well over 16 frames to arrive
    assert len(frames) == 16
    seqs = [int(f) for f in frames]
    assert seqs == sorted(seqs)
    if b.receive == "callback":        # the inbox counts every frame it drops
        assert b.received >= 0.5 * n
        assert b.dropped_overflow == b.received - 16 and b.ring_full == 0
        assert seqs[0] >= n - 16 - (n - b.received)   # the newest 16 survived
    else:                              # Zenoh's ring drops the oldest uncounted; a full ring is flagged
        assert (b.received, b.dropped_overflow, b.ring_full) == (16, 0, 1)
        assert seqs[-1] >= n // 2      # newest kept: the survivors are from the end of the burst
    assert b.drain() == []
    c = b.counters()
    assert c["receive"] == b.receive and c["received"] == b.received and c["ring_full"] == b.ring_full


def test_zenoh_receive_mode_and_thread_cpus_are_checked():
    with pytest.raises(ConfigError, match="receive='poll'.*channel, callback"):
        ZenohTransport(ZenohEndpointConfig(), "teleop/x/a", "teleop/x/b", receive="poll")
    with pytest.raises(ConfigError, match="thread_cpus"):
        ZenohTransport(ZenohEndpointConfig(), "teleop/x/a", "teleop/x/b", thread_cpus=["zero"])


_PIN_CHILD = textwrap.dedent("""
    import json, os, socket, sys, time
    from link.transport import ZenohEndpointConfig, ZenohTransport
    cpu = int(sys.argv[1])
    allowed = sorted(os.sched_getaffinity(0))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]
    a = ZenohTransport(ZenohEndpointConfig(listen=(f"tcp/127.0.0.1:{port}",)), "teleop/x/a", "teleop/x/b",
                       thread_cpus=[cpu, 10000])
    b = ZenohTransport(ZenohEndpointConfig(connect=(f"tcp/127.0.0.1:{port}",)), "teleop/x/b", "teleop/x/a")
    a.wait_matched(5.0); a.publish(b"x"); time.sleep(0.2)
    me = os.getpid()
    aff = {t: sorted(os.sched_getaffinity(int(t))) for t in os.listdir("/proc/self/task") if int(t) != me}
    print(json.dumps({"caller": sorted(os.sched_getaffinity(0)), "allowed": allowed, "threads": aff,
                      "pinned": sorted(a.thread_cpus)}))
    a.close(); b.close()
""")


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="no CPU affinity on this platform")
def test_zenoh_threads_inherit_thread_cpus_and_the_caller_keeps_its_own():
    # a fresh process: Zenoh's runtime threads are per process, created by the first session
    cpu = sorted(os.sched_getaffinity(0))[-1]
    r = subprocess.run([sys.executable, "-c", _PIN_CHILD, str(cpu)], capture_output=True, text=True, timeout=60,
                       cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT})
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["caller"] == out["allowed"]                 # the caller got its own affinity back
    assert out["pinned"] == [cpu]                          # a CPU that does not exist is ignored
    assert len(out["threads"]) >= 2                        # zenoh's runtime threads, incl. those made later
    assert all(v == [cpu] for v in out["threads"].values()), out["threads"]


def test_zenoh_thread_cpus_outside_the_process_warn_and_do_not_pin():
    t = ZenohTransport(ZenohEndpointConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)), "teleop/x/a", "teleop/x/b",
                       thread_cpus=[10_000])
    try:
        assert t.thread_cpus is None and any("not pinned" in w for w in t.warnings)
    finally:
        t.close()


def test_zenoh_close_is_idempotent_and_leaves_no_python_threads(zpair):
    before = set(threading.enumerate())
    a, b = zpair()
    a.publish(b"x")
    a.close()
    a.close()
    b.close()
    b.close()
    assert a.closed and b.closed
    a.publish(b"after close")          # no-op, no error
    assert a.drain() == [] and a.peers() == [] and not a.matched()
    assert set(threading.enumerate()) <= before


_EXIT_SCRIPT = textwrap.dedent("""
    import sys, socket
    from link.transport import ZenohTransport, ZenohEndpointConfig, keys
    s = socket.socket(); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()
    k = keys("exit")
    a = ZenohTransport(ZenohEndpointConfig(listen=(f"tcp/127.0.0.1:{port}",)), k.master, k.slave)
    b = ZenohTransport(ZenohEndpointConfig(connect=(f"tcp/127.0.0.1:{port}",)), k.slave, k.master)
    a.wait_matched(5)
    for i in range(2000):
        a.publish(b"x")               # frames still in flight at exit
    if sys.argv[1] == "close":
        a.close(); b.close(); a.close()
    print("done", flush=True)
""")


@pytest.mark.parametrize("how", ["close", "no-close"])
def test_process_exits_promptly_after_zenoh_use(how):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", _EXIT_SCRIPT, how], cwd=ROOT, capture_output=True, text=True,
                       timeout=15, env={**os.environ, "PYTHONPATH": ROOT})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "done"
    assert "panicked" not in r.stderr, r.stderr       # no Zenoh callback into a finalised interpreter
    assert time.monotonic() - t0 < 8.0


# --------------------------------------------------------------------------- listening sockets of this process
@pytest.mark.skipif(not os.path.exists("/proc/self/fd"), reason="needs Linux /proc")
def test_empty_listen_opens_no_listening_socket():
    ep_port = free_port()
    base = listening_tcp_ports()
    k = keys("listen")
    a = ZenohTransport(ZenohEndpointConfig(listen=(f"tcp/127.0.0.1:{ep_port}",)), k.master, k.slave)
    try:
        assert listening_tcp_ports() - base == {ep_port}          # exactly the requested listener
        b = ZenohTransport(ZenohEndpointConfig(connect=(f"tcp/127.0.0.1:{ep_port}",)), k.slave, k.master)
        try:
            assert b.wait_matched(5.0)
            assert listening_tcp_ports() - base == {ep_port}      # b added no listener
        finally:
            b.close()
        # The check can fail: a zenoh peer left to its defaults does open a listener (tcp/[::]:0).
        zc = zenoh.Config()
        zc.insert_json5("scouting/multicast/enabled", "false")
        raw = zenoh.open(zc)
        try:
            assert len(listening_tcp_ports() - base - {ep_port}) >= 1
        finally:
            raw.close()
    finally:
        a.close()


# --------------------------------------------------------------------------------------------- router mode
@pytest.fixture
def router():
    """A Zenoh router in this process, listening on a free loopback port; yields its endpoint."""
    port = free_port()
    rc = zenoh.Config()
    for key, value in (("mode", '"router"'), ("listen/endpoints", f'["tcp/127.0.0.1:{port}"]'),
                       ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        rc.insert_json5(key, value)
    r = zenoh.open(rc)
    yield f"tcp/127.0.0.1:{port}"
    r.close()


# Two *peers* whose only connection is a router do not hear each other (zenoh 1.10, peer_to_peer routing: the
# router expects peers to connect to each other directly); through a router, at least one side is a client.
@pytest.mark.parametrize("mode_a,mode_b", [("client", "client"), ("client", "peer"), ("peer", "client")])
def test_nodes_exchange_through_a_router(router, mode_a, mode_b):
    k = keys("routed")
    a = ZenohTransport(ZenohEndpointConfig(mode=mode_a, connect=(router,)), k.master, k.slave)
    b = ZenohTransport(ZenohEndpointConfig(mode=mode_b, connect=(router,)), k.slave, k.master)
    try:
        assert a.wait_matched(5.0) and b.wait_matched(5.0)
        n = 300
        for i in range(n):
            a.publish(b"m%d" % i)
            b.publish(b"s%d" % i)
            time.sleep(1e-3)
        wait_until(lambda: a.pending >= n and b.pending >= n, 2.0)
        got_b, got_a = b.drain(), a.drain()
        for got, tag in ((got_b, b"m"), (got_a, b"s")):
            seqs = [int(f[1:]) for f in got]
            assert all(f.startswith(tag) for f in got)
            missing = sorted(set(range(n)) - set(seqs))
            # Two extra hops with congestion control DROP: when a loaded machine starves a Zenoh tx thread for
            # more than wait_before_drop (1 ms), a run of frames is dropped; seen rarely with the tests of other
            # packages running alongside. Order is still kept.
            assert len(seqs) >= 0.9 * n, (tag, missing[:3], missing[-3:], len(missing))
            assert seqs == sorted(set(seqs))
    finally:
        a.close()
        b.close()


# --------------------------------------------------------------------------------------------- two processes
_SLAVE_SCRIPT = textwrap.dedent("""
    # A stand-in slave: answers every MasterMsg with a SlaveMsg carrying the same seq, until 'stop' arrives.
    import sys, time
    from common.messages import MasterMsg, SlaveMsg, encode, try_decode
    from link.transport import ZenohTransport, ZenohEndpointConfig, keys
    k = keys(sys.argv[2])
    t = ZenohTransport(ZenohEndpointConfig(connect=(sys.argv[1],)), k.slave, k.master)
    if not t.wait_matched(10.0):      # the master's subscriber is known here: replies will not go nowhere
        sys.exit(4)
    print("ready", t.zenoh_id, flush=True)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        for frame in t.drain():
            if frame == b"stop":
                print("received", t.received, "dropped", t.dropped_overflow, flush=True)
                t.close()
                sys.exit(0)
            m, reason = try_decode(frame, MasterMsg)
            if m is None:
                continue
            t.publish(encode(SlaveMsg(sender="slave", epoch=2, seq=m.seq, sent_tick=m.sent_tick,
                                      send_time_s=time.monotonic(), position=-m.position, velocity=0.0,
                                      force=1.0, force_limit=2.0, mode=0)))
        time.sleep(0.0001)
    sys.exit(3)
""")


def test_two_os_processes_exchange_messages():
    ep = f"tcp/127.0.0.1:{free_port()}"
    k = keys("procs")
    master = ZenohTransport(ZenohEndpointConfig(listen=(ep,)), k.master, k.slave)
    child = subprocess.Popen([sys.executable, "-c", _SLAVE_SCRIPT, ep, "procs"], cwd=ROOT, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": ROOT})
    try:
        line = child.stdout.readline().split()
        assert line[:1] == ["ready"], child.stderr.read()
        assert master.wait_matched(5.0)
        assert wait_until(lambda: line[1] in master.peers(), 2.0)
        n = 500
        replies = {}
        nxt = time.monotonic()
        for i in range(n):
            master.publish(encode(MasterMsg(sender="master", epoch=1, seq=i, sent_tick=i,
                                            send_time_s=time.monotonic(), position=0.01 * i, velocity=0.0,
                                            force=0.0)))
            for frame in master.drain():
                s, reason = try_decode(frame, SlaveMsg)
                assert reason is None, reason
                replies[s.seq] = s
            nxt += 1e-3
            time.sleep(max(0.0, nxt - time.monotonic()))
        wait_until(lambda: master.pending + len(replies) >= n, 2.0)
        for frame in master.drain():
            s, _ = try_decode(frame, SlaveMsg)
            replies[s.seq] = s
        assert len(replies) >= 0.99 * n
        assert all(replies[i].position == pytest.approx(-0.01 * i) for i in replies)
        master.publish(b"stop")
        out, err = child.communicate(timeout=10)
        assert child.returncode == 0, err
        assert int(out.split()[1]) >= 0.99 * n
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        master.close()
