"""A full disk or a read-only folder while ``lsw run`` writes: one clear line, the last checkpoint and every
file already written intact (lsw.io.atomic everywhere).

Tests run as root in CI, where chmod does not stop writes, so the faults are injected: ``os.replace`` /
``tempfile.mkstemp`` raise ENOSPC / EROFS for paths inside the output folder from the N-th write on. Where
the tests do not run as root a real ``chmod a-w`` of the folder mid-run is tested too."""
from __future__ import annotations

import errno
import json
import logging
import os
import re
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from lsw.cli import main
from lsw.io import atomic
from lsw.io.atomic import atomic_open, atomic_write_bytes
from lsw.slam import checkpoint as ck

FAST = ["tracking.iterations=3", "mapping.iterations=2", "mapping.new_submap_iterations=3",
        "submaps.trigger=interval", "submaps.interval=3", "run.plot=false"]
CLI = ["--config", "synthetic", "--no-progress", "--max-frames", "5"] + [a for kv in FAST for a in ("--set", kv)]
LSW = Path(__file__).resolve().parents[1] / "lsw"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("outsafe") / "tiny", size="tiny", seed=0)


def _snapshot(folder: Path) -> dict:
    """Every file of ``folder`` (not the temporary file in flight nor the run lock) -> its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.endswith(".tmp") and p.name != ".lsw-run.lock"}


class _Faults:
    """From the ``after``-th write into ``folder`` on, the file system fails with ``err`` (ENOSPC: the disk
    is full, the temporary file can be created but not renamed; EROFS: nothing can be created). Keeps a
    snapshot of the folder at the first failure."""

    def __init__(self, monkeypatch, folder: Path, after: int, err: int):
        self.folder, self.after, self.err = folder.resolve(), after, err
        self.writes, self.snapshot = 0, None
        real_replace, real_mkstemp = os.replace, tempfile.mkstemp

        def inside(p) -> bool:
            return self.folder in Path(os.path.abspath(p)).parents

        def fail(p):
            if self.snapshot is None:
                self.snapshot = _snapshot(self.folder)
            raise OSError(self.err, os.strerror(self.err), str(p))

        def replace(src, dst, *a, **kw):
            if inside(dst):
                self.writes += 1
                if self.writes >= self.after:
                    fail(dst)
            return real_replace(src, dst, *a, **kw)

        def mkstemp(*a, dir=None, **kw):
            if dir is not None and (self.folder == Path(dir).resolve() or inside(dir)) \
                    and self.err == errno.EROFS and self.writes + 1 >= self.after:
                fail(dir)
            return real_mkstemp(*a, dir=dir, **kw)

        monkeypatch.setattr(atomic.os, "replace", replace)
        monkeypatch.setattr(atomic.tempfile, "mkstemp", mkstemp)


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_atomic_write_failure_is_one_line_and_keeps_the_old_file(tmp_path, monkeypatch, err):
    target = tmp_path / "metrics.json"
    target.write_bytes(b"old content")
    _Faults(monkeypatch, tmp_path, after=1, err=err)
    with pytest.raises(OSError) as info:
        atomic_write_bytes(target, b"new content")
    msg = str(info.value)
    assert info.value.errno == err and "\n" not in msg
    assert f"cannot write {target}: {os.strerror(err)} ({target} is unchanged)" in msg
    assert target.read_bytes() == b"old content" and sorted(os.listdir(tmp_path)) == ["metrics.json"]


def test_write_error_inside_the_block_is_named_other_errors_pass_unchanged(tmp_path):
    target = tmp_path / "x.txt"
    with pytest.raises(OSError, match=r"cannot write .*x\.txt: No space left on device \(nothing was written\)"):
        with atomic_open(target, "w"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    with pytest.raises(FileNotFoundError, match="^other.bin$"):   # the caller's own error, not a write failure
        with atomic_open(target, "w"):
            raise FileNotFoundError("other.bin")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("err, after", [(errno.ENOSPC, 3), (errno.EROFS, 6)])
def test_run_with_a_full_or_read_only_folder_mid_run(scene, tmp_path, monkeypatch, capsys, caplog, err, after):
    """Checkpoints every frame: writes 1, 2, ... are the checkpoints of frames 1, 2, ... (5 frames), then
    the outputs. ENOSPC at the 3rd checkpoint; EROFS (folder read-only) from the first output file on."""
    out = tmp_path / "run"
    out.mkdir()             # with the lock of a run that was killed: taken over, with a warning
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / ".lsw-run.lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    faults = _Faults(monkeypatch, out, after=after, err=err)
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        assert main(["run", str(scene), "--out", str(out), "--checkpoint-every", "1", *CLI]) == 1
    assert f"taking over a stale run lock (pid {dead.pid}" in caplog.text
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("lsw run: error")]
    assert len(lines) == 1 and lines[0].startswith("lsw run: error: [Errno"), lines
    assert os.strerror(err) in lines[0] and re.search(r"\((.*is unchanged|nothing was written)\)", lines[0])
    assert f"the last checkpoint ({out / ck.CHECKPOINT_NAME}" in lines[0] and f"lsw run --resume {out}" in lines[0]
    monkeypatch.undo()
    assert faults.snapshot is not None and _snapshot(out) == faults.snapshot     # every file as it was
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp") or p.name == ".lsw-run.lock"]
    frames = ck.checkpoint_info(out / ck.CHECKPOINT_NAME)["frames"]
    assert frames == (2 if err == errno.ENOSPC else 5)
    assert len(ck.load_checkpoint(out / ck.CHECKPOINT_NAME).results) == frames   # the last checkpoint loads
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0              # ... and finishes the run
    traj = [ln for ln in (out / "trajectory.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(traj) == 5 and not (out / ck.CHECKPOINT_NAME).exists()


def _permissions_enforced() -> bool:
    """Whether a folder without write permission stops this process (not for root / CAP_DAC_OVERRIDE)."""
    with tempfile.TemporaryDirectory() as d:
        os.chmod(d, 0o555)
        try:
            open(os.path.join(d, "probe"), "xb").close()
        except PermissionError:
            return True
        finally:
            os.chmod(d, 0o755)
    return False


@pytest.mark.skipif(os.name != "posix" or not _permissions_enforced(), reason="root ignores folder permissions")
def test_real_read_only_folder_mid_run(scene, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    saved = []
    real_after = ck.RunCheckpointer.after_frame

    def after_frame(self, slam, *a, **kw):
        did = real_after(self, slam, *a, **kw)
        if did and len(saved) == 1:
            for p in (out, out / "submaps"):
                p.chmod(0o555)
        saved.append(did)
        return did

    monkeypatch.setattr(ck.RunCheckpointer, "after_frame", after_frame)
    try:
        assert main(["run", str(scene), "--out", str(out), "--checkpoint-every", "1", *CLI]) == 1
        before = _snapshot(out)
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Permission denied" in lines[0] and "checkpoint.pkl" in lines[0]
        assert ck.checkpoint_info(out / ck.CHECKPOINT_NAME)["frames"] == 2
    finally:
        for p in (out, out / "submaps"):
            p.chmod(0o755)
    assert _snapshot(out) == before


# writes that replace a file's content (append-mode logs and lock files are streams, not results)
_WRITE = re.compile(r"""(?<![\w.])open\([^)]*["'][wx]b?\+?["']|\.open\(\s*(mode=)?["'][wx]|\.savefig\(\s*(?!buf)|cv2\.imwrite\(|np\.save[z]?\(|"""
                    r"""\.export\(|\.write_(text|bytes)\(|os\.open\(""")


def test_every_writer_in_lsw_goes_through_atomic():
    allowed = {LSW / "io" / "atomic.py", LSW / "io" / "run_lock.py"}   # run_lock: O_CREAT|O_EXCL by design
    found = [f"{p.relative_to(LSW.parent)}:{i}: {line.strip()}" for p in sorted(LSW.rglob("*.py")) if p not in allowed
             for i, line in enumerate(p.read_text().splitlines(), 1)
             if _WRITE.search(line) and "/proc/" not in line and "os.devnull" not in line   # the null device: no file
                 and not line.lstrip().startswith(("#", '"""', "``"))]
    assert found == [], "non-atomic writes (use lsw.io.atomic):\n" + "\n".join(found)
