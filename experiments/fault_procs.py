"""Real-process fault cases for ``teleop faults``: the master, the slave (and the relay) as OS processes.

:func:`run_case` runs one scenario with one :class:`link.scenario.Fault` the way a user would see it:

* the slave listens on a free loopback port and the master connects to it; both read the same scenario file
  (written into the case folder, its ``[[faults]]`` included, so the processes' inline links apply the link
  faults) and share one start instant (``--start-at``), so their ticks line up;
* ``kill_master`` / ``kill_slave``: at ``at_s`` that process gets SIGKILL; ``duration_s`` later a new one is
  started with the same session, scenario and start instant (it counts its ticks from the shared start, so its
  records line up with the survivor's);
* ``kill_relay``: the sides run with ``node.placement = "relay"`` and a ``teleop-link`` relay process connected
  to both (the master listens on a second loopback port for it); the relay is SIGKILLed and restarted;
* ``netns_cut``: the slave and the master run in two network namespaces joined by a veth pair (a private
  /24 on that pair only); at ``at_s`` the master's end is set down (``ip link set DEV down``), ``duration_s``
  later up again. Needs root and ``ip``; otherwise the case is skipped with the reason;
* a link fault (``outage`` ...): nothing is done from outside, the processes' inline links apply it.

Every process writes ``summary.json`` and ``records.npz`` into its own folder (``master``, ``slave``,
``master2``...). The result carries the records as per-side pieces for :func:`experiments.faults.evaluate`.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from common.config import dump_toml, to_dict
from link.process import stop_process
from link.scenario import BilateralScenario, Fault

ROOT = Path(__file__).resolve().parents[1]
STARTUP_S = 3.5          # launch to tick 0: imports, Zenoh session, real-time setup on a loaded 2-vCPU machine
EXIT_GRACE_S = 45.0


def _free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _env(folder: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(RERUN_ANALYTICS="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        env[k] = str(folder / "xdg")
    return env


class _Procs:
    """The processes of one case; :meth:`cleanup` ends each one still running (by its own pid) and reaps it."""

    def __init__(self, env: dict):
        self.env = env
        self.procs: list[subprocess.Popen] = []
        self.logs: list = []

    def start(self, args: list[str], log: Path, prefix=()) -> subprocess.Popen:
        log.parent.mkdir(parents=True, exist_ok=True)
        fh = open(log, "w")
        self.logs.append(fh)
        p = subprocess.Popen(list(prefix) + list(args), stdout=fh, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, cwd=ROOT, env=self.env)
        self.procs.append(p)
        return p

    stop = staticmethod(stop_process)

    def cleanup(self) -> None:
        for p in self.procs:
            self.stop(p)
        for fh in self.logs:
            fh.close()
        self.logs.clear()


def _side_args(role: str, out: Path, scenario: Path, session: str, start_at: float, *, listen=(), connect=()):
    a = [sys.executable, "-m", role, "--scenario", str(scenario), "--session", session, "--out", str(out),
         "--rerun", "off", "--start-at", repr(start_at)]
    for ep in listen:
        a += ["--listen", ep]
    for ep in connect:
        a += ["--connect", ep]
    return a


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


class _Netns:
    """Two network namespaces (slave, master) joined by a veth pair on a private /24 of their own."""

    def __init__(self):
        tag = uuid.uuid4().hex[:6]
        self.ns = {"slave": f"fts{tag}", "master": f"ftm{tag}"}
        self.dev = {"slave": f"fs{tag}", "master": f"fm{tag}"}
        net = 80 + int(tag[:2], 16) % 100           # 10.<80..179>.<x>.0/24: away from the tests' 10.77.0.0/24
        sub = int(tag[2:4], 16)
        self.addr = {"slave": f"10.{net}.{sub}.1", "master": f"10.{net}.{sub}.2"}
        self.created: list[str] = []

    def setup(self) -> str | None:
        """Create everything; return None, or the reason it cannot be done here."""
        if shutil.which("ip") is None:
            return "no 'ip' command (iproute2) to create network namespaces"
        if os.geteuid() != 0:
            return "creating network namespaces needs root"
        for role in ("slave", "master"):
            r = _ip("netns", "add", self.ns[role], check=False)
            if r.returncode != 0:
                self.cleanup()
                return f"cannot create a network namespace: {r.stderr.strip()}"
            self.created.append(self.ns[role])
        try:
            _ip("link", "add", self.dev["slave"], "type", "veth", "peer", "name", self.dev["master"])
            for role in ("slave", "master"):
                _ip("link", "set", self.dev[role], "netns", self.ns[role])
                _ip("-n", self.ns[role], "addr", "add", self.addr[role] + "/24", "dev", self.dev[role])
                _ip("-n", self.ns[role], "link", "set", self.dev[role], "up")
                _ip("-n", self.ns[role], "link", "set", "lo", "up")
        except subprocess.CalledProcessError as e:
            self.cleanup()
            return f"cannot set up the namespaces' veth link: {e.stderr.strip()}"
        return None

    def prefix(self, role: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[role]]

    def link(self, role: str, up: bool) -> None:
        _ip("-n", self.ns[role], "link", "set", "dev", self.dev[role], "up" if up else "down")

    def cleanup(self) -> None:
        for ns in self.created:
            _ip("netns", "del", ns, check=False)
        self.created.clear()


def _read_piece(folder: Path, dt_s: float, n_ticks: int) -> dict | None:
    """One process's records as a piece (tick, x, f, safe, age in ticks, peer_f), shutdown tail left out."""
    try:
        with np.load(folder / "records.npz") as z:
            r = {k: z[k] for k in z.files}
    except (OSError, ValueError):
        from common.runtime.ticklog import TickLogError, read_log
        logs = sorted(folder.glob("*.ticklog"))      # a SIGKILLed process leaves its tick log, not records.npz
        try:
            r = read_log(logs[0]) if logs else None
        except TickLogError:
            r = None
        if not r or not len(r["tick"]):
            return None
    keep = r["tick"] < n_ticks
    age_ms = r["link/age_ms"][keep]
    return {"tick": r["tick"][keep].astype(np.int64), "x": r["position/true"][keep], "f": r["force/true"][keep],
            "safe": r["link/safe"][keep], "age": np.where(age_ms < 0, -1, np.round(age_ms / (dt_s * 1e3))),
            "peer_f": r["force/peer"][keep]}


def _summary(folder: Path) -> dict | None:
    import json
    try:
        return json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None


def _sleep_until(t: float) -> None:
    while True:
        d = t - time.monotonic()
        if d <= 0:
            return
        time.sleep(min(d, 0.05))


def run_case(sc: BilateralScenario, fault: Fault, folder: Path) -> dict:
    """Run one real-process fault case; returns ``{"status": "ran" | "skipped" | "failed", "reason", "pieces",
    "survivors", "processes": {name: summary figures}, "events": {name: monotonic offset from tick 0}}``."""
    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    if fault.kind == "kill_relay":
        sc = sc.replace(node=dataclasses.replace(sc.node, placement="relay"))
    scenario = folder / "scenario.toml"
    scenario.write_text(dump_toml(to_dict(sc), header=f"teleop faults: {fault.kind} case"))
    session = "f" + uuid.uuid4().hex[:10]
    procs = _Procs(_env(folder))
    netns = None
    prefix = {"slave": [], "master": []}
    if fault.kind == "netns_cut":
        netns = _Netns()
        why = netns.setup()
        if why is not None:
            return {"status": "skipped", "reason": why}
        prefix = {r: netns.prefix(r) for r in ("slave", "master")}
        ep_s = f"tcp/{netns.addr['slave']}:7447"
    else:
        ep_s = f"tcp/127.0.0.1:{_free_port()}"
    listen = {"slave": [ep_s], "master": []}
    connect = {"slave": [], "master": [ep_s]}
    relay_args = None
    if fault.kind == "kill_relay":
        ep_m = f"tcp/127.0.0.1:{_free_port()}"
        listen["master"], connect["master"] = [ep_m], []          # all traffic goes through the relay
        relay_args = [sys.executable, "-m", "link", "--scenario", str(scenario), "--session", session,
                      "--listen", f"tcp/127.0.0.1:{_free_port()}", "--connect", ep_s, "--connect", ep_m,
                      "--period-ms", "1"]
    start_at = time.monotonic() + STARTUP_S
    if relay_args is not None:
        relay_args += ["--start-at", repr(start_at)]   # relay ticks and fault windows on the sides' clock
    events: dict[str, float] = {}
    n_ticks = int(round(sc.duration_s / sc.dt_s))

    def side(role: str, name: str) -> subprocess.Popen:
        out = folder / name
        return procs.start(_side_args(role, out, scenario, session, start_at, listen=listen[role],
                                      connect=connect[role]), out / "process.log", prefix[role])

    relays = []
    try:
        p = {"slave": side("slave", "slave")}
        time.sleep(0.3)
        p["master"] = side("master", "master")
        if relay_args is not None:
            time.sleep(0.3)
            relays.append(procs.start(relay_args, folder / "relay" / "process.log"))
        _sleep_until(start_at + fault.at_s)
        for name, q in list(p.items()) + [("relay", r) for r in relays]:
            if q.poll() is not None:
                return {"status": "failed", "reason": f"the {name} process exited (code {q.returncode}) before the "
                                                      f"fault; see {folder / name / 'process.log'}"}
        events["fault"] = time.monotonic() - start_at
        if fault.kind in ("kill_master", "kill_slave"):
            role = fault.kind.split("_")[1]
            p[role].kill()
            p[role].wait(timeout=10)
            _sleep_until(start_at + fault.at_s + fault.duration_s)
            events["restart"] = time.monotonic() - start_at
            p[role + "2"] = side(role, role + "2")
        elif fault.kind == "kill_relay":
            relays[0].kill()
            relays[0].wait(timeout=10)
            _sleep_until(start_at + fault.at_s + fault.duration_s)
            events["restart"] = time.monotonic() - start_at
            relays.append(procs.start(relay_args, folder / "relay2" / "process.log"))
        elif fault.kind == "netns_cut":
            netns.link("master", up=False)
            _sleep_until(start_at + fault.at_s + fault.duration_s)
            netns.link("master", up=True)
            events["restore"] = time.monotonic() - start_at
        end = start_at + sc.duration_s + EXIT_GRACE_S
        codes = {}
        for name, q in p.items():
            if name in ("master", "slave") and fault.kind == f"kill_{name}":
                continue
            try:
                codes[name] = q.wait(timeout=max(1.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                procs.stop(q)
                codes[name] = "timeout"
        for r in relays:
            procs.stop(r)
    finally:
        procs.cleanup()
        if netns is not None:
            netns.cleanup()
    bad = {k: v for k, v in codes.items() if v != 0}
    if bad:
        return {"status": "failed", "reason": "exit codes " + ", ".join(f"{k} {v}" for k, v in bad.items())
                + f"; logs in {folder}", "events": events}
    pieces = {"m": [], "s": []}
    processes = {}
    for name in ("master", "master2", "slave", "slave2"):
        piece = _read_piece(folder / name, sc.dt_s, n_ticks)
        if piece is not None:
            pieces[name[0]].append(piece)
        summ = _summary(folder / name)
        if summ is not None:
            processes[name] = {"deadline_miss_ratio": summ.get("deadline_miss_ratio"),
                               "messages_received": summ.get("messages_received"),
                               "safe_state_entries": summ.get("safe_state_entries"),
                               "epoch_changes": (summ.get("receiver") or {}).get("epoch_changes"),
                               "inline_link": summ.get("inline_link")}
    if not pieces["m"] or not pieces["s"]:
        return {"status": "failed", "reason": f"records missing in {folder}", "events": events}
    from experiments.faults import survivors_of
    survivors = survivors_of(fault)
    extra = {}
    if fault.kind == "kill_slave":
        extra["master_rendered_force_after_fade"] = _rendered_after_fade(pieces["m"][0], sc, fault)
    return {"status": "ran", "pieces": pieces, "survivors": survivors, "processes": processes, "events": events,
            **extra}


def _rendered_after_fade(master: dict, sc: BilateralScenario, fault: Fault) -> float | None:
    """Largest |force the master renders from its peer| (over the limit) from the safe-state entry plus the
    fade time to the restart: 0 when the master noticed the dead slave and renders no force."""
    dt = sc.dt_s
    tick, safe, pf = master["tick"], master["safe"], master["peer_f"]
    t0 = int(round(fault.at_s / dt))
    rise = np.flatnonzero((safe[1:] > 0.5) & (safe[:-1] < 0.5) & (tick[1:] >= t0)) + 1
    if not rise.size:
        return None
    a = tick[rise[0]] + int(round(sc.node.fade_ms * 1e-3 / dt))
    b = int(round((fault.at_s + fault.duration_s) / dt))
    w = (tick >= a) & (tick < b)
    return float(np.max(np.abs(pf[w]))) / sc.slave.force_limit if w.any() else None
