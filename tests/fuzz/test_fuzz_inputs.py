"""Fixed-seed slice of the fuzz harness (scripts/fuzz.py runs the long mode) and the failure classes it
found, as fixed regression cases: every mutated input ends in a result, a logged skip or a one-line
ValueError / OSError naming the file, within the harness's time and memory bounds."""
from __future__ import annotations

import hashlib
import json
import struct
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fuzz_harness import fuzz  # noqa: E402
from fuzz_targets import TARGETS, _g2o_text  # noqa: E402

CASES_PER_TARGET = 16


def test_fixed_seed_slice_has_no_failures():
    summary = fuzz(CASES_PER_TARGET * len(TARGETS), seed=20261217, time_limit=5.0)
    assert summary["cases_run"] == CASES_PER_TARGET * len(TARGETS)
    assert all(p["cases"] == CASES_PER_TARGET for p in summary["per_target"].values())
    assert summary["outcomes"]["error"] > 0 and summary["outcomes"]["ok"] + summary["outcomes"]["skip"] > 0
    failures = {k: (v["count"], v["first"]["mutations"], v["first"].get("message")) for k, v in
                summary["failure_classes"].items()}
    assert failures == {}, json.dumps(failures, indent=1, default=str)


def _one_line(exc_info, name) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg and name in msg, msg
    return msg


def _png(w, h, body=b"\0" * 64) -> bytes:
    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) +
            chunk(b"IDAT", zlib.compress(body)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("w, h, what", [(100000, 100000, "more than the limit"), (30000, 30000, "more than the limit"),
                                        (4000, 4000, "file has only"), (0, 12, "empty image")])
def test_image_headers_declaring_huge_sizes_are_refused_before_decoding(tmp_path, w, h, what):
    from lsw.io.images import read_color, read_depth
    p = tmp_path / "big.png"
    p.write_bytes(_png(w, h))
    for read in (read_color, lambda q: read_depth(q, 1000.0)):
        with pytest.raises(ValueError, match=what) as info:
            read(p)
        _one_line(info, "big.png")


def test_jpeg_frame_header_declaring_30000_squared_is_refused(tmp_path):
    import cv2
    from lsw.io.images import read_color
    ok, buf = cv2.imencode(".jpg", np.zeros((12, 16, 3), np.uint8))
    b = buf.tobytes()
    i = b.find(b"\xff\xc0")
    p = tmp_path / "big.jpg"
    big = b[:i + 5] + struct.pack(">HH", 30000, 30000) + b[i + 9:]
    # as found by the fuzzer (seed 2, case 492): bytes between two segments, which libjpeg skips to
    # the frame header (then allocating 2.5 GB for a 1 kB file)
    for data in (big, big[:20] + b"\x13\x37 garbage" + big[20:]):
        p.write_bytes(data)
        with pytest.raises(ValueError, match="JPEG header declares 30000x30000") as info:
            read_color(p)
        _one_line(info, "big.jpg")


def test_opencv_errors_become_value_errors_naming_the_file(tmp_path, monkeypatch):
    import cv2
    from lsw.io import images

    def broken(buf, flags):
        raise cv2.error("OpenCV(5): error: (-215:Assertion failed) pixels <= CV_IO_MAX_IMAGE_PIXELS\n  in imdecode")
    monkeypatch.setattr(cv2, "imdecode", broken)
    p = tmp_path / "x.png"
    p.write_bytes(_png(16, 12))
    with pytest.raises(ValueError, match="cannot decode image") as info:
        images.read_color(p)
    _one_line(info, "x.png")


@pytest.mark.parametrize("count", ["1000000000", "18446744073709551617", "-1", "1e9"])
def test_ply_inflated_vertex_count(tmp_path, count):
    from lsw.io.ply import read_gaussians_ply, write_gaussians_ply
    p = write_gaussians_ply(tmp_path / "g.ply", np.zeros((2, 3)), np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)),
                            np.zeros(2), np.full((2, 3), 0.5))
    p.write_bytes(p.read_bytes().replace(b"element vertex 2", b"element vertex " + count.encode(), 1))
    with pytest.raises(ValueError) as info:
        read_gaussians_ply(p)
    _one_line(info, "g.ply")


def test_ply_non_finite_values_are_refused(tmp_path):
    from lsw.io.ply import read_gaussians_ply, write_gaussians_ply
    p = write_gaussians_ply(tmp_path / "g.ply", np.zeros((2, 3)), np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)),
                            np.zeros(2), np.full((2, 3), 0.5))
    data = bytearray(p.read_bytes())
    data[-4:] = struct.pack("<f", float("nan"))          # the last quaternion component of vertex 1
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="1 of 2 vertices have non-finite values") as info:
        read_gaussians_ply(p)
    _one_line(info, "g.ply")


def test_g2o_ids_of_1e8_allocate_nothing_by_id(tmp_path):
    import tracemalloc
    from lsw.slam.pgo.g2o import read_g2o
    rng = np.random.default_rng(0)
    ids = rng.choice(10 ** 8, size=50, replace=False)
    p = tmp_path / "g.g2o"
    p.write_text("".join(f"VERTEX_SE3:QUAT {i} 0 0 0 0 0 0 1\n" for i in ids))
    tracemalloc.start()
    try:
        g = read_g2o(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert g.num_nodes == 50 and sorted(g.node_ids) == sorted(ids.tolist()) and peak < 8 * 2 ** 20
    p.write_text(_g2o_text().replace("VERTEX_SE3:QUAT 3 ", "VERTEX_SE3:QUAT 99999999999999999999 ", 1))
    with pytest.raises(ValueError, match=":4: vertex id 99999999999999999999 out of range") as info:
        read_g2o(p)
    _one_line(info, "g.g2o")


@pytest.mark.parametrize("text, what", [
    ("a: " + "[" * 5000 + "]" * 5000 + "\n", "nested deeper than 64"),
    ("a0: &a0 [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 9) + "]\n" for k in range(1, 9)) +
     "tracking: {iterations: *a8}\n", "after expanding aliases"),
    ("tracking: {iterations: " + "9" * 5000 + "}\n", "invalid YAML value"),
    ("!!python/object/apply:os.system ['echo pwned']\n", "invalid YAML"),
    ("inherit_from: no_such_preset\n", "inherit_from: config no_such_preset: no such file"),
])
def test_hostile_yaml_configs(tmp_path, text, what):
    from lsw.config import load_config
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    with pytest.raises((ValueError, FileNotFoundError), match=what) as info:
        load_config(str(p))
    _one_line(info, "cfg.yaml")
    p.write_bytes(b"tracking: {iterations: 5}\n\xff\xfe")
    with pytest.raises(ValueError, match="not UTF-8") as info:
        load_config(str(p))
    _one_line(info, "cfg.yaml")


def test_checkpoint_header_declaring_a_terabyte_payload(tmp_path):
    from lsw.slam.checkpoint import FORMAT_VERSION, MAGIC, read_checkpoint
    payload = b"\x80\x05K\x01."
    header = {"format": FORMAT_VERSION, "lsw_version": __import__("lsw").__version__, "payload_bytes": 10 ** 12,
              "payload_sha256": hashlib.sha256(payload).hexdigest()}
    p = tmp_path / "checkpoint.pkl"
    p.write_bytes(MAGIC + json.dumps(header).encode() + b"\n" + payload)
    with pytest.raises(ValueError, match="header says 1000000000000") as info:
        read_checkpoint(p)
    _one_line(info, "checkpoint.pkl")
