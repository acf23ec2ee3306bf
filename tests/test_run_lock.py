"""One writer per output folder (lsw.io.run_lock and its use by ``lsw run`` / ``lsw run --resume``)."""
from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time

import pytest

from lsw.io.run_lock import LOCK_NAME, RunLock, RunLockedError, pid_alive

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    assert not pid_alive(proc.pid)
    return proc.pid


def _write_lock(folder, **rec):
    base = {"pid": os.getpid(), "host": socket.gethostname(), "started_utc": "2026-01-01T00:00:00+00:00",
            "token": "feedfeed"}
    base.update(rec)
    (folder / LOCK_NAME).write_text(json.dumps(base) + "\n")


def test_lock_is_exclusive_and_released_on_exit_error_and_ctrl_c(tmp_path):
    out = tmp_path / "new" / "out"
    with RunLock(out) as lock:                       # creates the folder
        rec = json.loads((out / LOCK_NAME).read_text())
        assert rec["pid"] == os.getpid() and rec["host"] == socket.gethostname() and lock.held
        with pytest.raises(RunLockedError, match=rf"another lsw run is writing this folder \(pid {os.getpid()}"):
            RunLock(out).acquire()
    assert not (out / LOCK_NAME).exists()
    for exc in (ValueError("boom"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            with RunLock(out):
                raise exc
        assert not (out / LOCK_NAME).exists()
    with pytest.raises(FileNotFoundError):
        RunLock(tmp_path / "missing", create=False).acquire()
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="not a folder"):
        RunLock(tmp_path / "file").acquire()


def test_live_owner_in_another_process_is_refused(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _write_lock(tmp_path, pid=child.pid, pid_start=None)
        with pytest.raises(RunLockedError, match=f"pid {child.pid} on {socket.gethostname()}"):
            RunLock(tmp_path).acquire()
    finally:
        child.kill()
        child.wait()
    with RunLock(tmp_path) as lock:                  # now it is stale
        assert lock.took_over["pid"] == child.pid


def test_stale_locks_are_reported_and_taken_over(tmp_path, caplog):
    cases = {"dead pid": {"pid": _dead_pid()},
             "pid reused": {"pid": os.getpid(), "pid_start": -5},      # our pid, but another process's start
             "garbage, old": None}
    for name, rec in cases.items():
        if rec is None:
            (tmp_path / LOCK_NAME).write_bytes(b"\x00\x01 not json")
            old = time.time() - 3600
            os.utime(tmp_path / LOCK_NAME, (old, old))
        else:
            _write_lock(tmp_path, **rec)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="lsw.io"):
            with RunLock(tmp_path) as lock:
                assert json.loads((tmp_path / LOCK_NAME).read_text())["token"] != "feedfeed", name
                assert lock.took_over is not None
        assert "taking over a stale run lock" in caplog.text, name
        assert sorted(p.name for p in tmp_path.iterdir()) == [], name      # nothing left behind


def test_unverifiable_locks_are_refused(tmp_path):
    _write_lock(tmp_path, host="some-other-host", pid=1)
    with pytest.raises(RunLockedError, match="host 'some-other-host'.*delete"):
        RunLock(tmp_path).acquire()
    (tmp_path / LOCK_NAME).write_bytes(b"")          # a run between creating and writing its lock
    with pytest.raises(RunLockedError, match="being written"):
        RunLock(tmp_path).acquire()


def test_release_leaves_a_lock_that_is_not_ours(tmp_path):
    lock = RunLock(tmp_path).acquire()
    _write_lock(tmp_path, token="someone-else")
    lock.release()
    assert json.loads((tmp_path / LOCK_NAME).read_text())["token"] == "someone-else"


def test_lock_appears_whole_and_leaves_no_temporary_files(tmp_path):
    with RunLock(tmp_path):
        assert sorted(p.name for p in tmp_path.iterdir()) == [LOCK_NAME]    # the record was linked in whole
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert list(tmp_path.iterdir()) == []


def test_stale_lock_is_broken_only_by_the_holder_of_the_breaker(tmp_path):
    _write_lock(tmp_path, pid=_dead_pid())
    breaker = tmp_path / (LOCK_NAME + ".break")
    breaker.touch()                                   # another run is breaking the stale lock right now
    t0 = time.monotonic()
    with pytest.raises(RunLockedError, match="could not take the run lock"):
        RunLock(tmp_path).acquire()
    assert time.monotonic() - t0 < 30 and (tmp_path / LOCK_NAME).exists()       # left to that run
    old = time.time() - 60
    os.utime(breaker, (old, old))                     # a breaker killed mid-way: its file is old
    with RunLock(tmp_path) as lock:
        assert lock.took_over is not None and not breaker.exists()


_RACER = """
import sys, time
from lsw.io.run_lock import RunLock, RunLockedError
while time.time() < float(sys.argv[2]):
    pass
try:
    lock = RunLock(sys.argv[1]).acquire()
except RunLockedError:
    print("refused"); sys.exit(0)
print("won"); sys.stdout.flush()
sys.stdin.read()            # hold the lock until the test has heard from every racer
"""


def test_racing_runs_on_a_stale_lock_one_wins(tmp_path):
    _write_lock(tmp_path, pid=_dead_pid())
    start = time.time() + 1.5
    procs = [subprocess.Popen([sys.executable, "-c", _RACER, str(tmp_path), str(start)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=REPO) for _ in range(4)]
    try:
        outs = [p.stdout.readline().strip() for p in procs]     # the winner keeps its lock meanwhile
    finally:
        for p in procs:
            p.stdin.close()
            p.wait(timeout=60)
    assert sorted(outs) == ["refused"] * 3 + ["won"], outs


def test_cli_run_and_resume_refuse_a_folder_in_use(tmp_path, capsys):
    from lsw.cli import main
    from lsw.io.synthetic import generate_sequence
    scene = generate_sequence(tmp_path / "tiny", size="tiny", seed=0)
    out = tmp_path / "out"
    out.mkdir()
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _write_lock(out, pid=child.pid, pid_start=None)
        before = sorted(p.name for p in out.iterdir())
        for argv in (["run", str(scene), "--out", str(out), "--overwrite", "--max-frames", "1"],
                     ["run", "--resume", str(out)]):
            assert main(argv) == 1
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and "another lsw run is writing this folder" in err[0] and str(child.pid) in err[0]
            assert sorted(p.name for p in out.iterdir()) == before
    finally:
        child.kill()
        child.wait()
