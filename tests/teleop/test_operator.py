"""A person at the controls (teleop/operator.py): the live hand anchor, its page and API, in-process.

The real-process, real-browser test (the slider moved in headless Chromium, the slave following and the reflex
holding at the wall) is ``tests/teleop/test_operator_browser.py`` (``make test-browser``).
"""

from __future__ import annotations

import json
import math
import urllib.error
import urllib.request

import pytest

from common.environment import constant
from common.params import ConfigError
from teleop.operator import LiveOperator, OperatorServer, parse_host_port


class _FakeSide:
    def __init__(self, x=0.0):
        self.hand_anchor = x
        self.written = []

    def set_hand_anchor(self, x):
        self.hand_anchor = x
        self.written.append(x)


def test_the_anchor_follows_the_target_at_the_operators_speed_inside_its_range():
    side = _FakeSide(0.0)
    op = LiveOperator(side, -0.5, 1.5, speed_rad_s=1.0)
    assert op.set_target(0.5) == 0.5
    for _ in range(20):                          # 0.2 s at 1 rad/s: 0.2 rad, never the whole step at once
        op.advance(0.01)
    assert op.anchor == pytest.approx(0.2, abs=1e-12) and side.hand_anchor == op.anchor
    assert max(abs(b - a) for a, b in zip(side.written, side.written[1:])) <= 0.01 + 1e-12
    for _ in range(40):
        op.advance(0.01)
    assert op.anchor == 0.5                      # arrived, and stays
    assert op.set_target(5.0) == 1.5 and op.set_target(-9.0) == -0.5     # clamped into the range
    assert op.nudge(0.25) == pytest.approx(-0.25)
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="finite"):
            op.set_target(bad)
    with pytest.raises(ConfigError, match="finite lo < hi"):
        LiveOperator(_FakeSide(), 1.0, 1.0)
    with pytest.raises(ConfigError, match="speed"):
        LiveOperator(_FakeSide(), 0.0, 1.0, speed_rad_s=0.0)


def test_host_port_parsing_names_the_problem():
    assert parse_host_port("127.0.0.1:8090") == ("127.0.0.1", 8090)
    assert parse_host_port("8091") == ("127.0.0.1", 8091)
    with pytest.raises(ConfigError, match="not a number"):
        parse_host_port("localhost:http")
    with pytest.raises(ConfigError, match="outside"):
        parse_host_port("127.0.0.1:70000")


def _master(intent=None):
    import dataclasses
    from link.process import load_scenario
    from link.scenario import BilateralScenario
    from master.side import MasterSide
    from teleop.demo import default_scenario_path
    sc = load_scenario(BilateralScenario, str(default_scenario_path()), [])
    hand = dataclasses.replace(sc.master.hand, intent=intent if intent is not None else constant(0.0))
    return sc, MasterSide(dataclasses.replace(sc.master, hand=hand), "b", sc.dt_s)


def test_the_master_feels_the_hand_spring_to_the_live_anchor():
    sc, m = _master()
    k = sc.master.hand.stiffness
    assert m.hand_force_on_device(0.0) == 0.0
    m.set_hand_anchor(0.4)
    assert m.hand_anchor == 0.4
    assert m.hand_force_on_device(0.0) == pytest.approx(k * 0.4)      # device at rest at 0: k (x_h - x)
    x0 = m.state.x
    for tick in range(2000):                                            # 0.2 s free of any peer: it moves
        m.step(tick, None)
    assert m.state.x > x0 + 0.05
    with pytest.raises(ConfigError, match="finite"):
        m.set_hand_anchor(math.nan)
    _, scripted = _master(intent=sc.master.hand.intent)
    with pytest.raises(ConfigError, match="constant"):
        scripted.set_hand_anchor(0.1)


def _req(url, body=None, raw=None):
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    req = urllib.request.Request(url, data=data, method="POST" if data is not None else "GET",
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def test_the_page_and_its_api():
    sc, m = _master()
    op = LiveOperator(m, -0.5, 1.5, speed_rad_s=1.0, force_limit=0.03, wall=1.0)
    op.peer = lambda: (0.25, 0.012, False)
    srv = OperatorServer(op, "127.0.0.1", 0)
    srv.start()
    try:
        code, page = _req(srv.url)
        assert code == 200 and 'type="range"' in page and "/state" in page and "/target" in page
        code, body = _req(srv.url + "state")
        st = json.loads(body)
        assert code == 200 and st["x_s_rad"] == 0.25 and st["f_s_nm"] == 0.012 and st["force_limit_nm"] == 0.03
        assert st["lo_rad"] == -0.5 and st["hi_rad"] == 1.5 and st["wall_rad"] == 1.0 and st["safe"] is False
        code, body = _req(srv.url + "target", {"x_rad": 0.3})
        assert code == 200 and json.loads(body) == {"target_rad": 0.3}
        code, body = _req(srv.url + "target", {"dx_rad": 0.05})
        assert code == 200 and json.loads(body)["target_rad"] == pytest.approx(0.35)
        for bad, needle in (({"x_rad": "far"}, "must be a number"), ({"x_rad": True}, "must be a number"),
                            ({"y": 1}, 'expected {"x_rad"'), ([1, 2], 'expected {"x_rad"')):
            code, body = _req(srv.url + "target", bad)
            assert code == 400 and needle in json.loads(body)["error"], (bad, body)
        code, body = _req(srv.url + "target", raw=b'{"x_rad": NaN}')
        assert code == 400 and "finite" in json.loads(body)["error"]
        code, body = _req(srv.url + "target", raw=b"{not json")
        assert code == 400 and "not JSON" in json.loads(body)["error"]
        code, body = _req(srv.url + "nowhere")
        assert code == 404
        assert op.target == pytest.approx(0.35)                 # the bad requests changed nothing
        import time
        t_end = time.monotonic() + 5.0
        while m.hand_anchor < 0.35 - 1e-9 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert m.hand_anchor == pytest.approx(0.35)            # the anchor thread moved the master's hand
    finally:
        srv.close()
    with pytest.raises(ConfigError, match="cannot listen"):
        busy = OperatorServer(LiveOperator(_FakeSide(), 0, 1), "127.0.0.1", 0)
        try:
            OperatorServer(LiveOperator(_FakeSide(), 0, 1), "127.0.0.1", busy.port)
        finally:
            busy.httpd.server_close()
