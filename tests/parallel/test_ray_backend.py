"""The Ray backend against a real Ray head on 127.0.0.1 (started here, stopped at the end).

Everything stays on the loopback interface and away from the user's own Ray: the head and every
driver (this process and the ``ampc`` subprocesses) run with

* ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which makes Ray advertise and bind 127.0.0.1 instead of
  the machine's network address (Ray reads it when it is imported);
* ``RAY_AUTH_MODE=token`` with a fresh ``RAY_AUTH_TOKEN``: Ray >= 2.5x turns token authentication
  on for clusters it starts, and a driver given an explicit address must then be told the token.
"""

import importlib.util
import json
import math
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ampc.data import Dataset, sample_initial_states, table_hash
from ampc.errors import AmpcError, PlantError
from tests.inprocess import run_ampc

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="Ray is not installed (pip install 'ampc[ray]')")
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="finds Ray's processes through /proc (Linux)")
# one worker runs every test here, in order (pytest -n N --dist loadgroup): they share one Ray head
pytestmark = [pytest.mark.ray, pytest.mark.xdist_group("ray")]

EPISODES, STEPS, SEED = 8, 300, 3  # 8 chunks of ~0.6 s each: long enough to kill a worker mid-chunk
RAY_BIN = Path(sys.executable).with_name("ray")
RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0",
           "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}


# ---------------------------------------------------------------------- helpers
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _procs() -> dict[int, tuple[int, str, str]]:
    """pid -> (ppid, state, command line) of every process."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        out[int(d)] = (int(rest[1]), rest[0], cmd)
    return out


def _descendants(roots: set[int], procs: dict) -> set[int]:
    found, grew = set(roots), True
    while grew:
        new = {pid for pid, (ppid, _, _) in procs.items() if ppid in found and pid not in found}
        found |= new
        grew = bool(new)
    return found


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class Head:
    """A Ray head started by ``ray start`` with its own temporary directory."""

    def __init__(self, temp_dir: str, port: int) -> None:
        self.temp_dir, self.port = temp_dir, port
        self.address = f"127.0.0.1:{port}"

    def processes(self) -> set[int]:
        """Every live process of this cluster: its daemons (found by their temp dir) and their children."""
        procs = _procs()
        me = {os.getpid(), os.getppid()}
        roots = {pid for pid, (_, state, cmd) in procs.items()
                 if f"{self.temp_dir}/session_" in cmd and state != "Z" and pid not in me}
        return {pid for pid in _descendants(roots, procs) if procs[pid][1] != "Z"}

    def workers_running(self, task_name: str) -> list[int]:
        """Worker processes of this cluster that are running ``task_name`` now."""
        procs = _procs()
        raylets = {pid for pid, (_, _, cmd) in procs.items()
                   if f"{self.temp_dir}/session_" in cmd and os.path.basename(cmd.split(" ")[0]) == "raylet"}
        return [pid for pid in _descendants(raylets, procs) - raylets
                if procs[pid][2].startswith(f"ray::{task_name}") and procs[pid][1] != "Z"]

    def stop(self) -> None:
        """Ends this cluster's processes by id, in ``ray stop``'s order: the raylet, the rest, the GCS.

        (``ray stop`` itself would end every Ray process on the machine, not only this cluster's.)
        """
        procs = _procs()
        pids = self.processes()
        exe = lambda pid: os.path.basename(procs.get(pid, (0, "", ""))[2].split(" ")[0])  # noqa: E731
        raylet = {p for p in pids if exe(p) == "raylet"}
        gcs = {p for p in pids if exe(p) == "gcs_server"}
        for bucket in (raylet, pids - raylet - gcs, gcs):
            for sig in (signal.SIGTERM, signal.SIGKILL):
                for pid in bucket:
                    try:
                        os.kill(pid, sig)
                    except OSError:
                        pass
                deadline = time.time() + 5.0
                while time.time() < deadline and any(_alive(p) for p in bucket):
                    time.sleep(0.05)
                bucket = {p for p in bucket if _alive(p)}
                if not bucket:
                    break
        # workers started since (children of the raylet) end with it; anything left goes now
        for pid in self.processes():
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def _env() -> dict:
    return {**os.environ, **RAY_ENV}


def _ampc(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ampc.cli", *args], capture_output=True, text=True,
                          env=_env(), timeout=timeout)


def _collect_args(out: Path, *extra: str) -> list[str]:
    return ["collect", "--out", str(out), "--episodes", str(EPISODES), "--steps", str(STEPS), "--seed", str(SEED),
            "--chunk-episodes", "1", "--workers", "2", "--quiet", *extra]


def _same_data(a: Dataset, b: Dataset) -> None:
    assert a.rows == b.rows == EPISODES * STEPS
    assert a.content_hash == b.content_hash
    ta, tb = a.table(), b.table()
    assert table_hash(ta) == table_hash(tb)
    assert ta.drop(["solve_time_s"]).equals(tb.drop(["solve_time_s"]))


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module", autouse=True)
def ray_env():
    """RAY_ENV for this module's tests (before any of them imports Ray), undone afterwards."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("RAY_ADDRESS", raising=False)
        mp.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
        for k, v in RAY_ENV.items():
            mp.setenv(k, v)
        yield


@pytest.fixture(scope="module")
def head(ray_env):
    if not HAVE_RAY:
        pytest.skip("Ray is not installed (pip install 'ampc[ray]')")
    if not os.path.isdir("/proc/self"):
        pytest.skip("finds Ray's processes through /proc (Linux)")
    ray_bin = str(RAY_BIN) if RAY_BIN.exists() else shutil.which("ray")
    if ray_bin is None:
        pytest.skip("the `ray` command is not installed beside this Python")
    temp_dir = tempfile.mkdtemp(prefix="ampc-ray-", dir="/tmp")  # short: Ray's Unix sockets live below it
    port = _free_port()
    cmd = [ray_bin, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
           "--num-gpus=0", "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp_dir}",
           f"--dashboard-agent-listen-port={_free_port()}"]
    h = Head(temp_dir, port)
    try:
        started = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=120)
        assert started.returncode == 0, f"`ray start --head` failed:\n{started.stdout[-3000:]}\n{started.stderr[-3000:]}"
        yield h
    finally:
        h.stop()
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def local_collect(tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "ds"
    done = _ampc(*_collect_args(out, "--backend", "local"))
    assert done.returncode == 0, done.stderr
    return Dataset.open(out)


# ---------------------------------------------------------------------- errors without a cluster
def test_missing_ray_is_one_line_error(monkeypatch):
    from ampc.parallel import make_executor

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(AmpcError, match=r"pip install 'ampc\[ray\]'"):
        make_executor(2, "ray", None)


@needs_ray
def test_unreachable_address_is_one_line_error(tmp_path):
    from ampc.parallel.ray_backend import RayExecutor

    port = _free_port()  # nothing listens there
    t0 = time.perf_counter()
    with pytest.raises(AmpcError, match=rf"cannot reach a Ray cluster at 127\.0\.0\.1:{port}"):
        RayExecutor(2, address=f"127.0.0.1:{port}")
    with pytest.raises(AmpcError, match="HOST:PORT"):
        RayExecutor(2, address="no-port-here")
    # the command line in this process (RAY_ENV is set here too): no 4 s interpreter start
    rc, _, err = run_ampc(*_collect_args(tmp_path / "ds", "--backend", "ray", "--address", f"127.0.0.1:{port}"))
    assert rc == 2
    assert "cannot reach a Ray cluster" in err and "Traceback" not in err
    assert time.perf_counter() - t0 < 60


# ---------------------------------------------------------------------- in-process executor
@needs_ray
def test_local_instance_runs_tasks_and_stops(monkeypatch):
    import ray

    from ampc.parallel.ray_backend import RayExecutor

    temp_dir = tempfile.mkdtemp(prefix="ampc-ray-", dir="/tmp")
    monkeypatch.setenv("RAY_TMPDIR", temp_dir)  # the local instance's files, not /tmp/ray
    try:
        _run_on_local_instance(ray, RayExecutor)
    finally:
        shutil.rmtree(temp_dir, ignore_errors=True)


def _run_on_local_instance(ray, RayExecutor) -> None:
    from ampc.plants import load_plant

    with RayExecutor(2) as ex:
        assert ex.started_local and ex.workers == 2 and ex.max_in_flight == 4
        assert ray.cluster_resources().get("CPU") == 2
        got = dict(ex.run(math.sqrt, [float(i * i) for i in range(10)]))
        assert got == {i: float(i) for i in range(10)}
        assert list(ex.run(math.sqrt, [])) == []
        # an AmpcError raised by the work reaches the caller as itself (one line), not retried
        with pytest.raises(PlantError, match="unknown plant 'nope'"):
            list(ex.run(load_plant, ["nope"]))
    assert not ray.is_initialized()


@needs_ray
def test_connect_to_head_and_disconnect(head):
    import ray

    from ampc.parallel.ray_backend import RayExecutor

    daemons = {pid for pid in head.processes() if head.temp_dir in _procs().get(pid, (0, "", ""))[2]}
    ex = RayExecutor(None, address=head.address)
    try:
        assert not ex.started_local and ex.workers == 2  # the cluster's CPUs
        assert dict(ex.run(abs, [-3, 4, -5])) == {0: 3, 1: 4, 2: 5}
    finally:
        ex.close()
    assert not ray.is_initialized()
    assert daemons and all(_alive(pid) for pid in daemons)  # disconnected, the head left running

    with RayExecutor(2, address=head.address) as again:
        assert dict(again.run(abs, [-1])) == {0: 1}


# ---------------------------------------------------------------------- the CLI on a cluster
@needs_ray
def test_collect_on_ray_equals_local(head, local_collect, tmp_path):
    done = _ampc(*_collect_args(tmp_path / "ds", "--backend", "ray", "--address", head.address))
    assert done.returncode == 0, done.stderr
    ds = Dataset.open(tmp_path / "ds")
    _same_data(ds, local_collect)
    assert ds.manifest["info"]["backend"] == "ray" and ds.manifest["info"]["workers"] == 2


@needs_ray
def test_label_on_ray_equals_local(head, bicycle, tmp_path):
    states = sample_initial_states(bicycle, 520, "inside", np.random.default_rng(7))  # two chunks: 500 + 20
    np.save(tmp_path / "states.npy", states)
    outs = {}
    for backend in ("local", "ray"):
        outs[backend] = tmp_path / f"{backend}.parquet"
        extra = ["--address", head.address] if backend == "ray" else []
        done = _ampc("label", "--states", str(tmp_path / "states.npy"), "--plant", "bicycle", "--out", str(outs[backend]),
                     "--workers", "2", "--quiet", "--backend", backend, *extra)
        assert done.returncode == 0, done.stderr
    a, b = pq.read_table(outs["local"]), pq.read_table(outs["ray"])
    assert a.num_rows == b.num_rows == 520
    np.testing.assert_array_equal(np.column_stack([b.column(n).to_numpy() for n in bicycle.state_names]), states)
    assert a.drop(["solve_time_s"]).equals(b.drop(["solve_time_s"]))


@needs_ray
@needs_proc
def test_killed_worker_loses_nothing(head, local_collect, tmp_path):
    out = tmp_path / "ds"
    chunks = out / "chunks"
    run = subprocess.Popen([sys.executable, "-m", "ampc.cli", *_collect_args(out, "--backend", "ray", "--address", head.address)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    killed, written_at_kill = None, None
    try:
        deadline = time.time() + 120
        while time.time() < deadline and run.poll() is None:
            written = len(list(chunks.glob("*.parquet"))) if chunks.is_dir() else 0
            if written >= 2:
                busy = head.workers_running("_rollout_task")
                if busy:
                    killed, written_at_kill = busy[0], written
                    os.kill(killed, signal.SIGKILL)  # a worker dies in the middle of a chunk
                    break
            time.sleep(0.02)
        stdout, stderr = run.communicate(timeout=240)
    finally:
        if run.poll() is None:
            run.kill()
    assert killed is not None, f"no busy worker found to kill (run exited {run.returncode}): {stderr}"
    assert written_at_kill < EPISODES, "the kill came after the last chunk"
    assert not _alive(killed)
    assert run.returncode == 0, stderr
    ds = Dataset.open(out)
    _same_data(ds, local_collect)  # nothing lost, nothing duplicated
    assert len(list(chunks.glob("*.parquet"))) == EPISODES and not list(chunks.glob("*.tmp"))
    assert len(json.loads((out / "manifest.json").read_text())["chunks"]) == EPISODES
