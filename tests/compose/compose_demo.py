"""The compose demo on a real Docker engine: build the image, run docker-compose.yml, check the run, tear down.

Used by tests/test_compose.py and by ``make compose-demo`` (``python tests/compose/compose_demo.py``).

* :func:`engine` finds a Docker engine that answers (``docker info``); with ``start=True`` (the test) and the
  daemon's binary installed and root, it starts ``dockerd`` itself (log in a temporary file, real-time budget
  ``--cpu-rt-runtime`` on cgroup v1) and :meth:`Engine.close` stops it by its pid. It installs nothing.
* :func:`ensure_base` gives the base image: ``BASE`` if that image is present, else the cached
  :data:`BASE_TAG` (Debian bookworm's python3 from ``debootstrap --variant=minbase``, imported with
  ``docker import``; made once, about a minute, and kept by the engine between runs: ``docker image rm
  teleop-base/bookworm-py:1`` rebuilds it). It never pulls: Docker Hub need not be reachable.
* :func:`make_context` copies what the Dockerfile needs into a temporary build context, with the host's CA bundle
  as ``build-ca.crt`` (pip in the image's first stage trusts it; nothing is written into the repository).
* :func:`run` builds with ``docker-compose build`` (``BASE`` as the build argument), starts the services with
  ``docker-compose up -d`` (the health checks gate the start order), waits for both sides to exit, stops the
  relay, keeps every container's log in ``RUN/compose.log`` and ``docker-compose down``\\ s; :func:`check`
  gives the same verdicts as ../shared/checks/demo for the process demo.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import glob
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: the local base image made from Debian's packages (see :func:`ensure_base`)
BASE_TAG = "teleop-base/bookworm-py:1"
#: the image the tests build (users' default is teleop-smc:latest, docker-compose.yml)
TEST_IMAGE = "teleop-smc:compose-test"
#: the label of the final image stage (Dockerfile), used to remove this harness's superseded builds
IMAGE_LABEL = "org.teleop.image=teleop-smc"
#: what the Dockerfile copies (plus itself, .dockerignore and docker-compose.yml)
CONTEXT = ("pyproject.toml", "README.md", "LICENSE", "common", "link", "master", "slave", "experiments", "teleop")
HOST_CA = "/etc/ssl/certs/ca-certificates.crt"
#: the daemon's real-time budget (µs per 1 s period, of the kernel's 950000) and each side container's share
DAEMON_RT_US = 950000
SIDE_RT_US = 475000
#: the side containers' real-time period (their budget is SIDE_RT_US per second of it). 10 ms, not Docker's 1 s:
#: a loop that needs more than its budget is then held for at most ~5 ms at a time, not for ~0.5 s (measured:
#: stalls of 190-360 ms at 1 s, after which the slave's contact force left its limit; see docs/compose.md)
RT_PERIOD_US = 10000
SIDES = {"inline": ("slave", "master"), "relay": ("relay-slave", "relay-master")}
LOCK = "/tmp/teleop-compose-demo.lock"
#: the sides hold it at 0 to keep the CPUs out of deep idle states (common.runtime.clock.realtime_setup)
DMA = "/dev/cpu_dma_latency"


class Unavailable(Exception):
    """No engine, base image or tool for the demo: the reason, for a skip."""


def _run(cmd, timeout=120, env=None, cwd=None, check=False, log=None) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)
    if log is not None:
        log.write(f"$ {' '.join(map(str, cmd))}  -> {p.returncode}\n{p.stdout}{p.stderr}\n")
        log.flush()
    if check and p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd[:4]))} ... failed ({p.returncode}): "
                           f"{(p.stderr or p.stdout).strip()[-2000:]}")
    return p


def _which(name: str, extra=("/usr/sbin", "/sbin")) -> str | None:
    return shutil.which(name) or next((f"{d}/{name}" for d in extra if os.access(f"{d}/{name}", os.X_OK)), None)


# ------------------------------------------------------------------------------------------------ the engine
@dataclass
class Engine:
    docker: str
    compose: str
    daemon: subprocess.Popen | None = None     # the dockerd this harness started (stopped by close())
    daemon_log: str = ""
    notes: list = field(default_factory=list)

    def close(self) -> None:
        if self.daemon is None:
            return
        if self.daemon.poll() is None:
            self.daemon.send_signal(signal.SIGTERM)
            try:
                self.daemon.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                self.daemon.wait()
        self.daemon = None
        with contextlib.suppress(OSError):
            os.unlink(self.daemon_log)


def _answers(docker: str) -> bool:
    try:
        return _run([docker, "info", "--format", "{{.ServerVersion}}"], timeout=20).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def engine(start: bool = False, wait_s: float = 40.0) -> Engine:
    """An engine that answers, or :class:`Unavailable` with the reason. ``start``: start dockerd when none
    answers and its binary is installed (root only)."""
    docker, compose = _which("docker"), _which("docker-compose")
    if docker is None:
        raise Unavailable("no docker client (apt-get install docker.io)")
    if compose is None:
        raise Unavailable("no docker-compose (apt-get install docker-compose: version 1.29)")
    e = Engine(docker, compose)
    if _answers(docker):
        return e
    dockerd = _which("dockerd")
    if not start:
        raise Unavailable("no Docker engine answers (docker info); start it, e.g. sudo dockerd or "
                          "sudo systemctl start docker")
    if dockerd is None:
        raise Unavailable("no Docker engine answers and dockerd is not installed (apt-get install docker.io)")
    if os.geteuid() != 0:
        raise Unavailable("no Docker engine answers, and starting dockerd needs root")
    args = [dockerd]
    if os.path.exists("/sys/fs/cgroup/cpu/cpu.rt_runtime_us"):      # cgroup v1 with real-time groups
        args.append(f"--cpu-rt-runtime={DAEMON_RT_US}")
    fd, e.daemon_log = tempfile.mkstemp(prefix="teleop-dockerd-", suffix=".log")
    e.daemon = subprocess.Popen(args, stdout=fd, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    os.close(fd)
    end = time.monotonic() + wait_s
    while time.monotonic() < end:
        if e.daemon.poll() is not None:
            break
        if _answers(docker):
            e.notes.append(f"started {' '.join(args)} (pid {e.daemon.pid}, log {e.daemon_log})")
            return e
        time.sleep(0.5)
    tail = Path(e.daemon_log).read_text(errors="replace").strip().splitlines()[-3:]
    e.close()
    raise Unavailable(f"dockerd did not answer within {wait_s:g} s: {' | '.join(tail)}")


def rt_budget(e: Engine, image: str, us: int = SIDE_RT_US) -> str | None:
    """None when a container may get ``us`` µs of real-time CPU per second on this engine, else why not."""
    if not os.path.exists("/sys/fs/cgroup/cpu/cpu.rt_runtime_us"):
        return "no cgroup-v1 real-time groups on this kernel (cgroup v2 has none): the sides run SCHED_OTHER"
    p = _run([e.docker, "run", "--rm", f"--cpu-rt-runtime={us}", "--network", "none", "--entrypoint", "true",
              image], timeout=60)
    if p.returncode != 0:
        return ("the engine gives containers no real-time budget (start dockerd with "
                f"--cpu-rt-runtime={DAEMON_RT_US}): {p.stderr.strip().splitlines()[-1] if p.stderr else ''}")
    return None


# ------------------------------------------------------------------------------------------------ the base image
def _present(e: Engine, image: str) -> bool:
    return _run([e.docker, "image", "inspect", "--format", "{{.Id}}", image], timeout=30).returncode == 0


def ensure_base(e: Engine, base: str | None = None, log=None, make: bool = True) -> str:
    """The base image to build on: ``base`` if given and present (never pulled), else :data:`BASE_TAG`, made
    with debootstrap when missing (``make``)."""
    if base and base != BASE_TAG:
        if _present(e, base):
            return base
        raise Unavailable(f"base image {base} is not present on this engine (this harness never pulls)")
    if _present(e, BASE_TAG):
        return BASE_TAG
    deboot = _which("debootstrap")
    if not make or deboot is None or os.geteuid() != 0:
        raise Unavailable(f"no base image {BASE_TAG}, and it cannot be made here (needs root and debootstrap: "
                          "apt-get install debootstrap)")
    with tempfile.TemporaryDirectory(prefix="teleop-rootfs-", dir="/var/tmp") as d:
        rootfs = Path(d) / "rootfs"
        p = _run([deboot, "--variant=minbase", "--include=python3,python3-venv,python3-pip,ca-certificates",
                  "bookworm", str(rootfs), "http://deb.debian.org/debian"], timeout=900, log=log)
        if p.returncode != 0:
            raise Unavailable(f"debootstrap failed: {(p.stderr or p.stdout).strip().splitlines()[-1:]}")
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.run([e.docker, "import", "-", BASE_TAG], stdin=tar.stdout, capture_output=True,
                             text=True, timeout=600)
        tar.stdout.close()
        tar.wait()
        if imp.returncode != 0:
            raise Unavailable(f"docker import failed: {imp.stderr.strip()}")
    return BASE_TAG


# ------------------------------------------------------------------------------------------------ build context
def make_context(dst: Path, ca: str | None = HOST_CA, src: Path = ROOT) -> Path:
    """Copy what the image needs into ``dst``: the code (:data:`CONTEXT`) from ``src`` (default this checkout),
    the Dockerfile, .dockerignore and docker-compose.yml from this checkout, and ``ca`` as build-ca.crt when it
    exists."""
    dst.mkdir(parents=True, exist_ok=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.rrd", "*.ticklog")
    for name in CONTEXT + ("Dockerfile", ".dockerignore", "docker-compose.yml"):
        f = (Path(src) if name in CONTEXT else ROOT) / name
        if f.is_dir():
            shutil.copytree(f, dst / name, ignore=ignore, dirs_exist_ok=True)
        elif f.exists():
            shutil.copy2(f, dst / name)
    if ca and os.path.isfile(ca):
        shutil.copyfile(ca, dst / "build-ca.crt")
    # the engine's layer cache keys on file modes: the same files whatever the checkout's umask
    for d, dirs, files in os.walk(dst):
        os.chmod(d, 0o755)
        for f in files:
            os.chmod(os.path.join(d, f), 0o644)
    return dst


# ------------------------------------------------------------------------------------------------ a run
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _override(ctx: Path, profile: str, dma: bool) -> Path | None:
    """A compose override for what this run adds: the host's /dev/cpu_dma_latency in the side containers."""
    if not dma:
        return None
    lines = ["services:"]
    for name in SIDES[profile]:
        lines += [f"  {name}:", f"    devices: [\"{DMA}:{DMA}\"]"]
    f = ctx / "docker-compose.override.yml"
    f.write_text("\n".join(lines) + "\n")
    return f


@dataclass
class Run:
    profile: str
    out: Path
    rc: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    relay: dict | None = None
    notes: list = field(default_factory=list)
    leftover: dict = field(default_factory=dict)
    host_health: str = ""
    estop: str = ""
    loadavg: str = ""                                # the machine's load averages after the run
    warnings: dict = field(default_factory=dict)     # service -> the warning lines it printed


def _compose(e: Engine, ctx: Path, project: str, files, *args) -> list:
    cmd = [e.compose, "--ansi", "never", "-p", project, "--project-directory", str(ctx)]
    for f in files:
        cmd += ["-f", str(f)]
    return cmd + list(args)


def run(e: Engine, base: str, out: Path, profile: str = "inline", project: str | None = None,
        image: str = TEST_IMAGE, ca: str | None = HOST_CA, rt: bool = True, side_timeout_s: float = 90.0,
        host_check: bool = True, echo=None, src: Path = ROOT, dma_latency: bool = True,
        rt_period_us: int = RT_PERIOD_US, estop_after_s: float | None = None) -> Run:
    """Build and run the compose demo (``profile`` inline or relay) with the run folder ``out``; always tears
    down. ``host_check``: a Zenoh client on the host asks for the slave's token through its published port;
    ``estop_after_s``: that long after both loops run, ``teleop estop`` on the host stops both sides through the
    same port. ``echo(line)`` reports progress."""
    say = echo or (lambda s: None)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    r = Run(profile, out)
    project = project or f"teleopdemo{os.getpid()}"
    log = open(out / "compose.log", "w")
    ctx_dir = tempfile.TemporaryDirectory(prefix="teleop-compose-ctx-")
    ctx = make_context(Path(ctx_dir.name), ca, src)
    try:
        rt_why = rt_budget(e, base) if rt else "real-time budget not requested"
    except subprocess.TimeoutExpired:
        rt_why = "the real-time budget probe did not answer within 60 s"
    if rt_why:
        r.notes.append(rt_why)
    files = [ctx / "docker-compose.yml"]
    dma = rt and dma_latency and os.path.exists(DMA)
    if dma:
        r.notes.append(f"{DMA} of the host mapped into the side containers")
    ov = _override(ctx, profile, dma)
    if ov:
        files.append(ov)
    ports = {"TELEOP_SLAVE_PORT": str(free_port()), "TELEOP_LINK_PORT": str(free_port())}
    # the e-stop directory the side containers share with the host (docker-compose.yml): one per run, mode 0700
    estop_dir = out / "estop"
    estop_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    env = dict(os.environ, BASE=base, TELEOP_IMAGE=image, TELEOP_RUNS=str(out), TELEOP_ESTOP_DIR=str(estop_dir),
               **ports)
    if not rt_why:      # docker-compose.yml's variables: each side container's share of the daemon's budget
        env.update(TELEOP_CPU_RT_RUNTIME=f"{SIDE_RT_US * rt_period_us // 1000000}us",
                   TELEOP_CPU_RT_PERIOD=f"{rt_period_us}us")
    else:
        env.pop("TELEOP_CPU_RT_RUNTIME", None)
        env.pop("TELEOP_CPU_RT_PERIOD", None)
    env.pop("TELEOP_RERUN", None)
    prof = ["--profile", "relay"] if profile == "relay" else []
    sides = SIDES[profile]
    ids = {}
    try:
        t = time.monotonic()
        say(f"building {image} on {base} (docker-compose build)")
        p = _run(_compose(e, ctx, project, files, *prof, "build", sides[0]), timeout=1800, env=env, log=log)
        if p.returncode != 0:
            raise RuntimeError(f"docker-compose build failed: {(p.stderr or p.stdout).strip()[-1500:]}")
        r.seconds["build"] = round(time.monotonic() - t, 1)
        t = time.monotonic()
        say(f"starting {', '.join(SIDES[profile])}{' and link' if profile == 'relay' else ''}")
        p = _run(_compose(e, ctx, project, files, *prof, "up", "-d", "--no-build", sides[1]), timeout=180,
                 env=env, log=log)
        r.seconds["up"] = round(time.monotonic() - t, 1)
        t_up = time.monotonic()
        if p.returncode != 0:
            raise RuntimeError(f"docker-compose up failed: {(p.stderr or p.stdout).strip()[-1500:]}")
        for s in sides + (("link",) if profile == "relay" else ()):
            ids[s] = _run(_compose(e, ctx, project, files, *prof, "ps", "-q", s), env=env).stdout.strip()
        say(f"running (run folder {out})")
        t = time.monotonic()
        if host_check or estop_after_s is not None:
            # from the host, while both loops run (both tick logs grow): a Zenoh client through the slave's
            # published port, then (estop_after_s later) `teleop estop` through the same port
            r.seconds["loops_seen"] = _loops_running(out, 60.0)
            ep = f"tcp/127.0.0.1:{ports['TELEOP_SLAVE_PORT']}"
        if host_check:
            h = subprocess.run([sys.executable, "-m", "link.health", "--session", "compose", "--role", "slave",
                                "--connect", ep, "--timeout-s", "5"],
                               capture_output=True, text=True, timeout=60, cwd=ROOT)
            r.host_health = f"rc {h.returncode}: {(h.stdout + h.stderr).strip()}"
        if estop_after_s is not None:
            time.sleep(max(0.0, estop_after_s - (time.monotonic() - t) + (r.seconds["loops_seen"] or 0)))
            r.seconds["estop_at"] = round(time.monotonic() - t_up, 1)
            teleop = Path(sys.executable).with_name("teleop")
            cmd = [str(teleop)] if teleop.exists() else [sys.executable, "-m", "teleop.cli"]
            h = subprocess.run(cmd + ["estop", "--session", "compose", "--connect", ep],
                               capture_output=True, text=True, timeout=60, cwd=ROOT,
                               env=dict(os.environ, TELEOP_ESTOP_DIR=str(estop_dir)))
            r.estop = f"rc {h.returncode}: {(h.stdout + h.stderr).strip()}"
        for s in sides:
            try:
                w = _run([e.docker, "wait", ids[s]], timeout=max(1.0, side_timeout_s - (time.monotonic() - t)))
                r.rc[s] = int(w.stdout.strip() or -1)
            except (subprocess.TimeoutExpired, ValueError):
                r.rc[s] = None
                r.notes.append(f"{s} still running after {side_timeout_s:g} s")
        r.seconds["sides"] = round(time.monotonic() - t, 1)
        with contextlib.suppress(OSError):
            r.loadavg = " ".join(Path("/proc/loadavg").read_text().split()[:3])
        if profile == "relay":
            _run(_compose(e, ctx, project, files, *prof, "stop", "-t", "10", "link"), timeout=60, env=env, log=log)
            lg = _run([e.docker, "logs", ids["link"]], timeout=60)
            r.rc["link"] = int(_run([e.docker, "inspect", "-f", "{{.State.ExitCode}}", ids["link"]]).stdout or -1)
            for line in (lg.stdout + lg.stderr).splitlines():
                if line.startswith("teleop-link: {"):
                    r.relay = json.loads(line.split(": ", 1)[1])
    finally:
        for s, cid in ids.items():
            if cid:
                lg = _run([e.docker, "logs", "-t", cid], timeout=60)
                text = lg.stdout + lg.stderr
                log.write(f"---- {s} ({cid[:12]})\n{text}\n")
                r.warnings[s] = sorted({re.sub(r"^\S+Z ", "", ln) for ln in text.splitlines() if "warning:" in ln})
        t = time.monotonic()
        _run(_compose(e, ctx, project, files, *prof, "down", "--remove-orphans", "-v", "-t", "10"), timeout=120,
             env=env, log=log)
        r.seconds["down"] = round(time.monotonic() - t, 1)
        r.leftover = leftovers(e, project)
        _run([e.docker, "image", "prune", "-f", "--filter", f"label={IMAGE_LABEL}"], timeout=120, log=log)
        log.close()
        ctx_dir.cleanup()
    return r


def _loops_running(out: Path, timeout_s: float) -> float | None:
    """Seconds until both sides' tick logs (written while their loops run) have grown, or None on timeout."""
    t0 = time.monotonic()
    logs = [out / s / f"{s}.ticklog" for s in ("master", "slave")]
    first = None
    while time.monotonic() - t0 < timeout_s:
        sizes = [f.stat().st_size if f.exists() else 0 for f in logs]
        if first is not None and all(b > a > 0 for a, b in zip(first, sizes)):
            return round(time.monotonic() - t0, 1)
        if all(sizes):
            first = first or sizes
        time.sleep(0.5)
    return None


def leftovers(e: Engine, project: str) -> dict:
    lab = f"label=com.docker.compose.project={project}"
    c = _run([e.docker, "ps", "-aq", "--filter", lab]).stdout.split()
    n = _run([e.docker, "network", "ls", "-q", "--filter", lab]).stdout.split()
    return {"containers": c, "networks": n}


# ------------------------------------------------------------------------------------------------ verdicts
def rerun_binary() -> str | None:
    venv = ROOT / ".venv"
    for c in (venv / "lib" / "python3.11" / "site-packages" / "rerun_cli" / "rerun", venv / "bin" / "rerun"):
        if os.access(c, os.X_OK):
            return str(c)
    return shutil.which("rerun")


def check(r: Run) -> tuple[dict, list]:
    """The demo's verdicts for a run (../shared/checks/demo): ``(facts, problems)``; no problems = pass."""
    facts = {"profile": r.profile, "rc": r.rc, "seconds": r.seconds, "notes": r.notes, "warnings": r.warnings,
             "loadavg": r.loadavg}
    bad = []
    for side in ("master", "slave"):
        try:
            s = json.loads((r.out / side / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            bad.append(f"{side}: no summary.json ({exc})")
            continue
        got = s.get("messages_received")
        f = {"messages_received": got, "deadline_miss_ratio": s.get("deadline_miss_ratio"),
             "ticks_run": s.get("ticks_run"), "ticks_logged": s.get("ticks_logged"), "pid": s.get("pid"),
             "zenoh_id": s.get("zenoh_id"), "clock": {k: (s.get("clock") or {}).get(k) for k in
                                                      ("misses", "lateness_p99_us", "lateness_max_us",
                                                       "busy_p99_us", "wake_delay_max_us")}}
        if not (isinstance(got, int) and got > 0):
            bad.append(f"{side}: messages_received {got!r}")
        if not (s.get("pid") and s.get("zenoh_id")):
            bad.append(f"{side}: no pid / zenoh_id in summary.json")
        if s.get("ticks_logged") != s.get("ticks_run"):
            bad.append(f"{side}: ticks_logged {s.get('ticks_logged')} != ticks_run {s.get('ticks_run')}")
        if side == "slave":
            m = s.get("metrics") or {}
            peak, lim = m.get("peak_slave_force"), m.get("force_limit")
            f.update(peak_slave_force=peak, force_limit=lim)
            if not (isinstance(peak, float) and isinstance(lim, (int, float)) and peak <= 1.1 * lim):
                bad.append(f"slave: peak force {peak!r} not within 1.1 x the force limit {lim!r}")
        facts[side] = f
    for s, rc in r.rc.items():
        if rc != 0:
            bad.append(f"{s}: exit code {rc}")
    rrds = sorted(glob.glob(str(r.out / "**" / "*.rrd"), recursive=True))
    rerun = rerun_binary()
    ok, text = 0, ""
    if rerun is None:
        bad.append("no rerun binary to verify the recordings")
    else:
        for f in rrds:
            if _run([rerun, "rrd", "verify", f], timeout=120).returncode == 0:
                ok += 1
                text += _run([rerun, "rrd", "print", "-v", f], timeout=120).stdout
    facts["rrd"] = f"{ok}/{len(rrds)} verified"
    if not rrds or ok != len(rrds):
        bad.append(f"recordings: {facts['rrd']}")
    if rrds and not ("master" in text and "slave" in text):
        bad.append("recordings: not both sides in them")
    if r.leftover.get("containers") or r.leftover.get("networks"):
        bad.append(f"left running: {r.leftover}")
    if r.host_health:
        facts["host_health"] = r.host_health
    if r.estop:
        facts["estop"] = {"command": r.estop}
        for side in ("master", "slave"):
            try:
                ev = json.loads((r.out / side / "summary.json").read_text())["estop"]["events"]
            except (OSError, ValueError, KeyError, TypeError):
                ev = None
            facts["estop"][side] = ev
            if not ev or ev[0].get("kind") != "stop":
                bad.append(f"{side}: no emergency stop from the host ({r.estop}; events {ev})")
    if r.profile == "relay":
        c = {d: ((r.relay or {}).get(d) or {}).get("counters") for d in ("to_slave", "to_master")}
        facts["relay"] = c
        if not all(v and v.get("delivered", 0) > 0 for v in c.values()):
            bad.append(f"relay: frames forwarded {c}")
    facts["problems"] = bad
    (r.out / "compose-check.json").write_text(json.dumps(facts, indent=1, default=str))
    return facts, bad


@contextlib.contextmanager
def machine_lock(timeout_s: float = 600.0):
    """One compose demo at a time on this machine (they share the engine, the CPUs and the base image)."""
    with open(LOCK, "w") as f:
        end = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > end:
                    raise Unavailable(f"another compose demo holds {LOCK} for over {timeout_s:g} s") from None
                time.sleep(1)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


# ------------------------------------------------------------------------------------------------ make compose-demo
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="make compose-demo", description="Build the image, run the compose demo, "
                                 "check it like `make demo`, print the run folder, tear everything down.")
    ap.add_argument("--base", default=os.environ.get("BASE") or "python:3.11-slim",
                    help="the image's base (default $BASE or python:3.11-slim; 'local' = the debootstrap base "
                         f"{BASE_TAG}, made when missing)")
    ap.add_argument("--relay", action="store_true", help="the relay profile (master -> link -> slave)")
    ap.add_argument("--out", default=None, help="run folder (default runs/compose-TIMESTAMP)")
    ap.add_argument("--image", default="teleop-smc:latest", help="image tag (default teleop-smc:latest)")
    ap.add_argument("--ca", default=HOST_CA, help=f"CA bundle pip trusts in the build (default {HOST_CA}; "
                                                  "'' for none)")
    ap.add_argument("--no-rt", action="store_true", help="no real-time budget for the side containers")
    a = ap.parse_args(argv)
    out = Path(a.out or ROOT / "runs" / f"compose-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        e = engine(start=False)
    except Unavailable as exc:
        print(f"compose-demo: {exc}", file=sys.stderr)
        return 2
    try:
        with machine_lock():
            base = a.base
            if base == "local":
                base = ensure_base(e, None)
            elif not _present(e, base):
                print(f"compose-demo: base {base} is not on this engine: the build will try to pull it "
                      "(BASE=local builds on a Debian base made here with debootstrap)", flush=True)
            r = run(e, base, out, "relay" if a.relay else "inline", project=f"teleopdemo{os.getpid()}",
                    image=a.image, ca=a.ca or None, rt=not a.no_rt, echo=lambda s: print(f"compose-demo: {s}",
                                                                                          flush=True))
    except (Unavailable, RuntimeError) as exc:
        print(f"compose-demo: {exc}", file=sys.stderr)
        return 1
    facts, bad = check(r)
    for side in ("master", "slave"):
        f = facts.get(side) or {}
        if f:
            print(f"compose-demo: {side}: {f['ticks_run']} ticks, deadline misses "
                  f"{100 * (f['deadline_miss_ratio'] or 0):.2f} %, received "
                  f"{f['messages_received']} messages")
    if "slave" in facts and facts["slave"].get("peak_slave_force") is not None:
        print(f"compose-demo: peak slave force {facts['slave']['peak_slave_force'] * 1e3:.2f} mN·m "
              f"(limit {facts['slave']['force_limit'] * 1e3:.1f})")
    if facts.get("relay"):
        print(f"compose-demo: relay forwarded {facts['relay']}")
    for s, ws in r.warnings.items():
        for w in ws:
            print(f"compose-demo: {s} printed: {w}")
    for n in r.notes:
        print(f"compose-demo: note: {n}")
    left = r.leftover.get("containers") or r.leftover.get("networks")
    print(f"compose-demo: recordings {facts['rrd']}; left running: {r.leftover if left else 'nothing'}")
    for b in bad:
        print(f"compose-demo: FAILED: {b}")
    print(f"run folder: {r.out}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
