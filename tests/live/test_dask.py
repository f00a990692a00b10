"""sweep and simulate on a real Dask cluster: a scheduler and workers started as processes on
loopback give the same numbers, bit for bit, as the serial run of the same seed (each batch of runs
draws from its own SeedSequence stream, and batches are added up in their order). And a sweep
cut short keeps its finished points: ``--resume`` runs only the others and gives the same rows."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import PAPER_TOML, spawn, wait_for
from helpers import sdnloop as _cli

from sdnloop.session import free_port

pytest.importorskip("distributed")

#: The tests of the module's cluster (a scheduler and two workers): one worker of the suite starts it once.
CLUSTER = pytest.mark.xdist_group("dask-cluster")


def _dask_exe() -> str:
    exe = Path(sys.executable).with_name("dask")
    return str(exe) if exe.exists() else shutil.which("dask") or "dask"


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """``dask scheduler`` and ``dask worker --nworkers 2 --nthreads 1`` on 127.0.0.1, free ports."""

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = tmp_path_factory.mktemp("dask")
    procs: list[subprocess.Popen] = []
    try:
        sched_err = (logs / "scheduler.err").open("w")
        procs.append(subprocess.Popen([_dask_exe(), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=sched_err))
        worker_err = (logs / "worker.err").open("w")
        procs.append(subprocess.Popen([_dask_exe(), "worker", address, "--nworkers", "2", "--nthreads", "1",
                                       "--host", "127.0.0.1", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=worker_err))
        _wait_for_cluster(address, 2, logs / "scheduler.err", logs / "worker.err")
        yield address
    finally:
        _stop(procs)


def _wait_for_cluster(address: str, workers: int, *logs: Path) -> None:
    """Until the scheduler at ``address`` takes a client and has ``workers`` workers: Dask's own
    waits (its client retries the connection, ``wait_for_workers`` waits for them to join)."""
    from distributed import Client

    try:
        with Client(address, timeout=60) as client:
            client.wait_for_workers(workers, timeout=90)
    except (OSError, TimeoutError) as exc:
        words = "\n".join(log.read_text()[-1500:] for log in logs)
        pytest.fail(f"no dask cluster of {workers} workers at {address}: {exc}\n{words}")


def _stop(procs: list[subprocess.Popen]) -> None:
    """Terminate the processes (last started first), killing any that does not end in 20 s."""
    for proc in reversed(procs):
        if proc.poll() is None:
            proc.terminate()
    for proc in reversed(procs):
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _simulate(*extra: str) -> dict:
    out = _cli("simulate", "--scenario", str(PAPER_TOML), "--steps", "30", "--runs", "5000", "--seed", "4",
               "--batch-runs", "700", "--json", *extra)
    assert out.returncode == 0, out.stderr
    assert out.stderr == ""  # --json: no progress line either
    return json.loads(out.stdout)


@CLUSTER
def test_simulate_on_a_dask_cluster_matches_serial_bitwise(scheduler):
    serial = _simulate()
    remote = _simulate("--scheduler", scheduler)
    local4 = _simulate("--workers", "4")
    assert serial["backend"] == {"backend": "serial", "workers": 1}
    assert remote["backend"]["workers"] == 2 and local4["backend"]["workers"] == 4
    for key in ("ms", "ms_lo", "ms_hi", "band_trusted", "dropout_rate", "cost"):
        assert remote[key] == serial[key], key
        assert local4[key] == serial[key], key
    import sdnloop

    from_python = sdnloop.simulate(sdnloop.Loop.from_scenario(PAPER_TOML), runs=5000, steps=30, seed=4,
                                   batch_runs=700, scheduler=scheduler)
    assert from_python.summary["backend"]["workers"] == 2
    for key in ("ms", "band_trusted", "dropout_rate"):
        assert from_python.summary[key] == serial[key], key


def _sweep(out: Path, *extra: str) -> dict:
    res = _cli("sweep", "--scenario", str(PAPER_TOML), "--param", "d=1:3:3", "--param", "rate=0.4,0.6",
               "--steps", "30", "--runs", "1500", "--batch-runs", "600", "--out", str(out), "--json", *extra)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def _numbers(payload: dict) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "log"} for row in payload["rows"]]


@CLUSTER
def test_a_sweep_from_python_on_the_cluster_is_the_commands(scheduler, tmp_path):
    import sdnloop

    loop = sdnloop.Loop.from_scenario(PAPER_TOML)
    swept = sdnloop.sweep(loop, {"d": "1:3:3", "rate": "0.4,0.6"}, steps=30, runs=1500, batch_runs=600,
                          scheduler=scheduler, out=tmp_path / "py")
    assert swept.summary["backend"]["workers"] == 2 and len(swept.rows) == 6
    assert _numbers(swept.summary) == _numbers(_sweep(tmp_path / "cli"))


@CLUSTER
def test_sweep_on_a_dask_cluster_matches_serial_and_resume_skips_saved_points(scheduler, tmp_path):
    serial = _sweep(tmp_path / "serial")
    remote = _sweep(tmp_path / "remote", "--scheduler", scheduler)
    assert remote["backend"]["workers"] == 2
    assert _numbers(remote) == _numbers(serial)
    assert (tmp_path / "remote" / "sweep.csv").read_text() == (tmp_path / "serial" / "sweep.csv").read_text()
    # an interrupted run: the saved file holds its settings and the first 4 of 6 points
    saved = tmp_path / "serial" / "points.jsonl"
    lines = saved.read_text().splitlines()
    assert len(lines) == 7
    saved.write_text("\n".join(lines[:5]) + "\n" + lines[5][: len(lines[5]) // 2])  # cut mid-line
    again = _sweep(tmp_path / "serial", "--resume", "--scheduler", scheduler)
    assert again["resumed"] == 4
    assert _numbers(again) == _numbers(serial)
    # the file is written anew: its settings and all 6 points, the cut line gone; the resumed rows
    # are the rows a fresh run writes
    assert len(saved.read_text().splitlines()) == 7
    assert _sweep(tmp_path / "serial", "--resume")["resumed"] == 6
    assert (tmp_path / "serial" / "sweep.csv").read_text() == (tmp_path / "remote" / "sweep.csv").read_text()
    other = _cli("sweep", "--scenario", str(PAPER_TOML), "--param", "d=1:3:3", "--param", "rate=0.4,0.6",
                 "--steps", "30", "--runs", "1000", "--out", str(tmp_path / "serial"), "--resume")
    assert other.returncode == 2 and "runs" in other.stderr and "Traceback" not in other.stderr


def test_ctrl_c_keeps_the_finished_points_and_resume_runs_only_the_rest(tmp_path):
    """SIGINT (Ctrl-C) in the middle of a serial sweep: exit 130, the finished points are saved, and
    --resume runs only the others, ending with every point."""
    import signal

    out = tmp_path / "cut"
    cmd = [sys.executable, "-m", "sdnloop", "sweep", "--scenario", str(PAPER_TOML), "--param",
           "rate=0.3:0.9:16", "--steps", "60", "--runs", "3000", "--out", str(out), "--quiet"]
    # as a terminal's Ctrl-C finds it: a test run started in the background of a non-interactive
    # shell has SIGINT ignored, which the sweep would inherit and keep (as it should)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        saved = out / "points.jsonl"
        # the points file another process writes sends no event: a poll
        started = wait_for(lambda: saved.exists() and len(saved.read_text().splitlines()) >= 4, timeout=120.0)
        assert started, "no point finished in 120 s"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 130, err
    done = len(saved.read_text().splitlines()) - 1
    assert 3 <= done < 16  # cut in the middle: some points saved, some left
    res = _cli(*cmd[3:], "--resume", "--json")
    assert res.returncode == 0, res.stderr
    payload = json.loads(res.stdout)
    assert payload["resumed"] == done and payload["points"] == 16
    assert all("error" not in row for row in payload["rows"])


def test_a_worker_lost_mid_sweep_costs_no_point_and_no_number(tmp_path):
    """Two single workers (no nanny, so a kill is final); once points are coming in, the one that
    holds a task of the sweep is killed: the scheduler reruns what it held on the other, and the
    sweep ends with the serial run's rows."""
    import signal

    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    err = (tmp_path / "dask.err").open("w")
    try:
        procs.append(subprocess.Popen([_dask_exe(), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=err))
        for _ in range(2):
            procs.append(subprocess.Popen([_dask_exe(), "worker", address, "--nthreads", "1", "--no-nanny",
                                           "--host", "127.0.0.1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=err))
        _wait_for_cluster(address, 2, tmp_path / "dask.err")
        workers = {proc.pid: proc for proc in procs[1:]}
        args = ["sweep", "--scenario", str(PAPER_TOML), "--param", "rate=0.3:0.9:6", "--steps", "30",
                "--runs", "1500", "--batch-runs", "500", "--json"]
        out = tmp_path / "remote"
        sweep = spawn(*args, "--out", str(out), "--scheduler",
                      address, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(sweep)  # stopped with the cluster if the test fails before it ends
        saved = out / "points.jsonl"

        with Client(address, timeout=60) as client:
            pids = client.run(os.getpid)  # each worker's address and its process

            def busy_worker() -> int | None:
                """Once a point is saved, the pid of a worker the scheduler has given a task."""
                if not (saved.exists() and len(saved.read_text().splitlines()) >= 2):
                    return None
                return next((pids[a] for a, keys in client.processing().items() if keys), None)

            # a file another process writes, and what the scheduler reports only when asked: a poll
            victim = wait_for(busy_worker, timeout=120.0)
            assert victim in workers, "no point saved while a worker held a task"
            workers[victim].send_signal(signal.SIGKILL)
            assert len(saved.read_text().splitlines()) - 1 < 6  # mid-sweep: points were left to run
        stdout, stderr = sweep.communicate(timeout=240)
        assert sweep.returncode == 0, stderr
        assert workers[victim].wait(timeout=10) == -signal.SIGKILL
        remote = json.loads(stdout)
        serial = json.loads(_cli(*args, "--out", str(tmp_path / "serial")).stdout)
        assert remote["points"] == 6 and _numbers(remote) == _numbers(serial)
    finally:
        _stop(procs)
