"""``teleop demo`` (``make demo``): master and slave as two OS processes on loopback over real Zenoh.

Runs the demo scenario (``experiments/scenarios/demo.toml``: the operator pushes the slave into a wall under
the force-hybrid reflex, 20 ms one-way delay and 1 % loss each way, 15 s), with telemetry saved as Rerun
recordings (or streamed to a viewer it spawns when a display and the viewer are available), then prints one
summary of both sides and ``run folder: PATH``.

The two processes share a start instant on CLOCK_MONOTONIC, so their ticks line up and the bilateral metrics
can be computed from both sides' records after the run (``PATH/metrics.json``).

Emergency stop from the demo's terminal: when stdin is a terminal, ``e`` stops both sides at once (the slave
holds, the master fades its force out; :mod:`link.estop`) and ``c`` clears the stop (both ramp back in); each
key press is sent as ``teleop estop`` would send it and acknowledged on the terminal. When stdin is not a
terminal (a pipe, /dev/null, CI) no key is read and nothing waits for one. Both sides' ``summary.json`` list the
stop and clear events (``estop.events``: tick, kind, source, latency) and the summary printed at the end
repeats them.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from importlib import resources
from pathlib import Path

import numpy as np

from common.params import ConfigError
from common.runtime.recorder import view_command
from teleop.keys import KeyControl
from teleop.metrics import FORCE_LIMIT_FACTOR, WORKSPACE_MARGIN  # noqa: F401  (one rule for the demo and teleop metrics)
from teleop.metrics import safety_faults as _safety_faults


def default_scenario_path() -> Path:
    return Path(str(resources.files("experiments") / "scenarios" / "demo.toml"))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _viewer_binary() -> str | None:
    """The rerun viewer: rerun-sdk's bundled binary (found without PATH: ``make demo`` runs without
    ``.venv/bin`` on it), else ``rerun`` on PATH."""
    from common.runtime.recorder import _find_viewer
    return _find_viewer()


def _viewer_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and _viewer_binary() is not None


#: how long the web viewer may take to listen, s (5-8 s seen on a loaded 2-core machine)
SERVE_START_TIMEOUT_S = 30.0


class WebViewer:
    """``--rerun serve``: the bundled viewer as a Rerun relay with its web viewer, on loopback
    (``rerun --serve-web --bind 127.0.0.1``): both sides stream into it live (``--rerun connect=URL``) as one
    recording, and a browser on ``url`` shows them. Started before the sides, stopped after the report (on a
    terminal, once the user presses Enter)."""

    def __init__(self, out: Path) -> None:
        exe = _viewer_binary()
        if exe is None:
            raise ConfigError("--rerun serve: no rerun viewer binary (rerun-sdk's rerun_cli/rerun, or rerun on PATH)")
        self.grpc_port, self.web_port = _free_port(), _free_port()
        self.log_path = out / "viewer.log"
        env = dict(os.environ, RERUN_ANALYTICS="0")
        with open(self.log_path, "w") as log:
            self.proc = subprocess.Popen(
                [exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(self.grpc_port), "--web-viewer-port",
                 str(self.web_port), "--server-memory-limit", "25%"],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        from urllib.parse import quote
        self.grpc_url = f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"
        self.url = f"http://127.0.0.1:{self.web_port}/?url={quote(self.grpc_url, safe='')}"
        self._wait()

    def _wait(self) -> None:
        end = time.monotonic() + SERVE_START_TIMEOUT_S
        pending = {self.grpc_port, self.web_port}
        while pending:
            if self.proc.poll() is not None:
                raise ConfigError(f"--rerun serve: the viewer exited ({self.proc.returncode}) while starting; "
                                  f"see {self.log_path}")
            for port in list(pending):
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                    pending.discard(port)
                except OSError:
                    pass
            if pending and time.monotonic() > end:
                self.stop()
                raise ConfigError(f"--rerun serve: the viewer did not listen on 127.0.0.1:{sorted(pending)} "
                                  f"within {SERVE_START_TIMEOUT_S:g} s; see {self.log_path}")
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


#: the live operator's page (teleop demo --operator web): its default port, and the run time when none is given
OPERATOR_PORT = 8090
OPERATOR_DURATION_S = 300.0
#: the demo's keys for the live operator: nudge the hand's target by this much (rad)
OPERATOR_NUDGE_RAD = 0.05


def _post_nudge(url: str, dx: float) -> None:
    import urllib.request
    req = urllib.request.Request(url + "target", data=json.dumps({"dx_rad": dx}).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=2.0) as r:
        r.read()


def run_demo(out: Path | None = None, scenario: str | None = None, overrides=(), duration_s: float | None = None,
             rerun: str | None = None, extra_args=(), timeout_s: float | None = None, quiet: bool = False,
             secure: str | None = None, operator: str = "script", operator_port: int | None = None) -> int:
    """Run the demo; ``timeout_s`` (default: the run's duration + the sides' 60 s wait for each other + 60 s
    for start-up and shutdown on a loaded machine) is when the sides are stopped if they are still running."""
    if secure:      # the secure profile (docs/security.md): check it for both roles before starting anything
        from link.secure import load_profile
        for r in ("slave", "master"):
            load_profile(secure, r)
        extra_args = ["--secure", str(secure), *extra_args]
    # check every input before anything is created or started (one clear error, exit 2 from the CLI)
    from link.process import load_scenario
    from link.scenario import BilateralScenario
    scenario = scenario or str(default_scenario_path())
    sc = load_scenario(BilateralScenario, scenario, overrides)
    if duration_s is not None and not (duration_s > 0 and math.isfinite(duration_s)):
        raise ConfigError(f"--duration-s: must be a positive number of seconds, got {duration_s!r}")
    if rerun is not None and rerun not in ("spawn", "save", "off", "serve"):
        raise ConfigError(f"--rerun: expected spawn, serve, save or off, got {rerun!r}")
    if operator not in ("script", "web"):
        raise ConfigError(f"--operator: expected script or web, got {operator!r}")
    master_args: list[str] = []
    operator_url = None
    if operator == "web":
        port = OPERATOR_PORT if operator_port is None else int(operator_port)
        if not 0 < port < 65536:
            raise ConfigError(f"--operator-port: {port} is outside 1..65535")
        import socket
        with socket.socket() as probe:      # taken: one clear error now, not a master that exits later
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind(("127.0.0.1", port))
            except OSError as e:
                raise ConfigError(f"--operator-port {port}: 127.0.0.1:{port} is taken ({e.strerror or e}); give "
                                  f"another with --operator-port") from None
        master_args = ["--operator-http", f"127.0.0.1:{port}"]
        operator_url = f"http://127.0.0.1:{port}/"
        if duration_s is None:
            duration_s = OPERATOR_DURATION_S
    elif operator_port is not None:
        raise ConfigError("--operator-port: needs --operator web")
    if timeout_s is None:     # a fixed 150 s cut every run longer than about 90 s short (found by the campaign)
        timeout_s = (duration_s if duration_s is not None else sc.duration_s) + 60.0 + 60.0
    del sc
    out = Path(out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    rec_id = f"teleop-demo-{uuid.uuid4().hex[:8]}"
    session = f"demo{uuid.uuid4().hex[:8]}"
    ready_at = time.monotonic() + 1.0      # the slave listens by then; the sides agree on tick 0 themselves
    if rerun is None:
        rerun = "spawn" if _viewer_available() else "save"
    common = ["--scenario", scenario, "--session", session, "--recording-id", rec_id]
    for o in overrides:
        common += ["--set", o]
    if duration_s is not None:
        common += ["--duration-s", repr(duration_s)]
    common += list(extra_args)
    web = WebViewer(out) if rerun == "serve" else None
    if web is not None and not quiet:
        print(f"demo: live view in a browser: {web.url}", flush=True)
        print(f"demo: (from another machine: ssh -L {web.web_port}:127.0.0.1:{web.web_port} -L "
              f"{web.grpc_port}:127.0.0.1:{web.grpc_port} THIS_HOST, then open the same URL)", flush=True)
    if operator_url is not None and not quiet:
        print(f"demo: a person at the controls: open {operator_url} (a slider moves the operator's hand; from "
              f"another machine: ssh -L {operator_url.rsplit(':', 1)[1].strip('/')}:127.0.0.1:"
              f"{operator_url.rsplit(':', 1)[1].strip('/')} THIS_HOST); in this terminal [ and ] nudge it by "
              f"{OPERATOR_NUDGE_RAD * 1e3:.0f} mrad", flush=True)
    try:
        return _run_sides(out, duration_s, rerun, web, common, endpoint, session, secure, ready_at,
                          timeout_s, quiet, master_args, operator_url)
    finally:
        if web is not None:
            web.stop()


def _run_sides(out, duration_s, rerun, web, common, endpoint, session, secure, ready_at, timeout_s,
               quiet, master_args=(), operator_url=None) -> int:
    procs = {}
    logs = {}
    for role in ("slave", "master"):
        (out / role).mkdir(exist_ok=True)
        side_rerun = (f"save={out / role / (role + '.rrd')}" if rerun == "save" else
                      f"connect={web.grpc_url}" if web is not None else rerun)
        args = [sys.executable, "-m", role, *common, "--out", str(out / role), "--rerun", side_rerun]
        args += ["--listen", endpoint] if role == "slave" else ["--connect", endpoint, *master_args]
        logs[role] = open(out / role / "process.log", "w")
        procs[role] = subprocess.Popen(args, stdout=logs[role], stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        if role == "slave":
            time.sleep(0.3)
    if not quiet:
        print(f"demo: session {session}: slave pid {procs['slave'].pid} listening on {endpoint}, master pid "
              f"{procs['master'].pid} connected to it; they agree on tick 0 over the link, then run "
              f"{duration_s or 'the scenario duration'} s (Ctrl-C stops both)", flush=True)
        sec = f" --secure {secure}" if secure else ""
        print(f"demo: emergency stop from another terminal: teleop estop --session {session} --connect {endpoint}"
              f"{sec}   (clear: add --clear)", flush=True)
        from link.estop import stop_command     # a shell builtin: no process to start on a loaded machine
        print(f"demo: instant stop from any open shell (no process start): {stop_command(session)}   (clear: "
              f"teleop estop --clear --session {session}{sec}, which removes that file)", flush=True)
    extra = ({"[": lambda: _post_nudge(operator_url, -OPERATOR_NUDGE_RAD),
              "]": lambda: _post_nudge(operator_url, OPERATOR_NUDGE_RAD)} if operator_url else None)
    keys = KeyControl.open(session, endpoint, secure, ready_at=ready_at, quiet=quiet, extra_keys=extra,
                           extra_help=", [ and ] to move the hand" if extra else "")
    interrupted: list = []
    try:
        rc = _wait(procs, timeout_s, keys.poll if keys is not None else time.sleep, interrupted)
    finally:
        if keys is not None:
            keys.close()
    for f in logs.values():
        f.close()
    code = _report(out, procs, rc, quiet, interrupted=bool(interrupted))
    if web is not None and not quiet and not interrupted and sys.stdin.isatty():
        print(f"demo: the viewer keeps serving the run at {web.url}; press Enter (or Ctrl-C) to stop it",
              flush=True)
        try:
            sys.stdin.readline()
        except KeyboardInterrupt:
            pass
    return code


#: after Ctrl-C, how long the sides may take to stop and write their summaries before they are terminated, s
INTERRUPT_GRACE_S = 30.0


def _wait(procs: dict, timeout_s: float, pause=time.sleep, interrupted: list | None = None) -> dict:
    """Wait for both sides; Ctrl-C interrupts both (SIGINT: they enter their safe state and flush) and is noted
    in ``interrupted``."""
    interrupted = [] if interrupted is None else interrupted
    end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < end and any(p.poll() is None for p in procs.values()):
            pause(0.1)
    except KeyboardInterrupt:
        interrupted.append(True)
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        # they stop through their safe state and write their summaries: give them the time a loaded host
        # needs (a master SIGTERMed at once after the SIGINT, then killed 10 s later, left no summary beside
        # a browser viewing the demo)
        end = time.monotonic() + INTERRUPT_GRACE_S
        while time.monotonic() < end and any(p.poll() is None for p in procs.values()):
            time.sleep(0.05)
    for p in procs.values():
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + 10
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    return {r: p.returncode for r, p in procs.items()}


def merged_records(out: Path, dt_s: float = 1e-4, n_ticks: int | None = None) -> dict | None:
    """A demo folder's two sides' records aligned by tick (:func:`teleop.metrics.merged_records`)."""
    from teleop.metrics import merged_records as merged
    return merged(Path(out) / "master", Path(out) / "slave", dt_s, n_ticks)


def _report(out: Path, procs: dict, rc: dict, quiet: bool, interrupted: bool = False) -> int:
    sums = {}
    for role in ("master", "slave"):
        try:
            sums[role] = json.loads((out / role / "summary.json").read_text())
        except (OSError, ValueError):
            sums[role] = None
    metrics = None
    from common.config import load_toml, merge
    from experiments.lockstep import metrics as bilateral_metrics
    from link.scenario import BilateralScenario
    try:
        sc = merge(BilateralScenario(), load_toml(out / "slave" / "scenario.toml"))
        ran = min(int(sums[r]["ticks_planned"]) for r in ("master", "slave")) if all(sums.values()) else None
        rec = merged_records(out, sc.dt_s, ran)
    except Exception:
        sc, rec = None, None
    faults = {r: list((sums.get(r) or {}).get("faults") or ([] if sums.get(r) else ["no summary.json"]))
              for r in ("master", "slave")}
    if interrupted:
        faults["demo"] = ["interrupted by Ctrl-C: metrics cover the part that ran and are not judged"]
    if rec is not None:
        try:
            metrics, units = bilateral_metrics(sc, rec)
            if interrupted:
                metrics["stable"] = None
            (out / "metrics.json").write_text(json.dumps({"metrics": metrics, "units": units, "faults": faults,
                                                          "interrupted": interrupted}, indent=2, default=str))
        except Exception as e:  # a report problem must not hide the run
            metrics = {"error": str(e)}
    safety = _safety_faults(sc, rec, metrics) if (metrics and "error" not in metrics and not interrupted) else []
    if metrics and metrics.get("stable") is False and not interrupted:
        faults["slave"] = faults["slave"] + ["the bilateral verdict calls the run unstable (metrics.json)"]
    if safety:
        faults["slave"] = faults["slave"] + safety
        try:            # metrics.json carries them too
            mj = json.loads((out / "metrics.json").read_text())
            mj["faults"] = faults
            mj["safety_violations"] = safety
            (out / "metrics.json").write_text(json.dumps(mj, indent=2, default=str))
        except (OSError, ValueError):
            pass
    if not quiet:
        print("")
        print(f"{'':28}{'master':>18}{'slave':>18}")
        for label, key in (("pid", "pid"), ("zenoh id", "zenoh_id"), ("messages sent", "messages_sent"),
                           ("messages received", "messages_received"), ("rejected", "messages_rejected"),
                           ("lost (sequence gaps)", "messages_lost"), ("deadline-miss ratio", "deadline_miss_ratio"),
                           ("ticks run", "ticks_run"), ("ticks logged", "ticks_logged"),
                           ("first tick (late start)", "first_tick"), ("safe-state entries", "safe_state_entries")):
            row = []
            for role in ("master", "slave"):
                v = (sums.get(role) or {}).get(key, "-")
                if isinstance(v, float):
                    v = f"{v:.4f}"
                row.append(str(v)[:16])
            print(f"{label:28}{row[0]:>18}{row[1]:>18}")
        for role in ("master", "slave"):
            age = ((sums.get(role) or {}).get("one_way_age_ms") or {})
            if age.get("p50") is not None:
                print(f"{role} one-way age of received data: p50 {age['p50']:.2f} ms, p99 {age['p99']:.2f} ms")
        for role in ("master", "slave"):
            events = (((sums.get(role) or {}).get("estop") or {}).get("events")) or []
            if events:
                print(f"{role} emergency stop: " + ", ".join(
                    f"{e['kind']} at tick {e['tick']} ({e['source']}"
                    + (f", {e['latency_ms']:.2f} ms after the command" if e.get("latency_ms") is not None else "")
                    + ")" for e in events))
        for role, lines in faults.items():
            for line in lines:
                print(f"FAULT {role}: {line}")
        if not any(faults.values()):
            print("faults: none (every tick logged, no late start, no safe state beyond the soft start)")
        if metrics and "error" not in metrics:
            print(f"bilateral (true signals, both sides aligned by tick): RMS position error "
                  f"{metrics['rms_position_error'] * 1e3:.2f} mrad, RMS force error {metrics['rms_force_error'] * 1e3:.2f}"
                  f" mN·m, peak slave force {metrics['peak_slave_force'] * 1e3:.2f} mN·m (limit "
                  f"{metrics['force_limit'] * 1e3:.1f}), steady contact {metrics['steady_contact_force'] * 1e3:.2f} mN·m,"
                  f" stable {metrics['stable']}")
        rrds = sorted(str(p) for p in out.rglob("*.rrd"))
        if rrds:
            print("Rerun recordings (open both together: " + view_command(rrds) + ")")
        print(f"exit codes: master {rc.get('master')}, slave {rc.get('slave')}")
        print(f"run folder: {out}")
    if interrupted:
        return 130
    if safety:
        if not quiet:
            print(f"demo: error: the slave broke a safety limit ({safety[0]})")
        return 5
    ok = all(v == 0 for v in rc.values()) and all(sums.values())
    return 0 if ok else 1

