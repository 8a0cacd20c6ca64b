"""``teleop sweep --cluster ADDRESS`` on a real local Dask cluster (experiments/cluster.py).

The cluster is what users start: a ``dask scheduler`` process and a ``dask worker`` nanny with two worker
processes of one thread each, on loopback (no mock). The oracle for the cluster's records is the local pool
(and the in-process runner) on the same grid and seeds: equal apart from ``wall_time_s``.
"""

import json
import os
import signal
import socket
import threading
import time

import pytest

from common.config import ConfigError, apply_overrides
from experiments import cluster as cl
from experiments import sweep
from link.scenario import BilateralScenario
from teleop import cli

pytest.importorskip("distributed", reason="the cluster extra (pip install -e '.[cluster]'; part of .[dev])")

SHORT = ["duration_s=0.5", "hold_window_s=[0.3, 0.4]",
         "master.hand.intent.times_s=[0.0, 0.02, 0.25, 0.35, 0.45, 0.5]",
         "master.hand.intent.values=[0.0, 0.0, 1.25, 1.25, 0.0, 0.0]"]
GRID = ["--arch", "a,b,c", "--delay-ms", "0,20", "--loss", "0,0.2", "--vary", "master.hand.stiffness=0.1,0.5"]


def strip(recs):
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in recs]


@pytest.fixture(scope="module")
def local_cluster(tmp_path_factory):
    with cl.LocalCluster(n_workers=2, directory=tmp_path_factory.mktemp("dask")) as c:
        yield c


@pytest.fixture(scope="module")
def local_pool_results(tmp_path_factory, run_cli):
    out = tmp_path_factory.mktemp("pool") / "run"
    argv = ["sweep", *GRID, "--workers", "2", "--out", str(out), "--no-progress", "--plots", "none"]
    for s in SHORT:
        argv += ["--set", s]
    code, _, err = run_cli(argv)
    assert code == 0, err
    return json.loads((out / "results.json").read_text())


@pytest.mark.parametrize("bad", ["", "localhost", "tcp://", "http://h:1", "h:0", "h:70000", "h:port", "a b:1"])
def test_a_bad_address_is_named(bad):
    with pytest.raises(ConfigError, match="not a scheduler address"):
        cl.normalise_address(bad)


def test_addresses_are_normalised():
    assert cl.normalise_address("10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    assert cl.normalise_address(" tls://sched.lab:8786 ") == "tls://sched.lab:8786"
    assert cl.normalise_address("[::1]:8786") == "tcp://[::1]:8786"


def test_no_scheduler_there_is_a_clear_error():
    with socket.socket() as s:          # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    threads = threading.active_count()
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"no Dask scheduler answered within 2 s.*dask scheduler"):
        cl.connect(f"127.0.0.1:{port}", timeout_s=2.0)
    assert time.monotonic() - t0 < 30
    # no thread left behind: a second thread makes later local sweeps in this process spawn their workers
    # instead of forking them (seen: a test of a crashing forked worker then failed)
    assert threading.active_count() == threads
    assert sweep.start_method() == "fork"


def test_cli_refuses_workers_with_cluster(capsys):
    code = cli.main(["sweep", "--cluster", "127.0.0.1:8786", "--workers", "2", "--no-progress"])
    assert code == 2
    assert "drop --workers" in capsys.readouterr().err


def test_cluster_sweep_equals_the_local_pool(local_cluster, local_pool_results, tmp_path, run_cli):
    out = tmp_path / "run"
    argv = ["sweep", *GRID, "--cluster", local_cluster.address, "--out", str(out), "--no-progress",
            "--plots", "none"]
    for s in SHORT:
        argv += ["--set", s]
    code, stdout, err = run_cli(argv)
    assert code == 0, err
    recs = json.loads((out / "results.json").read_text())
    assert len(recs) == 24 and all(r["error"] is None for r in recs)
    assert strip(recs) == strip(local_pool_results)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["start_method"] == f"cluster {local_cluster.address}"
    assert meta["cluster"]["n_workers"] == 2 and meta["cluster"]["slots"] == 2
    assert meta["cluster"]["workers_profiling"] == 0       # LocalCluster turns the profiler off
    assert meta["workers"] == 2
    assert "on 2 workers" in stdout
    # the journal was written here, one line per run, as on the local pool
    assert len((out / sweep.JOURNAL_FILE).read_text().splitlines()) == 24


def test_resume_on_the_cluster_goes_on_from_a_killed_local_sweep(local_cluster, local_pool_results, tmp_path, run_cli):
    out = tmp_path / "run"
    argv = ["sweep", *GRID, "--workers", "1", "--out", str(out), "--no-progress", "--plots", "none"]
    for s in SHORT:
        argv += ["--set", s]
    assert run_cli(argv)[0] == 0
    journal = out / sweep.JOURNAL_FILE
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join(lines[:10]) + "\n" + lines[10][:25])     # killed while writing run 11
    code, stdout, err = run_cli(["sweep", "--resume", str(out), "--cluster", local_cluster.address,
                              "--no-progress", "--plots", "none"])
    assert code == 0, err
    assert "line 11 is incomplete" in err
    assert "10 kept from before, 14 run now" in stdout
    assert strip(json.loads((out / "results.json").read_text())) == strip(local_pool_results)


def test_a_worker_running_other_sources_is_refused(local_cluster, monkeypatch):
    real = cl.identity()
    monkeypatch.setattr(cl, "identity", lambda: dict(real, sources="0" * 24))
    with pytest.raises(ConfigError, match=r"worker tcp://127\.0\.0\.1:\d+ runs other sources"):
        cl.connect(local_cluster.address, timeout_s=10)
    monkeypatch.setattr(cl, "identity", lambda: dict(real, versions=dict(real["versions"], numpy="0.0")))
    with pytest.raises(ConfigError, match=r"has other versions: numpy .* \(here 0\.0\)"):
        cl.connect(local_cluster.address, timeout_s=10)


def test_a_worker_killed_mid_sweep_loses_no_run(local_cluster, tmp_path):
    """SIGKILL one worker process after the first runs came back: the nanny starts a new one, the scheduler
    runs the lost work again, and every record equals the in-process runner's."""
    base = apply_overrides(BilateralScenario(), SHORT)
    from distributed import Client

    with Client(local_cluster.address, set_as_default=False) as c:
        pids = sorted(c.run(os.getpid).values())
    assert len(pids) == 2
    out = tmp_path / "run"
    killed = []

    def killer():
        journal = out / sweep.JOURNAL_FILE
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            if journal.is_file() and len(journal.read_text().splitlines()) >= 3:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
                return
            time.sleep(0.01)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    archs, delays, losses = ["a", "b", "c"], [0.0, 5.0, 20.0], [0.0, 0.2]
    recs = sweep.run_sweep(base, archs, delays, losses, out_dir=out, progress=False, plots=False,
                           cluster=local_cluster.address)
    th.join(5)
    assert killed, "the journal never reached 3 runs"
    ref = sweep.run_sweep(base, archs, delays, losses, workers=1, progress=False, plots=False)
    assert all(r["error"] is None for r in recs), [r["error"] for r in recs if r["error"]]
    assert strip(recs) == strip(ref)
    with Client(local_cluster.address, set_as_default=False) as c:      # the nanny replaced the killed one
        c.wait_for_workers(2, timeout=60)
        assert killed[0] not in c.run(os.getpid).values()


def test_nothing_is_left_running_in_this_process():
    """Last in the module: every client above was closed with its event-loop thread, so the local pool of the
    sweeps that follow in this process still forks its workers."""
    assert [t.name for t in threading.enumerate()] == ["MainThread"]
    assert sweep.start_method() == "fork"
