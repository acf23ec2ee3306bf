"""ROS 2 bags (sqlite3, MCAP) cut short or without their metadata.yaml: the frames before the damage,
bit for bit against the same bag uncut, and one warning; and pairing on header stamps when log times
carry transport jitter (ROS 1, sqlite3, MCAP)."""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from helpers import fast_recording_run  # noqa: E402
from lsw.cli import main  # noqa: E402
from lsw.io.datasets import open_dataset  # noqa: E402
from lsw.io.recordings.writer import write_bag  # noqa: E402

SCALE = 5000.0
INPUT = {"depth_scale": SCALE, "gt_topic": "/ground_truth/pose"}
T0 = 1.0
# chunks of ~2 frames: a cut falls inside a chunk or between chunks
STORAGES = {"sqlite3": dict(storage="sqlite3"), "mcap": dict(storage="mcap", chunk_bytes=20000),
            "mcap-zstd": dict(storage="mcap", chunk_bytes=20000, compression="zstd"),
            "mcap-one-chunk": dict(storage="mcap", color="png", depth="compressedDepth")}
CUTS = (0.35, 0.6, 0.85, 0.995)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("rec2") / "tiny", size="tiny", seed=0)


@pytest.fixture(scope="module")
def folder(scene):
    return open_dataset(scene)


@pytest.fixture(scope="module")
def whole(folder, tmp_path_factory):
    """storage key -> (bag folder, its frames read uncut)."""
    root = tmp_path_factory.mktemp("whole")
    out = {}
    for key, kw in STORAGES.items():
        path = write_bag(folder, root / key, depth_scale=SCALE, t0=T0, **kw)
        out[key] = (path, list(open_dataset(path, input=INPUT)))
    return out


def _storage_file(bag):
    return next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))


def _same(a, b) -> bool:
    """Frame ``b`` is ``a`` bit for bit; its ground truth too, or None (the pose after the cut is lost)."""
    return (np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth) and a.timestamp == b.timestamp
            and (b.c2w_gt is None or np.array_equal(a.c2w_gt, b.c2w_gt)))


def _cut_copy(bag, tmp_path, fraction):
    cut = tmp_path / f"cut_{bag.name}"
    shutil.copytree(bag, cut)
    f = _storage_file(cut)
    data = f.read_bytes()
    f.write_bytes(data[:int(len(data) * fraction)])
    return cut


@pytest.mark.parametrize("fraction", CUTS)
@pytest.mark.parametrize("key", list(STORAGES))
def test_cut_ros2_bag_gives_the_frames_before_the_cut(key, fraction, whole, tmp_path, caplog):
    bag, expect = whole[key]
    cut = _cut_copy(bag, tmp_path, fraction)
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(cut, input=INPUT)
        frames = list(ds)                                        # streamed, as lsw run reads
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and str(cut) in warnings[0] and "cut short" in warnings[0], warnings
    assert ds.damage and "cut short" in ds.damage
    assert 1 <= len(frames) <= len(expect)
    if fraction < 0.9:
        assert len(frames) < len(expect)
    assert all(_same(a, b) for a, b in zip(expect, frames))      # the frames before the cut, bit for bit
    assert all(f.c2w_gt is not None for f in frames[:-1])
    assert _same(expect[len(ds) - 1], ds[len(ds) - 1])          # random access to the last one too


@pytest.mark.parametrize("key", ["sqlite3", "mcap", "mcap-zstd"])
def test_a_cut_anywhere_is_the_frames_before_it_or_one_line(key, whole, tmp_path):
    """40 cuts over the whole file: never a crash, never a frame unlike the uncut bag's, never more
    frames from a shorter file; too little left is one ValueError line."""
    bag, expect = whole[key]
    data = _storage_file(bag).read_bytes()
    cut = _cut_copy(bag, tmp_path, 1.0)
    counts = []
    for k in range(1, 41):
        _storage_file(cut).write_bytes(data[:len(data) * k // 41])
        try:
            frames = list(open_dataset(cut, input=INPUT))
        except ValueError as exc:
            assert "\n" not in str(exc) and not counts, (k, exc)     # only before the first frames
            continue
        assert all(_same(a, b) for a, b in zip(expect, frames)), k
        counts.append(len(frames))
    assert counts == sorted(counts) and counts[-1] >= len(expect) - 1


def _mcap_with_lz4_chunks(src: Path, dst: Path) -> None:
    """``src`` (an MCAP file with uncompressed chunks) rewritten with lz4-compressed chunks and CRCs, up
    to its data end record (no summary, no footer: rosbags writes no lz4, and the offsets would change)."""
    import struct
    import zlib

    import lz4.frame
    data, out, pos = src.read_bytes(), bytearray(src.read_bytes()[:8]), 8
    while True:
        op, n = struct.unpack_from("<BQ", data, pos)
        body = data[pos + 9:pos + 9 + n]
        if op == 0x06:
            start, end, size, _ = struct.unpack_from("<QQQI", body, 0)
            (clen,) = struct.unpack_from("<I", body, 28)
            records = body[32 + clen + 8:]
            packed = lz4.frame.compress(records)
            body = (struct.pack("<QQQI", start, end, size, zlib.crc32(records)) + struct.pack("<I", 3) + b"lz4"
                    + struct.pack("<Q", len(packed)) + packed)
        out += struct.pack("<BQ", op, len(body)) + body
        if op == 0x0F:
            break
        pos += 9 + n
    dst.write_bytes(bytes(out))


def test_mcap_with_lz4_chunks_and_no_summary(whole, tmp_path, caplog):
    bag, expect = whole["mcap"]
    whole_lz4 = tmp_path / "lz4.mcap"
    _mcap_with_lz4_chunks(_storage_file(bag), whole_lz4)
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(whole_lz4, input=INPUT)
    assert "summary and footer after the data are cut short" in caplog.text
    assert len(ds) == len(expect) and all(_same(a, b) for a, b in zip(expect, ds))
    data = whole_lz4.read_bytes()
    for fraction in (0.4, 0.7):
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[:int(len(data) * fraction)])
        frames = list(open_dataset(cut, input=INPUT))
        assert 1 <= len(frames) < len(expect) and all(_same(a, b) for a, b in zip(expect, frames))
    flipped = bytearray(data)                      # one byte changed mid-file: its chunk fails lz4 or its CRC
    flipped[len(data) // 2] ^= 0x55
    (tmp_path / "flip.mcap").write_bytes(bytes(flipped))
    ds = open_dataset(tmp_path / "flip.mcap", input=INPUT)
    assert "chunk at byte" in ds.damage and 1 <= len(ds) < len(expect)
    assert all(_same(a, b) for a, b in zip(expect, ds))


def test_inspect_shows_the_damage(whole, tmp_path, capsys):
    cut = _cut_copy(whole["mcap"][0], tmp_path, 0.6)
    assert main(["inspect", str(cut), "--set", "input.depth_scale=5000"]) == 0
    out = capsys.readouterr().out
    assert "damaged: the file is damaged or cut short (chunk at byte" in out and "colour-depth pairs" in out


def test_lsw_run_on_a_cut_jittered_bag_gives_the_folder_trajectory(scene, folder, tmp_path):
    """A sqlite3 bag with jittered log times, cut at 80 %: ``lsw run`` uses the frames before the cut,
    paired on header stamps — the folder run's poses bit for bit, at the capture times."""
    from lsw.io.trajectory import read_tum_trajectory
    bag = write_bag(folder, tmp_path / "jit", storage="sqlite3", depth_scale=SCALE, t0=T0, log_delay_s=0.025, seed=1)
    cut = _cut_copy(bag, tmp_path, 0.8)
    assert len(open_dataset(cut, input=INPUT)) >= 6
    runs = {}
    for name, src in (("folder", scene), ("bag", cut)):
        assert main(["run", str(src), "--out", str(tmp_path / name), *fast_recording_run(SCALE)]) == 0
        runs[name] = read_tum_trajectory(tmp_path / name / "trajectory.txt")
    assert np.array_equal(runs["bag"][1], runs["folder"][1])
    np.testing.assert_allclose(runs["bag"][0], runs["folder"][0] + T0, atol=1e-6)


@pytest.mark.parametrize("key", ["sqlite3", "mcap"])
def test_cut_at_the_start_is_one_line(key, whole, tmp_path):
    cut = _cut_copy(whole[key][0], tmp_path, 0.02)
    with pytest.raises(ValueError) as err:
        open_dataset(cut, input=INPUT)
    assert str(cut) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("damage", ["missing", "cut short", "inconsistent"])
@pytest.mark.parametrize("key", ["sqlite3", "mcap"])
def test_bad_metadata_yaml_reads_the_storage_file(key, damage, whole, tmp_path, caplog):
    bag, expect = whole[key]
    copy = tmp_path / "copy"
    shutil.copytree(bag, copy)
    meta = copy / "metadata.yaml"
    if damage == "missing":
        meta.unlink()
    elif damage == "cut short":
        meta.write_bytes(meta.read_bytes()[:len(meta.read_bytes()) // 2])
    else:
        meta.write_text(meta.read_text().replace("\n  message_count: 50\n", "\n  message_count: 150\n"))
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(copy, input=INPUT)
    assert f"metadata.yaml is {damage}" in caplog.text and str(copy) in caplog.text
    assert ds.damage.startswith(f"metadata.yaml is {damage}")
    frames = list(ds)
    assert len(frames) == len(expect) and all(_same(a, b) for a, b in zip(expect, frames))


def test_metadata_count_unlike_the_storage_is_corrected(whole, tmp_path, caplog):
    """metadata.yaml consistent in itself but counting another number of image messages than stored."""
    bag, expect = whole["sqlite3"]
    copy = tmp_path / "copy"
    shutil.copytree(bag, copy)
    meta = copy / "metadata.yaml"
    text = meta.read_text()
    text = text.replace("  - message_count: 10\n    topic_metadata:\n      name: /camera/color/image_raw\n",
                        "  - message_count: 12\n    topic_metadata:\n      name: /camera/color/image_raw\n")
    text = text.replace("\n  - message_count: 10\n    topic_metadata:\n      name: /camera/color/camera_info\n",
                        "\n  - message_count: 8\n    topic_metadata:\n      name: /camera/color/camera_info\n")
    meta.write_text(text)
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(copy, input=INPUT)
    assert "metadata.yaml counts 12 messages of /camera/color/image_raw, the storage holds 10" in caplog.text
    assert ds.source.topics["/camera/color/image_raw"].count == 10 and len(ds) == len(expect)


# ---- header stamps ---------------------------------------------------------------------------------

JITTER = {"ros1": dict(storage="ros1"), "sqlite3": dict(storage="sqlite3"), "mcap": dict(storage="mcap")}


@pytest.mark.parametrize("key", list(JITTER))
def test_jittered_log_times_pair_on_header_stamps(key, folder, tmp_path):
    """Every message logged 0-25 ms after its capture (header stamp): header stamps pair every frame
    exactly and give the capture times and the ground truth; log times do not."""
    name = "j.bag" if key == "ros1" else "j"
    bag = write_bag(folder, tmp_path / name, depth_scale=SCALE, t0=T0, log_delay_s=0.025, seed=3, **JITTER[key])
    for stamp in ("auto", "header"):
        ds = open_dataset(bag, input={**INPUT, "stamp": stamp, "max_dt": 0.001})
        assert ds.pairing["stamp"] == "header stamps" and ds.pairing["unpaired_color"] == 0
        frames = list(ds)
        assert len(frames) == len(folder)
        for f, s in zip(folder, frames):
            assert np.array_equal(f.rgb, s.rgb) and np.array_equal(f.depth, s.depth)
            assert s.timestamp == int(round((f.timestamp + T0) * 1e9)) * 1e-9
        np.testing.assert_allclose(ds.gt_poses, folder.gt_poses, atol=1e-12)
    log_ds = open_dataset(bag, input={**INPUT, "stamp": "log"})          # jitter up to 25 ms > max_dt 20 ms
    assert log_ds.pairing["stamp"] == "log times" and log_ds.pairing["frames"] < len(folder)
    header_times = open_dataset(bag, input=INPUT).timestamps
    assert not np.array_equal(log_ds.timestamps[:3], header_times[:3])
    assert open_dataset(bag, input={**INPUT, "stamp": "log", "max_dt": 0.001}).pairing["frames"] < len(folder) // 2


def test_zero_header_stamps_fall_back_to_log_times(folder, tmp_path):
    from lsw.io.recordings.writer import _camera_info, _color_message, _depth_message, _Out
    path = tmp_path / "nostamp.bag"
    w = _Out(path, "ros1")
    K = folder.intrinsics
    for f in folder:
        t = int((f.timestamp + T0) * 1e9)
        w.put("/cam/color/camera_info", t, _camera_info(w, t, "c", K.K, K.width, K.height))
        w.put("/cam/color/image_raw", t, _color_message(w, t, "c", f.rgb, "rgb8"))
        w.put("/cam/aligned_depth_to_color/image_raw", t + 1_000_000, _depth_message(w, 0, "c", f.depth, "16UC1", SCALE))
    w.close()
    ds = open_dataset(path, input={"depth_scale": SCALE})
    assert ds.pairing["stamp"] == "log times" and len(ds) == len(folder)
    assert ds.timestamps[0] == pytest.approx(folder.timestamps[0] + T0, abs=1e-9)
    with pytest.raises(ValueError, match=r"input.stamp is header but 10 of 10 messages of "
                                         r"/cam/aligned_depth_to_color/image_raw have no header stamp"):
        open_dataset(path, input={"depth_scale": SCALE, "stamp": "header"})
    with pytest.raises(ValueError, match="input.stamp must be one of"):
        open_dataset(path, input={"stamp": "receive"})
