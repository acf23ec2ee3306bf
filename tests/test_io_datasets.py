"""Dataset loaders on tiny fixtures written here, the shared 7-Scenes frames, and bad input."""
from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest

from lsw.geometry import rigid_error, se3_exp
from lsw.io.datasets import BadFrameError, detect_kind, open_dataset
from lsw.io.types import Frame, Intrinsics

W, H = 32, 24


# ---- fixture writers ---------------------------------------------------------------------------
def _rgb(rng, w=W, h=H):
    return rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def _depth(rng, w=W, h=H, lo=1000, hi=20000):
    return rng.integers(lo, hi, size=(h, w), dtype=np.uint16)


def _png(path, arr):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), arr)


def _poses(n, seed=0):
    r = np.random.default_rng(seed)
    return [se3_exp(np.concatenate([r.normal(0, 0.5, 3), r.normal(0, 0.3, 3)])) for _ in range(n)]


def _quat_xyzw(R):
    from lsw.geometry import rotmat_to_quat

    w, x, y, z = rotmat_to_quat(R)
    return x, y, z, w


def make_tum(root, rng, n=5, yaml=True, w=W, h=H, gt=True, name_yaml=None):
    """TUM folder with n frames: rgb at t=1+0.1k, depth at +0.005 s, poses at +0.01 s."""
    root.mkdir(parents=True, exist_ok=True)
    rgb_lines, depth_lines = ["# colour images", "# file: x"], ["# depth"]
    gt_lines = ["# timestamp tx ty tz qx qy qz qw"]
    rgbs, depths, poses = [], [], _poses(n)
    for k in range(n):
        t = 1.0 + 0.1 * k
        c, d = _rgb(rng, w, h), _depth(rng, w, h)
        _png(root / "rgb" / f"{t:.6f}.png", c)
        _png(root / "depth" / f"{t + 0.005:.6f}.png", d)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        P = poses[k]
        gt_lines.append(" ".join(f"{v:.9f}" for v in (t + 0.01, *P[:3, 3], *_quat_xyzw(P[:3, :3]))))
        rgbs.append(c)
        depths.append(d)
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if gt:
        (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    if yaml:
        (root / "intrinsics.yaml").write_text(name_yaml or f"fx: 30.0\nfy: 31.0\ncx: {w / 2 - 0.5}\ncy: {h / 2 - 0.5}\n"
                                                          f"width: {w}\nheight: {h}\ndepth_scale: 5000.0\n")
    return rgbs, depths, poses


def make_7scenes(root, rng, n=4, intrinsics=True):
    root.mkdir(parents=True, exist_ok=True)
    poses = _poses(n, 1)
    depths = []
    for k in range(n):
        _png(root / f"frame-{k:06d}.color.png", _rgb(rng))
        d = _depth(rng)
        d[0, :4] = 65535
        _png(root / f"frame-{k:06d}.depth.png", d)
        np.savetxt(root / f"frame-{k:06d}.pose.txt", poses[k])
        depths.append(d)
    if intrinsics:
        np.savetxt(root / "camera-intrinsics.txt", [[29.0, 0, 15.5], [0, 29.0, 11.5], [0, 0, 1]])
    return depths, poses


def make_generic(root, rng, n=3):
    for k in range(n):
        _png(root / "rgb" / f"{k:04d}.png", _rgb(rng))
        _png(root / "depth" / f"{k:04d}.png", _depth(rng))
    return root


# ---- Intrinsics / Frame -------------------------------------------------------------------------
def test_intrinsics_validation_and_helpers():
    k = Intrinsics(500, 510, 319.5, 239.5, 640, 480)
    assert k.K[0, 0] == 500 and k.K[1, 2] == 239.5 and k.K[2, 2] == 1
    s = k.scaled(0.5)
    assert (s.fx, s.fy, s.cx, s.cy, s.width, s.height) == (250, 255, 159.5, 119.5, 320, 240)   # (c + 0.5)·s − 0.5
    c = k.cropped(10)
    assert (c.cx, c.cy, c.width, c.height) == (309.5, 229.5, 620, 460)
    for bad in [(0, 1, 0, 0, 4, 4), (-5, 1, 0, 0, 4, 4), (1, 0, 0, 0, 4, 4), (1, 1, 0, 0, 0, 4),
                (1, 1, 0, 0, 4, -1), (1, 1, np.nan, 0, 4, 4), ("a", 1, 0, 0, 4, 4), (1, 1, 0, 0, 4.5, 4)]:
        with pytest.raises(ValueError):
            Intrinsics(*bad)


def test_frame_validates_shapes():
    Frame(0, 0.0, np.zeros((2, 3, 3)), np.zeros((2, 3)), None)
    with pytest.raises(ValueError):
        Frame(0, 0.0, np.zeros((2, 3, 3)), np.zeros((3, 2)), None)
    with pytest.raises(ValueError):
        Frame(0, 0.0, np.zeros((2, 3)), np.zeros((2, 3)), None)
    with pytest.raises(ValueError):
        Frame(0, 0.0, np.zeros((2, 3, 3)), np.zeros((2, 3)), np.eye(3))


# ---- TUM ----------------------------------------------------------------------------------------
def test_tum_with_intrinsics_yaml(tmp_path, rng):
    root = tmp_path / "seq"
    rgbs, depths, poses = make_tum(root, rng)
    assert detect_kind(root) == "tum"
    ds = open_dataset(root)
    assert ds.kind == "tum" and ds.name == "seq" and len(ds) == 5
    assert ds.intrinsics == Intrinsics(30, 31, W / 2 - 0.5, H / 2 - 0.5, W, H)
    f = ds[2]
    assert f.index == 2 and f.timestamp == pytest.approx(1.2)
    assert f.rgb.dtype == np.float32 and f.rgb.shape == (H, W, 3)
    np.testing.assert_allclose(f.rgb, rgbs[2][:, :, ::-1] / 255.0, atol=1e-7)
    assert f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth, depths[2] / 5000.0, rtol=1e-6)
    np.testing.assert_allclose(f.c2w_gt, poses[2], atol=1e-7)
    assert ds[-1].index == 4
    assert [fr.index for fr in ds] == [0, 1, 2, 3, 4]
    with pytest.raises(IndexError):
        ds[5]
    sub = open_dataset(root, stride=2, max_frames=2)
    assert len(sub) == 2 and sub[1].timestamp == pytest.approx(1.2)
    np.testing.assert_allclose(sub.timestamps, [1.0, 1.2])
    assert sub.gt_poses.shape == (2, 4, 4)


def test_tum_association_and_backwards_timestamp(tmp_path, rng, caplog):
    root = tmp_path / "seq"
    make_tum(root, rng, n=4)
    lines = (root / "rgb.txt").read_text().splitlines()
    # an extra colour frame with no depth within 0.02 s, and one whose timestamp goes backwards
    _png(root / "rgb" / "late.png", _rgb(rng))
    lines.append("1.340000 rgb/late.png")
    lines.append("1.050000 rgb/late.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(root)
    assert len(ds) == 4
    assert any("does not increase" in r.getMessage() and "rgb.txt" in r.getMessage() for r in caplog.records)
    # poses further than 0.08 s away: frames are dropped unless require_pose=False
    gt = (root / "groundtruth.txt").read_text().splitlines()
    (root / "groundtruth.txt").write_text("\n".join(gt[:2]) + "\n")  # only the pose at t=1.01
    assert len(open_dataset(root)) == 1
    ds2 = open_dataset(root, require_pose=False)
    assert len(ds2) == 4 and ds2[3].c2w_gt is None and ds2[0].c2w_gt is not None


def test_tum_freiburg_undistortion_and_crop(tmp_path, rng):
    root = tmp_path / "rgbd_dataset_freiburg1_desk"
    rgbs, depths, _ = make_tum(root, rng, n=2, yaml=False, w=640, h=480)
    ds = open_dataset(root)
    k = ds.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (517.3, 516.5, 318.6, 255.3, 640, 480)
    f = ds[0]
    dist = np.array([0.2624, -0.9531, -0.0054, 0.0026, 1.1633])
    ref = cv2.undistort(rgbs[0][:, :, ::-1].astype(np.float32) / 255.0, k.K, dist)
    inner = (slice(40, -40), slice(40, -40))
    assert np.abs(f.rgb[inner] - ref[inner]).mean() < 1e-2  # cv2.undistort uses 1/32-px fixed-point maps
    assert np.abs(f.rgb[inner] - rgbs[0][:, :, ::-1][inner] / 255.0).mean() > 0.05  # it did change
    # nearest interpolation: every undistorted depth value is an original value (or 0 outside)
    vals = set(np.unique(depths[0] / np.float32(5000.0)).tolist()) | {0.0}
    assert set(np.unique(f.depth).tolist()) <= vals
    raw = open_dataset(root, undistort=False)[0]
    np.testing.assert_allclose(raw.depth, depths[0] / 5000.0, rtol=1e-6)
    cropped = open_dataset(root, crop=8)
    assert cropped.intrinsics.width == 624 and cropped.intrinsics.cx == pytest.approx(310.6)
    assert cropped[0].rgb.shape == (464, 624, 3)
    np.testing.assert_array_equal(cropped[0].depth, f.depth[8:-8, 8:-8])
    # fr3 has no distortion
    root3 = tmp_path / "rgbd_dataset_freiburg3_office"
    _, d3, _ = make_tum(root3, rng, n=1, yaml=False, w=640, h=480)
    ds3 = open_dataset(root3)
    assert ds3.intrinsics.fx == 535.4
    np.testing.assert_allclose(ds3[0].depth, d3[0] / 5000.0, rtol=1e-6)


def test_tum_bad_pose_lines_are_skipped(tmp_path, rng, caplog):
    root = tmp_path / "seq"
    make_tum(root, rng, n=4)
    gt = (root / "groundtruth.txt").read_text().splitlines()
    f = gt[2].split()
    gt[2] = " ".join(f[:2] + ["nan"] + f[3:])  # frame 1: non-finite position
    f = gt[3].split()
    gt[3] = " ".join(f[:4] + ["0", "0", "0", "0"])  # frame 2: zero quaternion
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    ds = open_dataset(root)
    for i in (1, 2):
        with pytest.raises(BadFrameError, match="not finite"):
            ds[i]
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        frames = list(ds)
    assert [fr.index for fr in frames] == [0, 3]
    assert all(np.all(np.isfinite(fr.c2w_gt)) for fr in frames)


def test_corrupt_jpeg_and_png_beside_jpg(tmp_path, rng):
    root = tmp_path / "s"
    make_7scenes(root, rng, n=3)
    (root / "frame-000001.color.png").unlink()
    assert cv2.imwrite(str(root / "frame-000001.color.jpg"), _rgb(rng))
    data = (root / "frame-000001.color.jpg").read_bytes()
    (root / "frame-000001.color.jpg").write_bytes(data[:20] + b"\x00" * 10)
    assert cv2.imwrite(str(root / "frame-000002.color.jpg"), _rgb(rng))  # png and jpg: png is used
    ds = open_dataset(root)
    assert len(ds) == 3 and ds[2].source.endswith("frame-000002.color.png")
    with pytest.raises(BadFrameError, match="frame-000001.color.jpg"):
        ds[1]
    assert [f.index for f in ds] == [0, 2]


def test_tum_bad_intrinsics(tmp_path, rng):
    root = tmp_path / "seq"
    make_tum(root, rng, n=2, yaml=False)
    with pytest.raises(ValueError, match="cannot tell the TUM camera"):
        open_dataset(root)
    for text, msg in [("fx: 0\nfy: 1\ncx: 1\ncy: 1\nwidth: 32\nheight: 24\n", "focal"),
                      ("fx: -3\nfy: 1\ncx: 1\ncy: 1\nwidth: 32\nheight: 24\n", "focal"),
                      ("fx: '30'\nfy: 1\ncx: 1\ncy: 1\nwidth: 32\nheight: 24\n", "must be a number"),
                      ("fx: 30\nfy: 1\ncx: 1\nwidth: 32\nheight: 24\n", "missing key"),
                      ("fx: 30\nfy: 1\ncx: 1\ncy: 1\nwidth: 32\nheight: 24\ndepth_scale: 0\n", "depth_scale"),
                      ("[1, 2\n", "YAML"), ("- 1\n- 2\n", "mapping"),
                      ("!!python/object/apply:os.system ['true']\n", "YAML")]:
        (root / "intrinsics.yaml").write_text(text)
        with pytest.raises(ValueError, match=msg) as e:
            open_dataset(root)
        assert "intrinsics.yaml" in str(e.value)


def test_tum_malformed_lists(tmp_path, rng):
    root = tmp_path / "seq"
    make_tum(root, rng, n=2)
    (root / "groundtruth.txt").write_text("1.0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="groundtruth.txt:1"):
        open_dataset(root)
    (root / "groundtruth.txt").unlink()
    (root / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(ValueError, match="no frames"):
        open_dataset(root)
    (root / "depth.txt").unlink()
    # no longer a TUM folder: rgb/ and depth/ with intrinsics.yaml (with depth_scale) -> generic
    assert detect_kind(root) == "generic" and len(open_dataset(root)) == 2
    with pytest.raises(FileNotFoundError, match="depth.txt"):
        open_dataset(root, kind="tum")


# ---- other formats ------------------------------------------------------------------------------
def test_replica(tmp_path, rng):
    root = tmp_path / "room0"
    res = root / "results"
    poses = _poses(3, 2)
    depths = []
    for k in range(3):
        _png(res / f"frame{k:06d}.jpg", _rgb(rng))
        d = _depth(rng)
        _png(res / f"depth{k:06d}.png", d)
        depths.append(d)
    (root / "traj.txt").write_text("".join(" ".join(f"{v:.12e}" for v in P.ravel()) + "\n" for P in poses))
    assert detect_kind(root) == "replica"
    with pytest.raises(BadFrameError, match="intrinsics expect 1200x680"):
        open_dataset(root)[0]  # default intrinsics are for 1200x680 images
    ds = open_dataset(root, intrinsics=dict(fx=20, fy=20, cx=15.5, cy=11.5, width=W, height=H))
    assert ds.kind == "replica" and len(ds) == 3
    f = ds[1]
    np.testing.assert_allclose(f.depth, depths[1] / 6553.5, rtol=1e-6)
    np.testing.assert_allclose(f.c2w_gt, poses[1], atol=1e-10)
    assert f.rgb.shape == (H, W, 3) and f.timestamp == 1.0
    (root / "traj.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="traj.txt:1: expected 16"):
        open_dataset(root)


def test_scannet(tmp_path, rng, caplog):
    root = tmp_path / "scene0000_00"
    poses = _poses(4, 3)
    depths = []
    for k in range(4):
        _png(root / "color" / f"{k}.jpg", _rgb(rng, 2 * W, 2 * H))
        d = _depth(rng)
        _png(root / "depth" / f"{k}.png", d)
        depths.append(d)
        P = poses[k] if k != 2 else np.full((4, 4), -np.inf)
        (root / "pose").mkdir(exist_ok=True)
        np.savetxt(root / "pose" / f"{k}.txt", P)
    (root / "intrinsic").mkdir()
    K_color = [[60, 0, 31.5, 0], [0, 62, 23.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K_color)
    assert detect_kind(root) == "scannet"
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        ds = open_dataset(root)
    assert any("non-finite poses" in r.getMessage() for r in caplog.records)
    assert len(ds) == 3 and ds.timestamps.tolist() == [0.0, 1.0, 3.0]
    assert (ds.intrinsics.width, ds.intrinsics.height, ds.intrinsics.fx, ds.intrinsics.fy) == (W, H, 30, 31)
    f = ds[2]
    assert f.rgb.shape == (H, W, 3)
    np.testing.assert_allclose(f.depth, depths[3] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(f.c2w_gt, poses[3], atol=1e-7)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", [[25, 0, 15.5], [0, 26, 11.5], [0, 0, 1]])
    assert open_dataset(root).intrinsics == Intrinsics(25, 26, 15.5, 11.5, W, H)


def test_scannetpp(tmp_path, rng):
    root = tmp_path / "abc123"
    dslr = root / "dslr"
    P = np.diag([1.0, -1.0, -1.0, 1.0])
    poses = _poses(3, 4)
    frames = []
    names = [f"DSC{k:05d}.JPG" for k in range(3)]
    depths = []
    for k, name in enumerate(names):
        _png(dslr / "undistorted_images" / name.replace(".JPG", ".png"), _rgb(rng, 2 * W, 2 * H))
        (dslr / "undistorted_images" / name.replace(".JPG", ".png")).rename(dslr / "undistorted_images" / name)
        d = _depth(rng, 2 * W, 2 * H)
        _png(dslr / "undistorted_depths" / name.replace(".JPG", ".png"), d)
        depths.append(d)
        frames.append({"file_path": name, "transform_matrix": (P @ poses[k] @ P.T).tolist()})
    meta = {"fl_x": 60.0, "fl_y": 61.0, "cx": 31.5, "cy": 23.5, "w": 2 * W, "h": 2 * H,
            "frames": frames[:2], "test_frames": frames[2:]}
    (dslr / "nerfstudio").mkdir(parents=True)
    (dslr / "nerfstudio" / "transforms_undistorted.json").write_text(json.dumps(meta))
    assert detect_kind(root) == "scannetpp"
    ds = open_dataset(root)
    assert len(ds) == 2 and ds.intrinsics == Intrinsics(60, 61, 31.5, 23.5, 2 * W, 2 * H)
    np.testing.assert_allclose(ds[1].c2w_gt, poses[1], atol=1e-12)
    np.testing.assert_allclose(ds[1].depth, depths[1] / 1000.0, rtol=1e-6)
    assert len(open_dataset(root, split="all")) == 3
    half = open_dataset(root, split="test", image_scale=0.5)
    assert len(half) == 1 and half.intrinsics.width == W and half.intrinsics.fx == 30
    f = half[0]
    assert f.rgb.shape == (H, W, 3)
    np.testing.assert_allclose(f.depth, depths[2][::2, ::2] / 1000.0, rtol=1e-6)  # nearest = even pixels
    (dslr / "train_test_lists.json").write_text(json.dumps({"train": [names[1], names[0]], "test": [names[2]]}))
    np.testing.assert_allclose(open_dataset(root)[0].c2w_gt, poses[1], atol=1e-12)
    with pytest.raises(ValueError, match="split"):
        open_dataset(root, split="val")


def test_7scenes_fixture(tmp_path, rng):
    root = tmp_path / "seq-01"
    depths, poses = make_7scenes(root, rng)
    assert detect_kind(root) == "7scenes"
    ds = open_dataset(root)
    assert ds.kind == "7scenes" and ds.intrinsics == Intrinsics(29, 29, 15.5, 11.5, W, H)
    f = ds[1]
    assert np.all(f.depth[0, :4] == 0)  # 65535 = invalid
    np.testing.assert_allclose(f.depth[1:], depths[1][1:] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(f.c2w_gt, poses[1], atol=1e-7)
    assert f.timestamp == pytest.approx(1 / 30)


def test_shared_7scenes_frames(shared_dir):
    root = shared_dir / "data" / "7scenes-redkitchen-150-199"
    if not root.is_dir():
        pytest.skip("shared 7-Scenes frames are not present")
    ds = open_dataset(root, stride=10)
    assert ds.kind == "7scenes" and len(ds) == 5
    assert ds.intrinsics == Intrinsics(585, 585, 320, 240, 640, 480)
    assert len(open_dataset(root)) == 50
    frames = list(ds)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    pre = list(ds.iter_prefetch())
    assert all(np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth) for a, b in zip(frames, pre))
    assert frames[0].timestamp == pytest.approx(150 / 30)
    for f in frames:
        assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
        assert 0.0 <= f.rgb.min() and f.rgb.max() <= 1.0 and f.rgb.std() > 0.05
        valid = f.depth[f.depth > 0]
        assert valid.size > 0.5 * f.depth.size and 0.3 < np.median(valid) < 5.0 and valid.max() < 10.0
        assert rigid_error(f.c2w_gt) < 1e-3
    # consecutive frames at 30 Hz move a few cm
    step = np.linalg.norm(frames[1].c2w_gt[:3, 3] - frames[0].c2w_gt[:3, 3])
    assert 0.0 < step < 0.5


def test_generic(tmp_path, rng):
    root = make_generic(tmp_path / "g", rng)
    assert detect_kind(root) == "generic"
    with pytest.raises(ValueError, match="fx, fy, cx, cy, depth_scale"):
        open_dataset(root)
    with pytest.raises(ValueError, match="depth_scale"):
        open_dataset(root, fx=30, fy=30, cx=15.5, cy=11.5)
    with pytest.raises(ValueError, match="focal"):
        open_dataset(root, fx=0, fy=30, cx=15.5, cy=11.5, depth_scale=1000)
    ds = open_dataset(root, fx=30, fy=30, cx=15.5, cy=11.5, depth_scale=1000)
    assert len(ds) == 3 and ds[0].c2w_gt is None and ds.intrinsics.width == W
    poses = _poses(3, 5)
    (root / "pose").mkdir()
    for k, P in enumerate(poses):
        np.savetxt(root / "pose" / f"{k:04d}.txt", P)
    ds = open_dataset(root, fx=30, fy=30, cx=15.5, cy=11.5, depth_scale=1000)
    np.testing.assert_allclose(ds[2].c2w_gt, poses[2], atol=1e-7)
    lines = [" ".join(f"{v:.9f}" for v in (10 + k, *P[:3, 3], *_quat_xyzw(P[:3, :3]))) for k, P in enumerate(poses)]
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    ds = open_dataset(root, fx=30, fy=30, cx=15.5, cy=11.5, depth_scale=1000)
    assert ds[1].timestamp == 11.0
    np.testing.assert_allclose(ds[1].c2w_gt, poses[1], atol=1e-7)
    (root / "groundtruth.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(ValueError, match="2 poses for 3 frames"):
        open_dataset(root, fx=30, fy=30, cx=15.5, cy=11.5, depth_scale=1000)


# ---- detection and options ----------------------------------------------------------------------
def test_detection_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        open_dataset(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="looked for: rgb.txt and depth.txt") as e:
        open_dataset(empty)
    assert str(empty) in str(e.value) and "7-Scenes" in str(e.value)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ValueError, match="is not a folder"):
        open_dataset(tmp_path / "afile")
    with pytest.raises(ValueError, match="unknown dataset kind"):
        open_dataset(empty, kind="kitti")
    with pytest.raises(ValueError, match="no frame-NNNNNN"):
        open_dataset(empty, kind="7scenes")


def test_bad_options(tmp_path, rng):
    root = tmp_path / "seq"
    make_tum(root, rng, n=2)
    with pytest.raises(ValueError, match="unknown option.*crpo"):
        open_dataset(root, crpo=3)
    for kw in [dict(stride=0), dict(stride=1.5), dict(max_frames=0), dict(crop=-1), dict(crop=20)]:
        with pytest.raises(ValueError):
            open_dataset(root, **kw)


# ---- bad frames -------------------------------------------------------------------------------
def _bad_case(tmp_path, rng, damage):
    root = tmp_path / "s"
    depths, poses = make_7scenes(root, rng, n=5)
    damage(root)
    return open_dataset(root)


@pytest.mark.parametrize("case,msg", [
    ("corrupt_png", "cannot decode"),
    ("truncated_png", "truncated PNG"),
    ("truncated_jpg", "truncated JPEG"),
    ("empty_file", "empty"),
    ("missing_depth", "not found"),
    ("size_mismatch", "but depth"),
    ("depth_8bit", "dtype uint8"),
    ("nan_pose", "not finite"),
    ("nonrigid_pose", "not rigid"),
    ("garbage_pose", "non-numeric"),
])
def test_bad_frame_in_middle(tmp_path, rng, caplog, case, msg):
    def damage(root):
        c, d, p = (root / f"frame-000002.{s}" for s in ("color.png", "depth.png", "pose.txt"))
        if case == "corrupt_png":
            data = bytearray(c.read_bytes())  # IEND intact, image data scrambled
            data[40:80] = b"\xff" * 40
            c.write_bytes(bytes(data))
        elif case == "truncated_png":
            data = d.read_bytes()
            d.write_bytes(data[: len(data) // 2])
        elif case == "truncated_jpg":
            c.unlink()
            c = c.with_suffix(".jpg")
            assert cv2.imwrite(str(c), _rgb(rng))
            data = c.read_bytes()
            c.write_bytes(data[: len(data) - 40])
        elif case == "empty_file":
            c.write_bytes(b"")
        elif case == "missing_depth":
            d.unlink()
        elif case == "size_mismatch":
            _png(d, _depth(rng, W + 2, H))
        elif case == "depth_8bit":
            _png(d, _rgb(rng)[:, :, 0])
        elif case == "nan_pose":
            P = np.eye(4)
            P[0, 3] = np.nan
            np.savetxt(p, P)
        elif case == "nonrigid_pose":
            np.savetxt(p, np.diag([1.1, 1.0, 1.0, 1.0]))
        elif case == "garbage_pose":
            p.write_text("1 2 three\n")

    ds = _bad_case(tmp_path, rng, damage)
    assert len(ds) == 5
    with pytest.raises(BadFrameError, match=msg) as e:
        ds[2]
    assert isinstance(e.value, ValueError) and "frame-000002" in str(e.value) and "\n" not in str(e.value)
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        got = [f.index for f in ds]
    assert got == [0, 1, 3, 4]
    assert [f.index for f in ds.iter_prefetch(workers=2, ahead=3)] == got
    assert any("skipping" in r.getMessage() and "frame-000002" in r.getMessage() for r in caplog.records)


def test_depth_sanitised_and_empty_depth_flagged(tmp_path, rng, caplog):
    root = make_generic(tmp_path / "g", rng, n=3)
    bad = np.linspace(0.5, 2.0, W * H, dtype=np.float32).reshape(H, W)
    bad[0, 0], bad[0, 1], bad[0, 2] = np.nan, np.inf, -1.0
    (root / "depth" / "0001.png").unlink()
    assert cv2.imwrite(str(root / "depth" / "0001.tiff"), bad)
    _png(root / "depth" / "0002.png", np.zeros((H, W), np.uint16))
    ds = open_dataset(root, fx=30, fy=30, cx=15.5, cy=11.5, depth_scale=1.0)
    f = ds[1]
    assert np.all(np.isfinite(f.depth)) and np.all(f.depth[0, :3] == 0) and f.depth[1, 0] > 0
    with caplog.at_level(logging.WARNING, logger="lsw.io"):
        frames = list(ds)
    assert len(frames) == 3 and not frames[2].depth.any()  # returned; the SLAM side decides
    assert ds.empty_depth_indices == {2}
    assert any("no valid pixel" in r.getMessage() and "0002.png" in r.getMessage() for r in caplog.records)


def test_too_many_bad_frames_and_single_frame(tmp_path, rng):
    root = tmp_path / "s"
    make_7scenes(root, rng, n=4)
    for k in range(4):
        (root / f"frame-{k:06d}.depth.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="none of the 4 frames"):
        list(open_dataset(root))
    with pytest.raises(ValueError, match="3 bad frames in a row"):
        list(open_dataset(root, max_consecutive_bad=3))
    with pytest.raises(ValueError, match="3 bad frames in a row"):
        list(open_dataset(root, max_consecutive_bad=3).iter_prefetch())
    one = tmp_path / "one"
    make_7scenes(one, rng, n=1)
    ds = open_dataset(one)
    assert len(ds) == 1 and len(list(ds)) == 1


def test_import_is_light():
    import subprocess
    import sys

    code = ("import sys, lsw.io, lsw.io.datasets, lsw.io.types, lsw.eval.metrics, lsw.io.trajectory, lsw.io.ply;"
            "print(','.join(m for m in ('cv2', 'trimesh', 'yaml', 'skimage') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
