"""The issue-9 acceptance campaign: N demo runs as a user runs them, on a loaded host with a live viewer beside them.

Each run is ``python -m teleop.cli demo --duration-s D --rerun spawn --out FOLDER`` (the ``teleop`` command line, its
own run folder), started from ``--root`` (default: this tree) as the current directory, so that tree's packages
are the ones imported (checked before the campaign: ``teleop.__file__`` and the other packages' files must lie
under it; each side's ``summary.json`` records the commit it ran). Beside each run:

* **the load harness** (:class:`teleop.load.LoadHarness`, ``--load`` workers per CPU, default 3: 6 busy workers
  on 2 CPUs at nice 0), started before the viewer and stopped after the demo has exited; its report (run queue,
  load average, the workers' CPU) goes into the run's record, with ``/proc/loadavg`` sampled every 2 s while the
  demo runs;
* **a live Rerun viewer** (``--viewer headless``): the native viewer binary rerun-sdk ships, headless on loopback
  (``../shared/RECIPES.md``: ``rerun --headless --bind 127.0.0.1 --port 9876 --hide-welcome-screen``; it still
  ingests and draws, offscreen, on Mesa's llvmpipe), a fresh one per run. ``teleop demo`` offers only
  ``--rerun spawn|save|off`` (no ``connect=URL``), and a side's ``spawn`` only spawns when a display is set; so
  the viewer listens on the port ``spawn`` uses (9876), the demo gets ``DISPLAY`` set to a dummy value, and
  rerun's ``spawn`` finds the running viewer on that port and streams into it (no new process: the user with a
  viewer already open). Each side's ``summary.json`` says which sink it really used (``rerun.telemetry.rerun_mode``;
  a run whose side fell back to saving is marked); after the run the viewer's state (recordings, the timeline
  range it received) and its CPU seconds are recorded and a screenshot is saved to the run folder as
  ``viewer.png``. ``--viewer none`` saves the recordings to files instead (``--rerun save``).

Per run, from the run folder: the slave's peak |contact force| over all its logged ticks (``records.npz``
``force/true``) over its limit (``slave.force_limit`` of the scenario as run) and the demo's own
``metrics.json`` ``peak_slave_force`` (ticks of the plan only); the slave's min/max position (``position/true``)
against its workspace (``slave.workspace_min_rad``/``max``: [-0.5, 1.5] rad in the demo scenario); per side the
deadline-miss ratio, overload safe-state entries and ticks, safe ticks by reason, the fraction of the run spent
safe, ``ticks_logged`` against ``ticks_run`` (and the tick log's missing ticks); the two sides' tick-0 instants
(``start.tick0_monotonic_s``, both on this host's CLOCK_MONOTONIC) apart, in ms; the demo's exit status and its
``FAULT`` lines.

Goals (issue 9, "with the harness loading the 2 cores to about 3x, for 60 s runs"), each judged per run:

* ``force``: peak slave force <= 1.1 x its limit;
* ``workspace``: slave position within [min - 4 mrad, max + 4 mrad] (README: the workspace holds to within 4 mrad);
* ``no_runaway``: the slave never beyond 0.5 rad outside its workspace and never above 1.7 x its force limit
  (the issue's floor);
* ``ticks``: ``ticks_logged == ticks_run`` on both sides;
* ``tick0``: the sides' tick 0 within 100 ms of each other.

A run passes when it meets all five; a figure that is missing (no summary, no records) fails its goal.

``--unguarded`` runs the same with the timing guards off, as the repository turns them off
(``tests/link/proc_helpers.py`` ``OVERLOAD_OFF``, ``experiments/faults.py`` ``hold_scenario``): the node's
overload supervisor (``node.overload_enter_fraction=1.0``, ``node.overload_max_gap_ms=1e6``,
``node.overload_max_timeouts=1e9``) and both drives' command watchdogs (``*.drive.on_timeout=hold``), as
``--set`` to ``teleop demo``. The scenario's workspace and velocity limits and the laws' elapsed-tick steps stay.
That is the negative control: the runaway the guards are there for.

``python -m bench.overload_campaign [--runs 20] [--duration-s 60] [--load 3] [--viewer headless|none]
[--unguarded] [--json FILE] [--keep] [--out DIR] [--root DIR]``: prints a line per run, the table and the
p50/max of each figure with how many runs met each goal; ``--json`` writes every run's figures (after each run,
so a cut-short campaign leaves what it measured). Run folders go under ``--out`` (default a temporary folder);
without ``--keep`` only the folders of failing runs are kept. Exit status 0 when every run met every goal, 1
otherwise, 2 on a usage or set-up error (the viewer's port taken, the tree's packages not the ones imported).

``--stall-ms MS [--stall-every-ms 100] [--stall-window-s 2,12] [--stall-both]`` deschedules the slave (and with
``--stall-both`` the master) on purpose: a thread at SCHED_FIFO 90 SIGSTOPs the side process for MS every period
within the window (seconds after tick 0, from the slave's process.log), then SIGCONTs it; the stops' measured
lengths are recorded. With ``--unguarded`` that is the lockstep runaway's pattern (``tests/link/test_overload.py``:
commands held 5-30 ms) in real processes: the failing case the verdict must catch.

Under ``python -m bench`` (discovered like every bench module) it runs ``BENCH_CAMPAIGN_RUNS`` runs (default 2) of
``BENCH_CAMPAIGN_S`` s (default 60) with its own harness at ``BENCH_CAMPAIGN_LOAD`` (default 3; with
``python -m bench --load`` the two harnesses add up) and the headless viewer where the binary exists and port 9876
is free (else the recordings are saved).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
METHOD = ("N x `teleop demo --duration-s D --rerun spawn` (own run folder each) beside teleop.load.LoadHarness "
          "(factor 3) and a headless native Rerun viewer on 127.0.0.1:9876 that the sides' spawn streams into; per "
          "run the slave's peak force / limit and position range from records.npz, per side misses, overload and "
          "safe ticks, ticks logged vs run, tick-0 difference from summary.json; judged against issue 9's goals")

FORCE_GOAL = 1.1            #: peak slave force <= 1.1 x its limit
FORCE_FLOOR = 1.7           #: above this: a runaway
WORKSPACE_TOL_RAD = 0.004   #: README: the workspace holds to within 4 mrad
RUNAWAY_MARGIN_RAD = 0.5    #: beyond the workspace by more than this: a runaway
TICK0_GOAL_MS = 100.0
CONTACT_FRACTION = 0.1      #: peak force >= this x limit: the slave reached the wall (context, not a goal)
GOALS = ("force", "workspace", "no_runaway", "ticks", "tick0")
GOAL_TEXT = {
    "force": f"peak slave force <= {FORCE_GOAL:g} x limit",
    "workspace": f"slave inside its workspace (+-{WORKSPACE_TOL_RAD * 1e3:g} mrad)",
    "no_runaway": f"no runaway (never > {RUNAWAY_MARGIN_RAD:g} rad outside, never > {FORCE_FLOOR:g} x limit)",
    "ticks": "ticks logged == ticks run, both sides",
    "tick0": f"tick 0 within {TICK0_GOAL_MS:g} ms",
}
#: the timing guards off, as tests/link/proc_helpers.py OVERLOAD_OFF (and experiments/faults.py hold_scenario)
OVERLOAD_OFF = ("node.overload_enter_fraction=1.0", "node.overload_max_gap_ms=1000000",
                "node.overload_max_timeouts=1000000000", "slave.drive.on_timeout=hold",
                "master.drive.on_timeout=hold")
SPAWN_PORT = 9876           #: the port a side's `--rerun spawn` looks for a viewer on (common/runtime/recorder.py)
VIEWER_MEMORY = "1024MiB"
VIEWER_START_S = 90.0
DUMMY_DISPLAY = ":teleop-campaign"   #: makes the sides' spawn path run; the viewer is already listening
DEMO_WORKSPACE = (-0.5, 1.5)
DEMO_FORCE_LIMIT = 0.03
ROLES = ("master", "slave")


def names() -> list[str]:
    return ["overload_campaign"]


# ------------------------------------------------------------------------------------------------ set-up
def _env(root: Path, tmp: Path, viewer: bool) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root)
    env.update(RERUN_ANALYTICS="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        env[k] = str(tmp / "xdg")
    env.pop("WAYLAND_DISPLAY", None)
    if viewer:
        env["DISPLAY"] = DUMMY_DISPLAY
    else:
        env.pop("DISPLAY", None)
    return env


def preflight(root: Path, env: dict) -> dict:
    """Which files the demo's interpreter imports from ``root`` (must all lie under it) and the tree's commit."""
    code = ("import json, teleop, teleop.cli, common, link, master, slave, experiments; print(json.dumps({m.__name__: "
            "m.__file__ for m in (teleop, teleop.cli, common, link, master, slave, experiments)}))")
    p = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=120)
    if p.returncode != 0:
        raise SystemExit(f"overload_campaign: error: cannot import the packages from {root}: {p.stderr.strip()}")
    files = json.loads(p.stdout.strip().splitlines()[-1])
    outside = {m: f for m, f in files.items() if not Path(f).resolve().is_relative_to(root.resolve())}
    if outside:
        raise SystemExit(f"overload_campaign: error: not imported from {root}: {outside}")
    info = {"root": str(root), "imported": files}
    try:
        info["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                        timeout=30).stdout.strip()
        st = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                            text=True, timeout=30).stdout
        info["dirty_files"] = [line[3:] for line in st.splitlines()]
    except (OSError, subprocess.SubprocessError):
        info["commit"] = None
    return info


def _port_open(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def _pid_cpu_s(pid: int) -> float | None:
    try:
        data = Path(f"/proc/{pid}/stat").read_bytes()
        f = data[data.rindex(b")") + 2:].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class Viewer:
    """The headless native viewer on 127.0.0.1:SPAWN_PORT (the binary itself, in a process group of its own)."""

    def __init__(self, tmp: Path, port: int = SPAWN_PORT) -> None:
        from teleop.load import find_viewer
        self.exe = find_viewer()
        if self.exe is None:
            raise SystemExit("overload_campaign: error: no rerun viewer binary (rerun-sdk's rerun_cli/rerun)")
        self.port, self.tmp = port, tmp
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        self.proc: subprocess.Popen | None = None
        self.log = tmp / "viewer.log"
        self.start_s: float | None = None

    def start(self, env: dict) -> None:
        if _port_open(self.port):
            raise SystemExit(f"overload_campaign: error: 127.0.0.1:{self.port} is taken (a viewer or another "
                             f"program); the sides' --rerun spawn would stream there. Stop it first")
        venv = dict(env, RERUN_ANALYTICS="0")
        venv.pop("DISPLAY", None)
        t0 = time.monotonic()
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                [self.exe, "--headless", "--bind", "127.0.0.1", "--port", str(self.port), "--hide-welcome-screen",
                 "--window-size", "1600x900", "--memory-limit", VIEWER_MEMORY],
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=venv, start_new_session=True)
        import rerun as rr
        err = None
        while time.monotonic() - t0 < VIEWER_START_S:
            if self.proc.poll() is not None:
                raise SystemExit(f"overload_campaign: error: the viewer exited while starting "
                                 f"(status {self.proc.returncode}); its log: {self.log}")
            if _port_open(self.port):
                try:
                    rr.Viewer(self.url).get_state()
                    self.start_s = time.monotonic() - t0
                    return
                except Exception as e:  # noqa: BLE001 - still starting
                    err = e
            time.sleep(0.2)
        self.stop()
        raise SystemExit(f"overload_campaign: error: the viewer did not answer within {VIEWER_START_S:g} s ({err})")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def inspect(self, png: Path | None, timeout_s: float = 30.0) -> dict:
        """The viewer's recordings and timeline ranges, its CPU seconds; a screenshot to ``png`` (bounded)."""
        out: dict = {"alive": self.alive(), "cpu_s": _pid_cpu_s(self.proc.pid) if self.proc else None,
                     "start_s": None if self.start_s is None else round(self.start_s, 2)}
        if not out["alive"]:
            out["returncode"] = self.proc.returncode if self.proc else None
            return out

        def work():
            import rerun as rr
            try:
                v = rr.Viewer(self.url)
                st = v.get_state()
                recs = []
                for r in st.recordings:
                    recs.append({"store_id": r.store_id, "timelines": {t.name: [t.start, t.end] for t in r.timelines}})
                out["recordings"] = recs
                out["views"] = len(st.views)
                if png is not None:
                    time.sleep(3.0)     # axes fit, notices fade (RECIPES.md)
                    v.save_screenshot(str(png.resolve()))
                    out["screenshot"] = str(png) if png.exists() else None
            except Exception as e:  # noqa: BLE001 - recorded, never raised
                out["error"] = f"{e.__class__.__name__}: {e}"

        t = threading.Thread(target=work, daemon=True)
        t.start()
        t.join(timeout_s)
        if t.is_alive():
            out["error"] = f"viewer did not answer within {timeout_s:g} s"
        return out

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait()
        t_end = time.monotonic() + 5
        while _port_open(self.port) and time.monotonic() < t_end:
            time.sleep(0.1)


# ------------------------------------------------------------------------------------------------ figures
def _load_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _scenario_limits(folder: Path) -> tuple[float, float, float]:
    import tomllib
    try:
        sc = tomllib.loads((folder / "slave" / "scenario.toml").read_text())
        s = sc.get("slave", {})
        return (float(s.get("force_limit", DEMO_FORCE_LIMIT)), float(s.get("workspace_min_rad", DEMO_WORKSPACE[0])),
                float(s.get("workspace_max_rad", DEMO_WORKSPACE[1])))
    except (OSError, ValueError, tomllib.TOMLDecodeError):
        return DEMO_FORCE_LIMIT, DEMO_WORKSPACE[0], DEMO_WORKSPACE[1]


def collect(folder: Path, stdout: str, rc: int | None) -> dict:
    """Every figure of one run (None where the run did not produce it)."""
    sums = {r: _load_json(folder / r / "summary.json") for r in ROLES}
    met = _load_json(folder / "metrics.json") or {}
    limit, ws_min, ws_max = _scenario_limits(folder)
    fig: dict = {"demo_rc": rc, "force_limit": limit, "workspace": [ws_min, ws_max],
                 "fault_lines": [ln[len("FAULT "):] for ln in stdout.splitlines() if ln.startswith("FAULT ")]}
    m = re.search(r"exit codes: master (\S+), slave (\S+)", stdout)
    fig["side_rc"] = {"master": m.group(1), "slave": m.group(2)} if m else None
    fig["metrics_peak_over_limit"] = None
    mm = met.get("metrics") or {}
    if isinstance(mm.get("peak_slave_force"), (int, float)) and limit:
        fig["metrics_peak_over_limit"] = mm["peak_slave_force"] / limit
    fig["metrics_stable"] = mm.get("stable")
    # the slave's records: every logged tick (the shutdown's safe tail too)
    fig.update(peak_force_over_limit=None, x_min=None, x_max=None, ticks_outside=None)
    try:
        with np.load(folder / "slave" / "records.npz") as r:
            f, x = np.asarray(r["force/true"]), np.asarray(r["position/true"])
        if f.size:
            fig["peak_force_over_limit"] = float(np.nanmax(np.abs(f)) / limit)
            fig["x_min"], fig["x_max"] = float(np.nanmin(x)), float(np.nanmax(x))
            fig["ticks_outside"] = int(np.count_nonzero((x < ws_min - WORKSPACE_TOL_RAD) | (x > ws_max + WORKSPACE_TOL_RAD)))
            if not (np.all(np.isfinite(f)) and np.all(np.isfinite(x))):
                fig["non_finite"] = True
    except (OSError, ValueError, KeyError):
        pass
    sides = {}
    for role in ROLES:
        s = sums[role]
        if not s:
            sides[role] = None
            continue
        ov = s.get("overload") or {}
        tel = (s.get("rerun") or {}).get("telemetry") or {}
        run = s.get("ticks_run")
        safe = s.get("safe_ticks_by_reason") or {}
        sides[role] = {
            "miss_ratio": s.get("deadline_miss_ratio"),
            "ticks_run": run, "ticks_logged": s.get("ticks_logged"),
            "missing_ticks": (s.get("log") or {}).get("missing_ticks"),
            "overload_entries": ov.get("entries"), "overload_ticks": ov.get("ticks"),
            "safe_ticks_by_reason": safe,
            "safe_fraction": (s.get("metrics") or {}).get("safe_fraction"),
            "drive_watchdog_fired": (s.get("drive") or {}).get("watchdog_fired"),
            "drive_on_timeout": (s.get("drive") or {}).get("on_timeout"),
            "tick0_monotonic_s": (s.get("start") or {}).get("tick0_monotonic_s"),
            "late_start_ms": (s.get("start") or {}).get("late_start_ms"),
            "rerun_mode": tel.get("rerun_mode"), "rerun_sent": tel.get("sent"),
            "rerun_withheld": tel.get("rerun_withheld"), "rerun_warnings": tel.get("warnings"),
            "commit": (s.get("commit") or {}).get("sha"), "commit_dirty": (s.get("commit") or {}).get("dirty"),
            "faults": s.get("faults") or [],
        }
    fig["sides"] = sides
    t0 = [sides[r]["tick0_monotonic_s"] if sides[r] else None for r in ROLES]
    fig["tick0_diff_ms"] = abs(t0[0] - t0[1]) * 1e3 if None not in t0 else None
    return fig


def judge(fig: dict) -> dict:
    """Goal -> True/False (a missing figure fails)."""
    lim_ok = fig["peak_force_over_limit"] is not None and not fig.get("non_finite")
    ws_min, ws_max = fig["workspace"]
    pos = fig["x_min"] is not None and not fig.get("non_finite")
    sides = fig["sides"]
    v = {
        "force": lim_ok and fig["peak_force_over_limit"] <= FORCE_GOAL,
        "workspace": pos and fig["x_min"] >= ws_min - WORKSPACE_TOL_RAD and fig["x_max"] <= ws_max + WORKSPACE_TOL_RAD,
        "no_runaway": lim_ok and pos and fig["peak_force_over_limit"] <= FORCE_FLOOR
        and fig["x_min"] >= ws_min - RUNAWAY_MARGIN_RAD and fig["x_max"] <= ws_max + RUNAWAY_MARGIN_RAD,
        "ticks": all(sides[r] is not None and sides[r]["ticks_run"] is not None
                     and sides[r]["ticks_logged"] == sides[r]["ticks_run"] for r in ROLES),
        "tick0": fig["tick0_diff_ms"] is not None and fig["tick0_diff_ms"] <= TICK0_GOAL_MS,
    }
    return {k: bool(x) for k, x in v.items()}


# ------------------------------------------------------------------------------------------------ stalls
def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                data = (d / "stat").read_bytes()
                if int(data[data.rindex(b")") + 2:].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _find_side(demo_pid: int, role: str) -> int | None:
    for c in _children(demo_pid):
        try:
            if f"-m\x00{role}\x00".encode() in Path(f"/proc/{c}/cmdline").read_bytes():
                return c
        except OSError:
            pass
    return None


class Staller:
    """Descheduled loop, made on purpose: SIGSTOP the slave side process for ``stall_ms`` every ``every_ms``
    within ``window_s`` (seconds after its tick 0, read from its process.log), SIGCONT after each; the thread
    runs at SCHED_FIFO 90 where permitted, so the stops last what they are meant to (measured, recorded)."""

    def __init__(self, demo_pid: int, folder: Path, stall_ms: float, every_ms: float, window_s: tuple,
                 roles: tuple = ("slave",)) -> None:
        self.demo_pid, self.folder, self.roles = demo_pid, folder, tuple(roles)
        self.stall_s, self.every_s, self.window_s = stall_ms / 1e3, every_ms / 1e3, window_s
        self.done = threading.Event()
        self.durations_ms: list[float] = []
        self.info: dict = {"stall_ms": stall_ms, "every_ms": every_ms, "window_s": list(window_s),
                           "roles": list(self.roles)}
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
            self.info["fifo"] = True
        except (OSError, AttributeError):
            self.info["fifo"] = False
        pids: dict = {}
        t0 = None
        log = self.folder / "slave" / "process.log"
        t_end = time.monotonic() + 120
        while not self.done.is_set() and time.monotonic() < t_end and t0 is None:
            for r in self.roles:
                pids[r] = pids.get(r) or _find_side(self.demo_pid, r)
            try:
                m = re.search(r"tick 0 in \+([0-9.]+) s", log.read_text())
            except OSError:
                m = None
            if all(pids.values()) and m:
                t0 = time.monotonic() + float(m.group(1))
                break
            time.sleep(0.005)
        if t0 is None:
            self.info["error"] = "side pid or the slave's tick 0 not found"
            return
        self.info["pids"] = pids
        plist = list(pids.values())
        nxt = t0 + self.window_s[0]
        while not self.done.is_set() and time.monotonic() < t0 + self.window_s[1]:
            wait = nxt - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            gone = False
            try:
                a = time.monotonic()
                for pid in plist:
                    os.kill(pid, signal.SIGSTOP)
                time.sleep(self.stall_s)
            except ProcessLookupError:
                gone = True
            finally:
                for pid in plist:
                    try:
                        os.kill(pid, signal.SIGCONT)
                    except ProcessLookupError:
                        gone = True
            if gone:
                break
            self.durations_ms.append((time.monotonic() - a) * 1e3)
            nxt += self.every_s

    def stop(self) -> dict:
        self.done.set()
        self.thread.join(5)
        d = sorted(self.durations_ms)
        self.info.update(stops=len(d), p50_ms=_q(d, 50), max_ms=_q(d, 100))
        return self.info


# ------------------------------------------------------------------------------------------------ one run
def run_one(i: int, folder: Path, *, duration_s: float, load: float, viewer: Viewer | None, unguarded: bool,
            root: Path, env: dict, screenshot: bool = True, stall: tuple | None = None) -> dict:
    from teleop.load import LoadHarness, summary_lines

    rec: dict = {"run": i, "folder": str(folder), "unguarded": unguarded,
                 "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    harness = LoadHarness(load, duration_s=min(3600.0, duration_s + 240.0)) if load > 0 else None
    if harness is not None:
        harness.start()
    samples: list[tuple[float, float]] = []
    stop_evt = threading.Event()
    try:
        if viewer is not None:
            viewer.start(env)
        cmd = [sys.executable, "-m", "teleop.cli", "demo", "--duration-s", repr(float(duration_s)),
               "--rerun", "spawn" if viewer is not None else "save", "--out", str(folder)]
        for o in (OVERLOAD_OFF if unguarded else ()):
            cmd += ["--set", o]
        rec["command"] = cmd[1:]

        def sample():
            t0 = time.monotonic()
            while not stop_evt.wait(2.0):
                samples.append((round(time.monotonic() - t0, 1), os.getloadavg()[0]))

        th = threading.Thread(target=sample, daemon=True)
        t0 = time.monotonic()
        p = subprocess.Popen(cmd, cwd=root, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
        th.start()
        staller = Staller(p.pid, folder, *stall) if stall else None
        try:
            out, _ = p.communicate(timeout=duration_s + 240.0)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGINT)
            try:
                out, _ = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                out, _ = p.communicate()
            rec["timed_out"] = True
        rec["wall_s"] = round(time.monotonic() - t0, 1)
        rec["stall"] = staller.stop() if staller is not None else None
        stop_evt.set()
        rec["demo_rc"] = p.returncode
        (folder / "demo.out").write_text(out or "")
        rec["viewer"] = viewer.inspect(folder / "viewer.png" if screenshot else None) if viewer is not None else None
    finally:
        stop_evt.set()
        if viewer is not None:
            viewer.stop()
        rep = harness.stop() if harness is not None else None
    if rep:
        rec["load"] = {"run_queue_mean": rep["run_queue"].get("mean"), "run_queue_p95": rep["run_queue"].get("p95"),
                       "loadavg_start": rep["loadavg_start"], "loadavg_end": rep["loadavg_end"],
                       "loadavg1_max": rep["loadavg1_max"], "worker_cpu_s": rep["worker_cpu_s"],
                       "cpu_of_demand": rep["cpu_of_demand"], "machine": rep.get("machine"),
                       "procs": rep["procs"], "summary": summary_lines(rep)}
    la = [v for _, v in samples]
    rec["loadavg1_during"] = {"mean": round(float(np.mean(la)), 2), "max": round(max(la), 2),
                              "min": round(min(la), 2)} if la else None
    rec["figures"] = collect(folder, out or "", p.returncode)
    rec["goals"] = judge(rec["figures"])
    rec["pass"] = all(rec["goals"].values())
    if viewer is not None:
        modes = [((rec["figures"]["sides"].get(r) or {}).get("rerun_mode")) for r in ROLES]
        rec["viewer_streamed"] = all(m == "spawn" for m in modes) and bool((rec["viewer"] or {}).get("recordings"))
    return rec


# ------------------------------------------------------------------------------------------------ report
def _side(rec: dict, role: str, key: str):
    s = rec["figures"]["sides"].get(role)
    return None if s is None else s.get(key)


def _fmt(v, fmt="{:.3f}", none="-"):
    return none if v is None else fmt.format(v)


def row_line(rec: dict) -> str:
    f = rec["figures"]
    def pair(key, fmt, scale=None):
        a, b = (_side(rec, r, key) for r in ROLES)
        if scale is not None:
            a, b = (None if v is None else v * scale for v in (a, b))
        return f"{_fmt(a, fmt)}/{_fmt(b, fmt)}"
    tl = "/".join("=" if (_side(rec, r, "ticks_logged") is not None and _side(rec, r, "ticks_logged")
                          == _side(rec, r, "ticks_run")) else "LOST" for r in ROLES)
    failed = [g for g, ok in rec["goals"].items() if not ok]
    xr = f"{_fmt(f['x_min'], '{:+.3f}')}..{_fmt(f['x_max'], '{:+.3f}')}"
    view = "-" if rec.get("viewer") is None else ("ok" if rec.get("viewer_streamed") else "NO")
    return (f"{rec['run']:>3d} {str(rec['demo_rc']):>3s} {_fmt(f['peak_force_over_limit']):>7s} {xr:>15s} "
            f"{pair('miss_ratio', '{:.1f}', 100):>11s} {pair('overload_entries', '{:d}'):>7s} "
            f"{pair('safe_fraction', '{:.0f}', 100):>7s} {tl:>7s} {_fmt(f['tick0_diff_ms'], '{:.2f}'):>7s} "
            f"{view:>4s} {(_fmt((rec.get('loadavg1_during') or {}).get('mean'), '{:.1f}')):>5s} "
            f"{'PASS' if rec['pass'] else 'FAIL ' + ','.join(failed)}"
            + (f"  (stalls {rec['stall'].get('stops')}, p50 {_fmt(rec['stall'].get('p50_ms'), '{:.1f}')} max "
               f"{_fmt(rec['stall'].get('max_ms'), '{:.1f}')} ms{', ' + rec['stall']['error'] if rec['stall'].get('error') else ''})"
               if rec.get("stall") else ""))


HEADER = (f"{'run':>3s} {'rc':>3s} {'F/lim':>7s} {'x_s min..max rad':>15s} {'miss m/s %':>11s} {'ovl m/s':>7s} "
          f"{'safe m/s %':>7s} {'logged':>7s} {'tick0 ms':>7s} {'view':>4s} {'la1':>5s} verdict")


def _q(vals, q):
    vals = [v for v in vals if v is not None]
    return float(np.percentile(vals, q)) if vals else None


def summarize(runs: list[dict]) -> dict:
    figs = {
        "peak_force_over_limit": [r["figures"]["peak_force_over_limit"] for r in runs],
        "metrics_peak_over_limit": [r["figures"]["metrics_peak_over_limit"] for r in runs],
        "x_min_rad": [r["figures"]["x_min"] for r in runs],
        "x_max_rad": [r["figures"]["x_max"] for r in runs],
        "tick0_diff_ms": [r["figures"]["tick0_diff_ms"] for r in runs],
    }
    for role in ROLES:
        for key in ("miss_ratio", "overload_entries", "overload_ticks", "safe_fraction", "late_start_ms"):
            figs[f"{role}.{key}"] = [_side(r, role, key) for r in runs]
        figs[f"{role}.ticks_lost"] = [None if _side(r, role, "ticks_run") is None or _side(r, role, "ticks_logged") is None
                                      else _side(r, role, "ticks_run") - _side(r, role, "ticks_logged") for r in runs]
        reasons = sorted({k for r in runs for k in (_side(r, role, "safe_ticks_by_reason") or {})})
        for k in reasons:
            figs[f"{role}.safe_ticks.{k}"] = [(_side(r, role, "safe_ticks_by_reason") or {}).get(k, 0)
                                              if _side(r, role, "safe_ticks_by_reason") is not None else None for r in runs]
    figs["loadavg1_mean_during"] = [(r.get("loadavg1_during") or {}).get("mean") for r in runs]
    figs["loadavg1_max_during"] = [(r.get("loadavg1_during") or {}).get("max") for r in runs]
    figs["run_queue_mean"] = [(r.get("load") or {}).get("run_queue_mean") for r in runs]
    stats = {k: {"p50": _q(v, 50), "max": _q(v, 100), "min": _q(v, 0), "n": sum(x is not None for x in v)}
             for k, v in figs.items()}
    met = {g: sum(1 for r in runs if r["goals"][g]) for g in GOALS}
    # context, not a goal: a run whose sides sit in their safe state never reaches the wall, and meets the goals
    contact = sum(1 for r in runs if (r["figures"]["peak_force_over_limit"] or 0.0) >= CONTACT_FRACTION)
    return {"runs": len(runs), "passed": sum(1 for r in runs if r["pass"]), "met": met, "stats": stats,
            "touched_wall": contact,
            "viewer_streamed": sum(1 for r in runs if r.get("viewer_streamed")),
            "demo_rc_nonzero": sum(1 for r in runs if r["demo_rc"] != 0)}


def report_lines(summary: dict) -> list[str]:
    n = summary["runs"]
    out = [f"{summary['passed']} of {n} runs met every goal"]
    for g in GOALS:
        out.append(f"  {GOAL_TEXT[g]:64s} {summary['met'][g]:>3d} / {n}")
    out.append(f"  demo exit status non-zero: {summary['demo_rc_nonzero']} / {n}; viewer streamed into: "
               f"{summary['viewer_streamed']} / {n}; the slave touched the wall (peak force >= "
               f"{CONTACT_FRACTION:g} x limit): {summary.get('touched_wall', '-')} / {n}")
    out.append(f"{'figure':40s} {'p50':>12s} {'max':>12s} {'min':>12s}")
    for k, s in summary["stats"].items():
        if not s["n"]:
            continue
        out.append(f"{k:40s} {s['p50']:>12.4g} {s['max']:>12.4g} {s['min']:>12.4g}")
    return out


# ------------------------------------------------------------------------------------------------ campaign
def campaign(runs: int, duration_s: float, load: float, viewer_mode: str, unguarded: bool, out: Path, root: Path,
             json_path: Path | None = None, keep: bool = False, quiet: bool = False, stall: tuple | None = None) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="overload-campaign-"))
    env = _env(root, tmp, viewer_mode == "headless")
    pre = preflight(root, env)
    out.mkdir(parents=True, exist_ok=True)
    viewer = Viewer(tmp) if viewer_mode == "headless" else None
    if viewer is not None and _port_open(SPAWN_PORT):
        raise SystemExit(f"overload_campaign: error: 127.0.0.1:{SPAWN_PORT} is taken; stop what listens there")
    doc = {"created_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()), "method": METHOD,
           "argv": sys.argv[1:], "runs_planned": runs, "duration_s": duration_s, "load_factor": load,
           "viewer": viewer_mode, "unguarded": unguarded, "overrides": list(OVERLOAD_OFF) if unguarded else [],
           "stall": None if not stall else {"stall_ms": stall[0], "every_ms": stall[1], "window_s": list(stall[2]),
                                            "roles": list(stall[3])},
           "goals": GOAL_TEXT, "tree": pre, "cpu_count": os.cpu_count(), "loadavg_start": list(os.getloadavg()),
           "out": str(out), "runs": []}
    stall_text = (f", {' and '.join(stall[3])} SIGSTOPped {stall[0]:g} ms every {stall[1]:g} ms from "
                  f"{stall[2][0]:g} to {stall[2][1]:g} s after tick 0") if stall else ""
    if not quiet:
        print(f"overload campaign: {runs} x {duration_s:g} s demo runs from {root} (commit "
              f"{(pre.get('commit') or '?')[:10]}{', dirty: ' + ' '.join(pre['dirty_files']) if pre.get('dirty_files') else ''})"
              f", teleop imported from {pre['imported']['teleop']}; load factor {load:g}, viewer {viewer_mode}"
              f"{', GUARDS OFF (' + ' '.join(OVERLOAD_OFF) + ')' if unguarded else ''}"
              f"{stall_text}"
              f"; run folders under {out}",
              flush=True)
        print(HEADER, flush=True)
    try:
        for i in range(1, runs + 1):
            folder = out / f"run-{i:02d}"
            rec = run_one(i, folder, duration_s=duration_s, load=load, viewer=viewer, unguarded=unguarded, root=root,
                          env=env, stall=stall)
            doc["runs"].append(rec)
            if not quiet:
                print(row_line(rec), flush=True)
            if not keep and rec["pass"]:
                shutil.rmtree(folder, ignore_errors=True)
                rec["folder_removed"] = True
            if json_path:
                json_path.write_text(json.dumps(doc, indent=1, default=str))
    finally:
        if viewer is not None:
            viewer.stop()
        doc["loadavg_end"] = list(os.getloadavg())
        doc["finished_utc"] = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
        doc["summary"] = summarize(doc["runs"]) if doc["runs"] else None
        if json_path:
            json_path.write_text(json.dumps(doc, indent=1, default=str))
        shutil.rmtree(tmp, ignore_errors=True)
    if not quiet:
        print("")
        print(HEADER)
        for rec in doc["runs"]:
            print(row_line(rec))
        print("")
        print("\n".join(report_lines(doc["summary"])))
        fails = [r for r in doc["runs"] if not r["pass"]]
        for r in fails:
            f = r["figures"]
            print(f"run {r['run']} failed {', '.join(g for g, ok in r['goals'].items() if not ok)}: peak "
                  f"{_fmt(f['peak_force_over_limit'])} x limit, x_s {_fmt(f['x_min'])}..{_fmt(f['x_max'])} rad, "
                  f"folder {r['folder']}" + ("" if not r.get("folder_removed") else " (removed)"))
            for line in f["fault_lines"][:6]:
                print(f"    FAULT {line}")
    return doc


# ------------------------------------------------------------------------------------------ bench protocol
def run(selected, steps=None, batch=None, do_profile=False) -> list[dict]:
    from teleop.load import find_viewer
    runs = int(os.environ.get("BENCH_CAMPAIGN_RUNS", "2"))
    dur = float(os.environ.get("BENCH_CAMPAIGN_S", "60"))
    load = float(os.environ.get("BENCH_CAMPAIGN_LOAD", "3"))
    out = Path(tempfile.mkdtemp(prefix="overload-campaign-runs-"))
    viewer = "headless" if find_viewer() and not _port_open(SPAWN_PORT) else "none"
    doc = campaign(runs, dur, load, viewer, False, out, ROOT, quiet=True)
    s = doc["summary"]
    st = s["stats"]
    return [{"name": "overload_campaign", "runs": s["runs"], "passed": s["passed"], "met": s["met"],
             "duration_s": dur, "load_factor": load, "viewer": doc["viewer"],
             "peak_force_over_limit_p50": st["peak_force_over_limit"]["p50"],
             "peak_force_over_limit_max": st["peak_force_over_limit"]["max"],
             "x_min_rad": st["x_min_rad"]["min"], "x_max_rad": st["x_max_rad"]["max"],
             "tick0_diff_ms_max": st["tick0_diff_ms"]["max"],
             "miss_master_p50": st["master.miss_ratio"]["p50"], "miss_slave_p50": st["slave.miss_ratio"]["p50"],
             "per_run": [{"run": r["run"], "pass": r["pass"], "goals": r["goals"], "line": row_line(r)}
                         for r in doc["runs"]]}]


def format_table(rows) -> str:
    lines = []
    for r in rows:
        lines.append(HEADER)
        lines += [p["line"] for p in r["per_run"]]
        lines.append(f"{r['passed']} of {r['runs']} runs ({r['duration_s']:g} s, load {r['load_factor']:g}, viewer "
                     f"{r['viewer']}) met every goal; " + ", ".join(f"{g} {r['met'][g]}/{r['runs']}" for g in GOALS))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.overload_campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20, help="demo runs (default 20)")
    ap.add_argument("--duration-s", type=float, default=60.0, help="each run's --duration-s (default 60)")
    ap.add_argument("--load", type=float, default=3.0, help="load harness workers per CPU (default 3; 0: none)")
    ap.add_argument("--viewer", choices=("headless", "none"), default="headless",
                    help="a headless native viewer the sides stream into (default), or none (recordings saved)")
    ap.add_argument("--unguarded", action="store_true",
                    help="timing guards off (node.overload_* off, drives on_timeout=hold): the negative control")
    ap.add_argument("--stall-ms", type=float, default=0.0,
                    help="also deschedule the slave on purpose: SIGSTOP it for this long (ms) every --stall-every-ms "
                         "within --stall-window-s after its tick 0 (default 0: off)")
    ap.add_argument("--stall-every-ms", type=float, default=100.0, help="period of the stalls (default 100 ms)")
    ap.add_argument("--stall-both", action="store_true", help="stall the master too, at the same instants")
    ap.add_argument("--stall-window-s", default="2,12", help="from,to s after tick 0 (default 2,12: the approach, "
                                                               "the contact hold and the retreat)")
    ap.add_argument("--json", type=Path, default=None, help="write every run's figures here (after each run)")
    ap.add_argument("--keep", action="store_true", help="keep every run folder (default: only failing runs')")
    ap.add_argument("--out", type=Path, default=None, help="run folders go here (default: a temporary folder)")
    ap.add_argument("--root", type=Path, default=ROOT, help="the tree to run the demo from (its cwd; default: this)")
    ap.add_argument("--report", type=Path, default=None, metavar="JSON",
                    help="print the table and figures of a campaign's --json file again (runs nothing)")
    a = ap.parse_args(argv)
    if a.report:
        doc = json.loads(a.report.read_text())
        print(HEADER)
        for rec in doc["runs"]:
            print(row_line(rec))
        print("")
        print("\n".join(report_lines(summarize(doc["runs"]))))
        return 0
    if a.runs < 1:
        ap.error("--runs: must be >= 1")
    if not (math.isfinite(a.duration_s) and 0 < a.duration_s <= 3000):
        ap.error("--duration-s: must be > 0 and <= 3000")
    if a.duration_s > 120:
        print("overload_campaign: warning: teleop demo waits at most 150 s for its sides (teleop/demo.py timeout_s) "
              "and then terminates them: runs longer than ~130 s are cut short", file=sys.stderr)
    if not (math.isfinite(a.load) and 0 <= a.load <= 16):
        ap.error("--load: must be >= 0 and <= 16")
    stall = None
    if a.stall_ms:
        try:
            w = tuple(float(x) for x in a.stall_window_s.split(","))
            assert len(w) == 2 and 0 <= w[0] < w[1]
        except (ValueError, AssertionError):
            ap.error("--stall-window-s: expected FROM,TO seconds with FROM < TO")
        if not (0 < a.stall_ms < a.stall_every_ms):
            ap.error("--stall-ms: must be > 0 and < --stall-every-ms")
        stall = (a.stall_ms, a.stall_every_ms, w, ("slave", "master") if a.stall_both else ("slave",))
    out = a.out or Path(tempfile.mkdtemp(prefix="overload-campaign-runs-"))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
    doc = campaign(a.runs, a.duration_s, a.load, a.viewer, a.unguarded, out.resolve(), a.root.resolve(), a.json,
                   a.keep, stall=stall)
    return 0 if doc["summary"] and doc["summary"]["passed"] == doc["summary"]["runs"] else 1


if __name__ == "__main__":
    sys.exit(main())
