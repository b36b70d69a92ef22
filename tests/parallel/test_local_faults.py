"""The local pool under faults (issue 14, section 2): each test fails without its fix."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ampc.errors import AmpcError
from ampc.parallel import LocalExecutor

SRC = str(Path(__file__).resolve().parents[2] / "src")


def _die_once(args):
    """Kill this worker the first time task ``i`` runs (a marker file remembers), else square it."""
    i, folder, victims = args
    marker = Path(folder) / f"died-{i}"
    if i in victims and not marker.exists():
        marker.write_text("")
        os.kill(os.getpid(), signal.SIGKILL)
    return i * i


def _die_always(args):
    i, victim = args
    if i == victim:
        os.kill(os.getpid(), signal.SIGKILL)
    return i * i


def _fail(i):
    if i == 2:
        raise AmpcError("the work itself failed")
    return i


def test_killed_worker_is_retried_in_a_fresh_pool(tmp_path):
    with LocalExecutor(2) as ex:
        results = dict(ex.run(_die_once, [(i, str(tmp_path), {3, 6}) for i in range(8)]))
    assert results == {i: i * i for i in range(8)}


def test_a_task_queued_when_another_killed_its_worker_is_not_blamed(tmp_path):
    # one worker, every task queued at once: task 3's death loses 3..7 (count 1 each), task 6's own
    # death then loses 6 and 7 again (count 2 > retries): they run alone, and succeed
    with LocalExecutor(1, max_in_flight=8) as ex:
        results = dict(ex.run(_die_once, [(i, str(tmp_path), {3, 6}) for i in range(8)]))
    assert results == {i: i * i for i in range(8)}


def test_worker_killed_again_is_one_line(tmp_path):
    with LocalExecutor(2) as ex:
        with pytest.raises(AmpcError, match="worker died 2 times") as exc:
            dict(ex.run(_die_always, [(i, 3) for i in range(6)]))
    assert "\n" not in str(exc.value) and "rerun the same command" in str(exc.value)
    assert exc.value.__cause__ is None and exc.value.__suppress_context__


def test_an_error_of_the_work_is_not_retried():
    with LocalExecutor(2) as ex:
        with pytest.raises(AmpcError, match="the work itself failed"):
            dict(ex.run(_fail, range(6)))


SCRIPT = """
import os, sys, time
sys.path.insert(0, {src!r})
from ampc.parallel import LocalExecutor

def work(i):
    os.write(1, f"worker {{os.getpid()}}\\n".encode())  # one write: the two workers' lines never interleave
    time.sleep({sleep})
    return i

if __name__ == "__main__":
    ex = LocalExecutor(2)
    try:
        for i, _ in ex.run(work, range(4)):
            print("done", i, flush=True)
        print("finished", flush=True)
        time.sleep(600)
    except KeyboardInterrupt:
        print("interrupted: finished chunks are saved; rerun", flush=True)
        sys.exit(130)
    finally:
        ex.close()
"""


def _as_from_a_terminal() -> None:
    """In the child before exec: Ctrl-C at its default, as in a shell.  An ignored signal stays
    ignored across exec, and the test runner's process may ignore it (so the child would too)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


#: What the command line does on SIGTERM (handled as Ctrl-C is), for :func:`_start`'s ``sigterm_handler``.
SIGTERM_AS_CTRL_C = """
    import signal

    def _term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
"""


def _start(tmp_path, sleep: float, sigterm_handler: bool = False) -> tuple[subprocess.Popen, list[int]]:
    script = tmp_path / "pool.py"
    text = textwrap.dedent(SCRIPT.format(src=SRC, sleep=sleep))
    if sigterm_handler:
        text = text.replace('if __name__ == "__main__":\n', 'if __name__ == "__main__":\n'
                            + textwrap.indent(textwrap.dedent(SIGTERM_AS_CTRL_C).strip() + "\n", "    "))
    script.write_text(text)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=_as_from_a_terminal)
    workers: set[int] = set()
    wanted = "finished" if sleep < 1 else None
    while True:
        line = proc.stdout.readline()
        assert line, f"the script ended early: {proc.stderr.read()}"
        if line.startswith("worker"):
            workers.add(int(line.split()[1]))
        if (wanted and line.startswith(wanted)) or (not wanted and len(workers) == 2):
            return proc, sorted(workers)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\nState:\tZ" not in f.read()  # a zombie has ended
    except FileNotFoundError:
        return False


def _gone(pids, within: float = 10.0) -> bool:
    deadline = time.time() + within
    while time.time() < deadline:
        if not any(_alive(p) for p in pids):
            return True
        time.sleep(0.1)
    return False


def _kill(proc: subprocess.Popen, workers: list[int]) -> None:
    """What a test leaves behind: its workers and its script's process group, killed."""
    for pid in workers:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_workers_end_with_a_killed_main_process(tmp_path, sig):
    proc, workers = _start(tmp_path, sleep=0.01)  # the workers wait for work, blocked on a pipe
    try:
        os.kill(proc.pid, sig)
        proc.wait(timeout=30)
        assert _gone(workers), "pool workers outlived the main process"
    finally:
        _kill(proc, workers)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_of_the_process_group_is_quiet_and_prompt(tmp_path):
    proc, workers = _start(tmp_path, sleep=300)  # both workers busy for minutes
    try:
        t0 = time.time()
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        out, err = proc.communicate(timeout=60)
        assert time.time() - t0 < 30, "the interrupt waited for the running tasks"
        assert proc.returncode == 130, err
        assert "finished chunks are saved; rerun" in out
        assert "Traceback" not in err and "Error" not in err, err
        assert _gone(workers)
    finally:
        _kill(proc, workers)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_of_the_process_group_is_quiet_in_the_workers(tmp_path):
    """The main process handles SIGTERM as Ctrl-C (as ampc's command line does); its workers, forked
    with that handler, must not raise and print tracebacks when the whole group is terminated (an
    idle worker, waiting for its next task, printed one: the error of a busy one goes back as its
    task's result)."""
    proc, workers = _start(tmp_path, sleep=0.1, sigterm_handler=True)  # the tasks done, the workers idle
    try:
        os.killpg(proc.pid, signal.SIGTERM)  # what a service manager or `kill -- -PGID` does
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err
        assert "finished chunks are saved; rerun" in out
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
        assert _gone(workers)
    finally:
        _kill(proc, workers)


def _in_session(sid: int) -> list[int]:
    """Live processes of the session ``sid`` (a command started with ``start_new_session``)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if fields[0] != "Z" and int(fields[3]) == sid:  # state, ppid, pgrp, session
                found.append(int(entry.name))
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_and_sigterm_of_ampc_collect(tmp_path, sig):
    """The command as a user runs it: quiet, prompt, no process left, and the resume message (Ctrl-C
    of the terminal's process group, or ``kill PID``'s SIGTERM of the main process)."""
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "ampc.cli", "collect", "--out", str(out), "--episodes", "40", "--steps", "40",
           "--seed", "3", "--chunk-episodes", "1", "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_as_from_a_terminal,
                            env={**os.environ, "PYTHONPATH": SRC})
    try:
        deadline = time.time() + 240
        while time.time() < deadline and len(list((out / "chunks").glob("*.parquet"))) < 2 and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()
        t0 = time.time()
        if sig == signal.SIGINT:
            os.killpg(proc.pid, signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        assert time.time() - t0 < 30
        assert proc.returncode == (130 if sig == signal.SIGINT else 143), err
        assert "Traceback" not in err and "Error" not in err, err
        deadline = time.time() + 10
        while _in_session(proc.pid) and time.time() < deadline:
            time.sleep(0.1)
        assert not _in_session(proc.pid), "processes of the command outlived it"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "finished chunks are saved; rerun the same command to resume" in err, err
