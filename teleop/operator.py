"""A person at the controls: the master's hand moved live from a web page (or the demo's keys).

The hand model stays what the scripted operator uses (a spring and damper from the hand's anchor to the master
device, ``master.hand.stiffness`` / ``damping``); what a person drives is the anchor: where the hand wants the
master to be. :class:`LiveOperator` moves the anchor toward the person's target no faster than
``speed_rad_s`` (a slider dragged across its range is a hand moving at a human speed, not a step of the
spring), inside ``[lo, hi]``, on a thread of its own every 10 ms, writing the master's packed hand intent in
place (:meth:`master.side.MasterSide.set_hand_anchor`); the compiled tick reads it the next tick.

:class:`OperatorServer` serves the page and its API on a local HTTP port (``teleop-master --operator-http
HOST:PORT``, ``teleop demo --operator web``):

* ``GET /``: the page: a slider for the hand's target, and live plots of the positions (target, anchor,
  master, slave as received, the wall) and forces (felt on the hand, the slave's contact force as received,
  the slave's force limit);
* ``GET /state``: those values now, as JSON (``t_s``, ``target_rad``, ``anchor_rad``, ``x_m_rad``,
  ``x_s_rad``, ``f_felt_nm``, ``f_s_nm``, ``force_limit_nm``, ``wall_rad``, ``safe``, ``lo_rad``, ``hi_rad``);
* ``POST /target`` with ``{"x_rad": NUMBER}`` (or ``{"dx_rad": NUMBER}``, a nudge): sets the target, clamped
  into ``[lo, hi]``; answers ``{"target_rad": ...}``, or status 400 with ``{"error": "..."}`` naming the
  problem (not JSON, not a number, not finite, no such key).

The loop never waits for these threads, but they share Python's interpreter lock with it: a thread preempted
while it holds the lock stalls the loop until it runs again. Measured beside the load harness (3x, a viewer,
the browser): with the threads at normal priority the master spent 21.8 s of a 22.5 s run in its overload
safe state (11.9 % of ticks missed) and the slave never followed the slider. So (unless the side runs with
``--no-realtime``) both threads run under SCHED_FIFO ``priority`` (81: above the loops, below the e-stop's
90), where nothing on the machine preempts them while they hold the lock, and their work is bounded: one
request at a time, at most one per ``MIN_REQUEST_S``, a 10 ms anchor step of a few microseconds.
"""

from __future__ import annotations

import json
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Callable

from common.params import ConfigError

#: how often the anchor moves toward the target (s)
STEP_S = 0.01
#: the default: the demo scenario's slave velocity limit (2 rad/s) halved, so the slave keeps up
DEFAULT_SPEED_RAD_S = 1.0
#: SCHED_FIFO priority of the page's threads: above the control loops (80), below the e-stop (90); see above
PRIORITY = 81
#: the server answers at most one request per this long (s): a page polls at 20 Hz; a flood cannot hold the
#: interpreter lock for longer than a request's own handling
MIN_REQUEST_S = 0.01


def _realtime_thread(priority: int | None) -> str | None:
    """The calling thread under SCHED_FIFO ``priority`` (None: leave it); a warning when not permitted."""
    if priority is None:
        return None
    from teleop.estop import raise_priority
    return raise_priority(priority, "the operator page's threads may then stall the master's loop under load")


def parse_host_port(text: str, flag: str = "--operator-http") -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT``, on 127.0.0.1) -> (host, port); ConfigError naming the problem."""
    host, sep, port_s = str(text).rpartition(":")
    if not sep:
        host, port_s = "127.0.0.1", str(text)
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"{flag} {text}: the port {port_s!r} is not a number (give HOST:PORT, e.g. "
                          f"127.0.0.1:8090)") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"{flag} {text}: port {port} is outside 0..65535")
    return host, port


class LiveOperator:
    """The hand's anchor, moved toward a person's target (module docstring). ``side``: the master side (its
    :meth:`set_hand_anchor`); ``peer``: a function returning ``(x_s, f_s, safe)`` as the master sees the
    slave, or None before the node exists."""

    def __init__(self, side, lo: float, hi: float, speed_rad_s: float = DEFAULT_SPEED_RAD_S,
                 force_limit: float | None = None, wall: float | None = None,
                 clock: Callable[[], float] | None = None):
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigError(f"operator range [{lo}, {hi}]: needs finite lo < hi")
        if not (speed_rad_s > 0 and math.isfinite(speed_rad_s)):
            raise ConfigError(f"operator speed: must be a positive number of rad/s, got {speed_rad_s!r}")
        self.side = side
        self.lo, self.hi = float(lo), float(hi)
        self.speed = float(speed_rad_s)
        self.force_limit = force_limit
        self.wall = wall
        self.anchor = min(max(side.hand_anchor, self.lo), self.hi)
        side.set_hand_anchor(self.anchor)
        self.target = self.anchor
        self.peer: Callable[[], tuple[float, float, bool]] | None = None
        self.tick: Callable[[], int] | None = None
        self.targets_set = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._clock = clock or time.monotonic
        self._thread: threading.Thread | None = None
        self.priority: int | None = None
        self.warnings: list[str] = []

    def set_target(self, x: float) -> float:
        x = float(x)
        if not math.isfinite(x):
            raise ValueError(f"the target must be a finite number of rad, got {x!r}")
        with self._lock:
            self.target = min(max(x, self.lo), self.hi)
            self.targets_set += 1
            return self.target

    def nudge(self, dx: float) -> float:
        dx = float(dx)
        if not math.isfinite(dx):
            raise ValueError(f"the nudge must be a finite number of rad, got {dx!r}")
        with self._lock:
            base = self.target
        return self.set_target(base + dx)

    def advance(self, dt_s: float) -> float:
        """Move the anchor toward the target by at most ``speed * dt_s`` and write it to the master."""
        with self._lock:
            target = self.target
        step = self.speed * dt_s
        d = target - self.anchor
        self.anchor = target if abs(d) <= step else self.anchor + math.copysign(step, d)
        self.side.set_hand_anchor(self.anchor)
        return self.anchor

    def start(self) -> None:
        def loop():
            w = _realtime_thread(self.priority)
            if w:
                self.warnings.append(w)
            last = self._clock()
            while not self._stop.wait(STEP_S):
                now = self._clock()
                self.advance(min(now - last, 0.1))      # a late wake-up never becomes a jump
                last = now
        self._thread = threading.Thread(target=loop, name="operator-anchor", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    def state(self) -> dict:
        side = self.side
        k = self.tick() if self.tick is not None else 0
        t = k * side.dt
        xs, fs, safe = self.peer() if self.peer is not None else (float("nan"), float("nan"), True)
        with self._lock:
            target = self.target

        def num(v):
            return float(v) if v is not None and math.isfinite(v) else None
        return {"t_s": t, "target_rad": target, "anchor_rad": self.anchor, "x_m_rad": num(side.state.x),
                "x_s_rad": num(xs), "f_felt_nm": num(side.true_force(t)), "f_s_nm": num(fs),
                "force_limit_nm": num(self.force_limit), "wall_rad": num(self.wall), "safe": bool(safe),
                "lo_rad": self.lo, "hi_rad": self.hi, "speed_rad_s": self.speed}


class OperatorServer:
    """The page and its API for a :class:`LiveOperator` on ``host:port`` (port 0: any free one; ``url``)."""

    def __init__(self, operator: LiveOperator, host: str = "127.0.0.1", port: int = 8090,
                 priority: int | None = None):
        self.operator = operator
        self.priority = operator.priority = priority
        handler = _handler(operator)
        try:
            self.httpd = HTTPServer((host, port), handler)      # one request at a time (module docstring)
        except OSError as e:
            raise ConfigError(f"--operator-http {host}:{port}: cannot listen there: {e.strerror or e}") from None
        self.host, self.port = host, self.httpd.server_address[1]
        self.url = f"http://{host}:{self.port}/"

        def serve():
            w = _realtime_thread(self.priority)
            if w:
                operator.warnings.append(w)
            self.httpd.serve_forever(poll_interval=0.2)
        self._thread = threading.Thread(target=serve, name="operator-http", daemon=True)

    @property
    def warnings(self) -> list[str]:
        return self.operator.warnings

    def start(self) -> None:
        self.operator.start()
        self._thread.start()

    def close(self) -> None:
        self.operator.close()
        self.httpd.shutdown()
        self.httpd.server_close()


def _handler(op: LiveOperator):
    last = [0.0]

    class Handler(BaseHTTPRequestHandler):
        server_version = "teleop-operator"

        def log_message(self, fmt, *args):      # no line per request on the side's console
            pass

        def handle_one_request(self):
            wait = MIN_REQUEST_S - (time.monotonic() - last[0])
            if wait > 0:
                time.sleep(wait)                # releases the interpreter lock: the loop runs meanwhile
            try:
                super().handle_one_request()
            finally:
                last[0] = time.monotonic()

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, code: int, obj: dict) -> None:
            self._send(code, json.dumps(obj).encode(), "application/json")

        def do_GET(self):
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._send(200, PAGE.encode(), "text/html; charset=utf-8")
            elif path == "/state":
                self._json(200, op.state())
            else:
                self._json(404, {"error": f"no such page {path!r} (the page is /, its API /state and "
                                          f"POST /target)"})

        def do_POST(self):
            if self.path.split("?", 1)[0] != "/target":
                self._json(404, {"error": f"POST {self.path!r}: the only command is POST /target"})
                return
            try:
                n = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                n = -1
            if not 0 <= n <= 4096:
                self._json(400, {"error": "POST /target: a body of at most 4096 bytes is expected"})
                return
            raw = self.rfile.read(n)
            try:
                body = json.loads(raw.decode("utf-8") or "null")
            except (UnicodeDecodeError, ValueError) as e:
                self._json(400, {"error": f"POST /target: the body is not JSON ({e})"})
                return
            if not isinstance(body, dict) or not ({"x_rad", "dx_rad"} & set(body)):
                self._json(400, {"error": 'POST /target: expected {"x_rad": NUMBER} or {"dx_rad": NUMBER}'})
                return
            key = "x_rad" if "x_rad" in body else "dx_rad"
            v = body[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self._json(400, {"error": f"POST /target: {key} must be a number, got {json.dumps(v)}"})
                return
            try:
                t = op.set_target(v) if key == "x_rad" else op.nudge(v)
            except ValueError as e:
                self._json(400, {"error": f"POST /target: {e}"})
                return
            self._json(200, {"target_rad": t})

    return Handler


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>teleop: master hand</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body{font:14px system-ui,sans-serif;margin:16px;max-width:980px;color:#222}
 h1{font-size:18px;margin:0 0 4px} .hint{color:#666;margin:0 0 12px}
 #slider{width:100%} .row{display:flex;gap:18px;flex-wrap:wrap;margin:8px 0}
 .v{font-variant-numeric:tabular-nums} .k{color:#666} canvas{width:100%;height:220px;border:1px solid #ddd}
 .safe{color:#b00;font-weight:600} .legend span{margin-right:14px} .sw{display:inline-block;width:14px;height:3px;vertical-align:middle;margin-right:4px}
</style></head><body>
<h1>Master hand: drag to move the operator's hand</h1>
<p class="hint">The slider sets where your hand pulls the master (a spring and damper from it, as the scripted
operator); the slave follows over the link and its reflex limits the contact force at the wall.
Arrow keys nudge it by 10 mrad (shift: 100 mrad).</p>
<input id="slider" type="range" step="0.001" aria-label="hand target (rad)">
<div class="row">
 <div><span class="k">target</span> <span id="target" class="v">-</span> rad</div>
 <div><span class="k">master</span> <span id="xm" class="v">-</span> rad</div>
 <div><span class="k">slave</span> <span id="xs" class="v">-</span> rad</div>
 <div><span class="k">on your hand</span> <span id="ff" class="v">-</span> mN&middot;m</div>
 <div><span class="k">slave contact</span> <span id="fs" class="v">-</span> mN&middot;m
   (limit <span id="fl" class="v">-</span>)</div>
 <div id="status" class="v"></div>
</div>
<div class="legend"><span><i class="sw" style="background:#999"></i>target</span><span><i class="sw" style="background:#1f77b4"></i>master</span>
<span><i class="sw" style="background:#ff7f0e"></i>slave</span><span><i class="sw" style="background:#2ca02c"></i>wall / limit</span></div>
<canvas id="pos" width="960" height="220" aria-label="positions"></canvas>
<div class="legend"><span><i class="sw" style="background:#1f77b4"></i>master's force on your hand (negative: pushes it back)</span>
<span><i class="sw" style="background:#ff7f0e"></i>slave contact force</span><span><i class="sw" style="background:#2ca02c"></i>+- limit</span></div>
<canvas id="frc" width="960" height="220" aria-label="forces"></canvas>
<script>
const S = document.getElementById('slider'), N = 300;       // 300 samples at 20 Hz: the last 15 s
const hist = [];
let first = true, sending = null, pending = null;
function post(body){ return fetch('/target',{method:'POST',headers:{'Content-Type':'application/json'},body:JSON.stringify(body)}); }
function send(x){ pending = x; if (sending) return;
  sending = post({x_rad:x}).finally(()=>{ sending=null; if (pending!==x) send(pending); }); }
S.addEventListener('input', ()=>send(parseFloat(S.value)));
document.addEventListener('keydown', e=>{ if(e.target===S) return;
  const d = e.key==='ArrowRight'||e.key==='ArrowUp' ? 1 : e.key==='ArrowLeft'||e.key==='ArrowDown' ? -1 : 0;
  if (d){ e.preventDefault(); post({dx_rad: d*(e.shiftKey?0.1:0.01)}); } });
function fmt(v,s,d){ return v===null||v===undefined ? '-' : (v*s).toFixed(d); }
function draw(id, series, lines, unit){
  const c=document.getElementById(id), g=c.getContext('2d'), W=c.width, H=c.height;
  g.clearRect(0,0,W,H); let lo=Infinity, hi=-Infinity;
  for (const [k] of series) for (const h of hist){ const v=h[k]; if(v!==null){lo=Math.min(lo,v);hi=Math.max(hi,v);} }
  for (const v of lines) if (v!==null){lo=Math.min(lo,v);hi=Math.max(hi,v);}
  if (!isFinite(lo)) return; const pad=0.08*(hi-lo||1); lo-=pad; hi+=pad;
  const y=v=>H-(v-lo)/(hi-lo)*H, x=i=>i/(N-1)*W;
  g.strokeStyle='#2ca02c'; g.setLineDash([5,4]);
  for (const v of lines) if (v!==null){ g.beginPath(); g.moveTo(0,y(v)); g.lineTo(W,y(v)); g.stroke(); }
  g.setLineDash([]); g.lineWidth=2;
  for (const [k,col] of series){ g.strokeStyle=col; g.beginPath(); let on=false;
    hist.forEach((h,i)=>{ const v=h[k]; if(v===null){on=false;return;} if(on) g.lineTo(x(i),y(v)); else {g.moveTo(x(i),y(v)); on=true;} });
    g.stroke(); }
  g.fillStyle='#666'; g.fillText(hi.toFixed(3)+' '+unit,4,12); g.fillText(lo.toFixed(3)+' '+unit,4,H-4);
}
async function tick(){
  try {
    const s = await (await fetch('/state',{cache:'no-store'})).json();
    if (first){ S.min=s.lo_rad; S.max=s.hi_rad; S.value=s.target_rad; first=false; }
    hist.push(s); if (hist.length>N) hist.shift();
    document.getElementById('target').textContent=fmt(s.target_rad,1,3);
    document.getElementById('xm').textContent=fmt(s.x_m_rad,1,3);
    document.getElementById('xs').textContent=fmt(s.x_s_rad,1,3);
    document.getElementById('ff').textContent=fmt(s.f_felt_nm,1e3,1);
    document.getElementById('fs').textContent=fmt(s.f_s_nm,1e3,1);
    document.getElementById('fl').textContent=fmt(s.force_limit_nm,1e3,1);
    const st=document.getElementById('status'); st.textContent = s.safe ? 'safe state (no live peer data)' : 't = '+s.t_s.toFixed(1)+' s';
    st.className = s.safe ? 'safe' : 'v';
    const lim = s.force_limit_nm;
    draw('pos', [['target_rad','#999'],['x_m_rad','#1f77b4'],['x_s_rad','#ff7f0e']], [s.wall_rad], 'rad');
    draw('frc', [['f_felt_nm','#1f77b4'],['f_s_nm','#ff7f0e']], lim===null?[]:[lim,-lim], 'N·m');
  } catch(e) { document.getElementById('status').textContent='the master is not answering'; }
  setTimeout(tick, 50);
}
tick();
</script></body></html>
"""
