"""A checkpoint is data, not code: lsw.slam.checkpoint loads its payload with an allow-list unpickler.

Crafted checkpoints (valid magic, versions, length and SHA-256) whose payload calls os.system,
builtins.eval / exec / getattr, subprocess or a dotted attribute path are refused with a one-line
ValueError naming the file and the refused global, and their side effect never happens; real
checkpoints of both trackers (Adam and Gauss-Newton) still load."""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import struct
import subprocess
import sys

import numpy as np
import pytest

from lsw.slam import checkpoint as ck


def _write(path, payload: bytes) -> None:
    """A checkpoint file around ``payload`` with a header that passes every check before unpickling."""
    header = {"format": ck.FORMAT_VERSION, "lsw_version": ck._lsw_version(), "frames": 1, "submaps": 0,
              "device": "cpu", "config": "x", "created_utc": "2026-01-01T00:00:00+00:00",
              "payload_bytes": len(payload), "payload_sha256": hashlib.sha256(payload).hexdigest()}
    path.write_bytes(ck.MAGIC + json.dumps(header).encode() + b"\n" + payload)


class _Call:
    """Pickles as a call of ``fn(*args)`` (what a malicious file does)."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


def _evil_payloads(marker):
    cmd = f"touch {marker}"
    code = f"open({str(marker)!r}, 'w').write('x')"
    return {
        "os.system": _Call(os.system, cmd),
        "os.popen": _Call(os.popen, cmd),
        "builtins.eval": _Call(eval, code),
        "builtins.exec": _Call(exec, code),
        "builtins.getattr": _Call(getattr, _Call(__import__, "os"), "system"),
        "subprocess.call": _Call(subprocess.call, ["touch", str(marker)]),
        "builtins.__import__": _Call(__import__, "os"),
    }


@pytest.mark.parametrize("name", list(_evil_payloads("m")))
def test_code_in_a_checkpoint_is_refused_and_never_runs(tmp_path, name):
    marker = tmp_path / "pwned"
    evil = _evil_payloads(marker)[name]
    for wrap in (lambda e: e, lambda e: {"slam": e, "extra": {}}):   # the payload itself, or nested in the state
        path = tmp_path / "evil.pkl"
        _write(path, pickle.dumps(wrap(evil), protocol=pickle.HIGHEST_PROTOCOL))
        assert ck.checkpoint_info(path)["frames"] == 1          # the header and the SHA-256 are valid
        with pytest.raises(ValueError, match=r"evil\.pkl: refused to load") as info:
            ck.read_checkpoint(path)
        assert "\n" not in str(info.value)
        assert not marker.exists(), f"{name}: the payload ran"


def test_dotted_names_and_lsw_module_attributes_are_refused(tmp_path):
    # protocol 4 resolves "a.b" names attribute by attribute: SLAM.__init__.__globals__ would escape
    mod, name = b"lsw.slam.system", b"SLAM.__init__.__globals__"
    payload = (b"\x80\x04\x8c" + bytes([len(mod)]) + mod + b"\x94\x8c" + bytes([len(name)]) + name + b"\x94\x93\x94.")
    for i, blob in enumerate([payload, pickle.dumps(ck.pickle.loads), pickle.dumps(ck.open_resume),
                              pickle.dumps(np.load)]):
        path = tmp_path / f"g{i}.pkl"
        _write(path, blob)
        with pytest.raises(ValueError, match="refused to load"):
            ck.read_checkpoint(path)


def test_data_that_is_not_a_slam_state_is_refused(tmp_path):
    path = tmp_path / "data.pkl"
    _write(path, pickle.dumps({"slam": np.zeros(3), "extra": {}}, protocol=5))
    with pytest.raises(ValueError, match="not the state of an lsw SLAM run"):
        ck.read_checkpoint(path)


def test_cli_resume_of_a_crafted_checkpoint_is_one_line(tmp_path):
    marker = tmp_path / "pwned"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    _write(run_dir / ck.CHECKPOINT_NAME, pickle.dumps(_evil_payloads(marker)["os.system"]))
    proc = subprocess.run([sys.executable, "-m", "lsw", "run", "--resume", str(run_dir)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1 and not marker.exists()
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("lsw run: error: checkpoint ") and "refused to load posix.system" in lines[-1]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("method", ["adam", "gn"])
def test_real_checkpoints_of_both_trackers_load(tmp_path, method):
    from lsw.config import load_config
    from lsw.io.synthetic import generate_sequence
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    ds = open_dataset(generate_sequence(tmp_path / "tiny", size="tiny", seed=0), max_frames=2)
    cfg = load_config("synthetic", overrides=[f"tracking.method={method}", "tracking.iterations=3",
                                               "mapping.iterations=2", "mapping.new_submap_iterations=2",
                                               "run.plot=false"])
    slam = SLAM(cfg, ds.intrinsics)
    for frame in ds:
        slam.step(frame)
    back = ck.load_checkpoint(ck.save_checkpoint(slam, tmp_path / "ck.pkl"))
    assert back.cfg.tracking.method == method and len(back.results) == 2
    assert np.array_equal(back.trajectory()[1], slam.trajectory()[1])


def test_arrays_load_only_from_their_bytes(tmp_path):
    """numpy.ndarray(shape) / _reconstruct / bytearray(n) would allocate what a file declares: refused;
    non-contiguous arrays are saved as contiguous copies (through _frombuffer) and load equal."""
    for i, evil in enumerate([_Call(np.ndarray, (10 ** 6, 10 ** 6)), _Call(bytearray, 10 ** 12),
                              pickle.loads(pickle.dumps(np.zeros((3, 4))[:, ::2], protocol=2))]):
        path = tmp_path / f"a{i}.pkl"
        _write(path, pickle.dumps({"slam": evil, "extra": {}}, protocol=2 if i == 2 else 5))
        with pytest.raises(ValueError, match="refused to load (numpy.ndarray|builtins.bytearray|numpy.*_reconstruct)"):
            ck.read_checkpoint(path)
    buf = __import__("io").BytesIO()
    view = np.arange(24.0).reshape(4, 6)[::2, 1::2]
    ck._CheckpointPickler(buf).dump({"v": view, "f": np.asfortranarray(np.ones((2, 3)))})
    back = ck.StateUnpickler(__import__("io").BytesIO(buf.getvalue()), "mem").load()
    assert np.array_equal(back["v"], view) and np.array_equal(back["f"], np.ones((2, 3)))


def test_declared_pickle_lengths_are_checked_before_allocating(tmp_path):
    import tracemalloc
    evil = b"\x80\x05\x8e" + struct.pack("<Q", 2 ** 33) + b"abc."      # BINBYTES8 declaring 8 GiB, 3 bytes there
    path = tmp_path / "len.pkl"
    _write(path, evil)
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"len\.pkl: corrupt pickle stream") as info:
            ck.read_checkpoint(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "\n" not in str(info.value) and peak < 16 * 2 ** 20
