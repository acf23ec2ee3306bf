"""The depth–colour camera model: colour registration (Warp kernel vs NumPy reference, known geometry),
loaders carrying a ColorCamera (7-Scenes default, folder file, config overrides, bad files), calibration
on a synthetic unregistered pair, and eval / resume reopening a run with the camera it used."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lsw.io.color_camera import (FILE_NAME, ColorCameraChoice, camera_record, color_camera_choice, read_color_camera,
                                 write_color_camera)
from lsw.io.color_registration import register_color, register_color_reference
from lsw.io.types import ColorCamera, Intrinsics

SEVEN = "7scenes-redkitchen-0-499"


def _T(t, yaw_deg=0.0):
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


def _box_scene(kd: Intrinsics, holes=0.0, seed=0):
    """Depth of a plane at 2 m with a 0.4 m square at 1 m in front (centred on the optical axis)."""
    h, w = kd.height, kd.width
    y, x = np.mgrid[0:h, 0:w]
    X, Y = (x - kd.cx) / kd.fx, (y - kd.cy) / kd.fy
    depth = np.full((h, w), 2.0, np.float32)
    depth[(np.abs(X) <= 0.2) & (np.abs(Y) <= 0.2)] = 1.0
    if holes:
        depth[np.random.default_rng(seed).random((h, w)) < holes] = 0.0
    return depth


# ------------------------------------------------------------------------------------ registration
def test_kernel_matches_reference():
    kd = Intrinsics(70.0, 70.0, 39.5, 29.5, 80, 60)
    cam = ColorCamera(Intrinsics(80.0, 78.0, 48.0, 35.0, 96, 72), _T([-0.05, 0.01, 0.02], 2.0))
    depth = _box_scene(kd, holes=0.08)
    depth[:, :6] = 0.0                                     # a wide hole: filled from the side / the mean
    rgb = np.random.default_rng(1).random((72, 96, 3)).astype(np.float32)
    out, valid = register_color(rgb, depth, kd, cam)
    ref, ref_valid = register_color_reference(rgb, depth, kd, cam)
    assert out.shape == (60, 80, 3) and out.dtype == np.float32 and valid.dtype == bool
    assert np.abs(out - ref).max() < 1e-4
    assert (valid != ref_valid).mean() < 2e-3
    assert valid.any() and not valid[depth == 0].any()
    again, _ = register_color(rgb, depth, kd, cam)        # cached buffers give the same result
    assert np.array_equal(again, out)


def test_occlusion_and_shift_on_known_geometry():
    """Colour camera 6 cm to the right: the plane strip hidden behind the square is not valid, and a
    colour image rendered from the colour camera maps back onto the depth pixels' own texture."""
    kd = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    kc = Intrinsics(90.0, 90.0, 81.0, 58.0, 160, 120)
    centre = np.array([0.06, 0.0, 0.0])                     # colour centre in depth coordinates
    cam = ColorCamera(kc, _T(-centre))
    depth = _box_scene(kd)

    def texture(P):                                         # smooth colour of a 3D point
        return np.stack([0.5 + 0.4 * np.sin(6 * P[..., 0]), 0.5 + 0.4 * np.cos(5 * P[..., 1]),
                         0.3 + 0.2 * P[..., 2]], -1).astype(np.float32)

    # ray cast the colour camera analytically (square at z = 1, plane at z = 2)
    y, x = np.mgrid[0:kc.height, 0:kc.width]
    d = np.stack([(x - kc.cx) / kc.fx, (y - kc.cy) / kc.fy, np.ones_like(x, float)], -1)
    P1 = centre + d * 1.0
    on_box = (np.abs(P1[..., 0]) <= 0.2) & (np.abs(P1[..., 1]) <= 0.2)
    rgb = texture(np.where(on_box[..., None], P1, centre + d * 2.0))
    out, valid = register_color(rgb, depth, kd, cam)

    yd, xd = np.mgrid[0:kd.height, 0:kd.width]
    P = np.stack([(xd - kd.cx) / kd.fx * depth, (yd - kd.cy) / kd.fy * depth, depth], -1)
    # hidden: the segment from the colour centre to a plane point crosses the square
    s = (1.0 - centre[2]) / (P[..., 2] - centre[2])
    Q = centre + (P - centre) * s[..., None]
    hidden = (depth == 2.0) & (np.abs(Q[..., 0]) <= 0.2) & (np.abs(Q[..., 1]) <= 0.2)
    assert hidden.sum() > 100
    from scipy.ndimage import binary_dilation, binary_erosion
    edges = binary_dilation(hidden, iterations=2) & ~binary_erosion(hidden, iterations=2)
    edges |= binary_dilation(depth == 1.0, iterations=2) & ~binary_erosion(depth == 1.0, iterations=2)
    inner = ~edges & (xd > 3) & (xd < kd.width - 4) & (yd > 3) & (yd < kd.height - 4)
    assert not valid[hidden & inner].any()
    visible = inner & ~hidden
    assert valid[visible].mean() > 0.99
    err = np.abs(out - texture(P))[visible & valid].max()
    naive = np.abs(rgb - texture(P))[visible].mean()
    assert err < 0.01 < naive


def test_outside_and_missing_depth_are_not_valid():
    kd = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    cam = ColorCamera(Intrinsics(50.0, 50.0, 31.5, 23.5, 32, 24), np.eye(4))   # sees only the top-left part
    depth = np.full((48, 64), 1.5, np.float32)
    depth[10:14, 10:14] = 0.0
    rgb = np.random.default_rng(0).random((24, 32, 3)).astype(np.float32)
    out, valid = register_color(rgb, depth, kd, cam)
    assert valid[:24, :32].sum() == 24 * 32 - 16 and not valid[30:].any() and not valid[:, 40:].any()
    assert np.allclose(out[40, 20], rgb[23, 20], atol=1e-6)             # below the image: the edge row
    with pytest.raises(ValueError, match="colour camera expects"):
        register_color(rgb[:20], depth, kd, cam)


# ------------------------------------------------------------------------------------ loaders
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("cc") / "tiny", size="tiny", seed=0)


def _tiny_camera(fx=50.0, tx=-0.02):
    return ColorCamera(Intrinsics(fx, fx, 31.5, 23.5, 64, 48), _T([tx, 0.0, 0.0]), "test camera")


def test_folder_file_and_config_overrides(tiny, tmp_path):
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    plain = open_dataset(tiny)
    assert plain.color_camera is None and plain[0].color_valid is None
    write_color_camera(tiny / FILE_NAME, _tiny_camera())
    try:
        ds = open_dataset(tiny)
        assert ds.color_camera.intrinsics.fx == 50.0 and ds.color_camera.source == "test camera"
        fr, raw = ds[0], plain[0]
        assert fr.rgb.shape == raw.rgb.shape and fr.color_valid.shape == fr.depth.shape
        assert not np.allclose(fr.rgb, raw.rgb) and np.array_equal(fr.depth, raw.depth)
        threaded = list(ds.iter_prefetch(workers=2, ahead=4))        # two loader threads, own buffers each
        assert all(np.array_equal(a.rgb, ds[a.index].rgb) and np.array_equal(a.color_valid, ds[a.index].color_valid)
                   for a in threaded) and len(threaded) == len(ds)
        here = list(ds.iter_prefetch(workers=2, ahead=4, device="cpu"))   # registered in this thread, threads decode
        assert [a.index for a in here] == [a.index for a in threaded]
        assert all(np.array_equal(a.rgb, b.rgb) and np.array_equal(a.color_valid, b.color_valid)
                   for a, b in zip(here, threaded))
        cfg = load_config("base", overrides=["input.color_fx=47", "input.color_translation=[-0.03, 0, 0]"])
        over = open_dataset(tiny, color_camera=color_camera_choice(cfg.input))
        assert over.color_camera.intrinsics.fx == 47.0 and over.color_camera.intrinsics.fy == 50.0
        assert over.color_camera.T_color_depth[0, 3] == -0.03 and "overrides" in over.color_camera.source
        reg = open_dataset(tiny, color_camera=color_camera_choice(load_config(
            "base", overrides=["input.color_camera=registered"]).input))
        assert reg.color_camera is None and np.array_equal(reg[0].rgb, raw.rgb)
        other = tmp_path / "other.yaml"
        write_color_camera(other, _tiny_camera(fx=45.0))
        assert open_dataset(tiny, color_camera=str(other)).color_camera.intrinsics.fx == 45.0
    finally:
        (tiny / FILE_NAME).unlink()


def test_overrides_on_a_registered_dataset_start_from_the_depth_camera(tiny):
    from lsw.io.datasets import open_dataset
    ds = open_dataset(tiny, color_camera=ColorCameraChoice(fx=40.0))
    assert ds.color_camera.intrinsics.fx == 40.0 and ds.color_camera.intrinsics.fy == ds.intrinsics.fy
    with pytest.raises(ValueError, match="registered"):
        ColorCameraChoice("registered", fx=40.0)


def test_bad_files_are_one_line_errors(tiny, tmp_path):
    from lsw.io.datasets import open_dataset
    path = tiny / FILE_NAME
    try:
        path.write_text("fx: 50\nfy: 50\n")
        with pytest.raises(ValueError, match=r"color_camera.yaml: missing key\(s\) cx") as e:
            open_dataset(tiny)
        assert "\n" not in str(e.value)
        write_color_camera(path, ColorCamera(Intrinsics(50, 50, 40, 30, 80, 60), np.eye(4), "wrong size"))
        ds = open_dataset(tiny)
        from lsw.io.datasets import BadFrameError
        with pytest.raises(BadFrameError, match=r"rgb/.*is 64x48, the colour camera \(wrong size\) expects 80x60"):
            ds[0]
    finally:
        path.unlink()
    with pytest.raises(FileNotFoundError, match="nope.yaml: colour-camera file not found"):
        open_dataset(tiny, color_camera=str(tmp_path / "nope.yaml"))


def test_undistorting_loader_refuses_a_colour_camera(tiny, tmp_path):
    import shutil

    from lsw.io.datasets import open_dataset
    fr1 = tmp_path / "rgbd_dataset_freiburg1_x"
    shutil.copytree(tiny, fr1)
    (fr1 / "intrinsics.yaml").unlink()
    assert open_dataset(fr1).color_camera is None
    with pytest.raises(ValueError, match="undistorts its images"):
        open_dataset(fr1, color_camera=_tiny_camera())


def test_7scenes_default_camera(shared_dir):
    from lsw.io.datasets import open_dataset
    from lsw.io.datasets.sevenscenes import SEVENSCENES_COLOR_CAMERA
    root = shared_dir / "data" / SEVEN
    if not root.is_dir():
        pytest.skip("7-Scenes frames not present")
    ds = open_dataset(root, max_frames=2)
    cam = ds.color_camera
    assert cam is SEVENSCENES_COLOR_CAMERA and "Brachmann" in cam.source
    assert cam.intrinsics.fx == 525.5 and abs(cam.baseline - 0.0256) < 1e-9 and cam.T_color_depth[0, 3] < 0
    assert ds.intrinsics.fx == 585.0                                     # frames keep the depth camera
    fr = ds[1]
    assert fr.rgb.shape == (480, 640, 3) and 0.7 < fr.color_valid.mean() < 1.0
    raw, _ = ds.read_stored(1)
    assert not np.allclose(fr.rgb, raw)
    reg = open_dataset(root, max_frames=2, color_camera="registered")
    assert reg.color_camera is None and np.array_equal(reg[1].rgb, raw)


# ------------------------------------------------------------------------------------ calibration
def _unregistered_pair(kd: dict, kc: dict, T, frames):
    from lsw.io.calibration import CalibrationFrame
    from lsw.io.synthetic import make_scene, render_frames
    scene = make_scene("small", seed=0)
    _, depth = render_frames(dataclasses.replace(scene, intrinsics=kd), frames, device="cpu")
    rgb, _ = render_frames(dataclasses.replace(scene, intrinsics=kc), c2w=scene.c2w[frames] @ np.linalg.inv(T),
                           device="cpu")
    return [CalibrationFrame(r, d) for r, d in zip(rgb, depth)]


def test_calibration_recovers_focal_and_baseline():
    from lsw.io.calibration import calibrate_color_camera, edge_score
    W, H = 320, 240
    kd = dict(fx=290.0, fy=290.0, cx=159.5, cy=119.5, width=W, height=H, depth_scale=5000.0)
    kc = dict(fx=262.0, fy=262.0, cx=161.0, cy=118.0, width=W, height=H, depth_scale=5000.0)
    T = _T([-0.025, 0.002, 0.0])
    frames = _unregistered_pair(kd, kc, T, np.arange(0, 60, 10))
    K = Intrinsics(290.0, 290.0, 159.5, 119.5, W, H)
    res = calibrate_color_camera(frames, K)
    k = res.camera.intrinsics
    assert abs(k.fx / 262.0 - 1) < 0.01
    assert np.linalg.norm(res.camera.T_color_depth[:3, 3] - T[:3, 3]) < 0.003
    assert res.score > res.score_initial + 0.1
    truth = ColorCamera(Intrinsics(262.0, 262.0, 161.0, 118.0, W, H), T)
    assert edge_score(frames, K, truth) > res.score_initial + 0.1


def test_calibrate_cli_writes_the_file_lsw_run_reads(tiny, tmp_path, capsys):
    from lsw.cli import main
    from lsw.io.datasets import open_dataset
    out = tmp_path / "cc.yaml"
    assert main(["calibrate", str(tiny), "--frames", "3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "edge-alignment score" in text and "estimate" in text
    cam = read_color_camera(out)
    assert cam.intrinsics.width == 64 and "lsw calibrate" in cam.source
    assert open_dataset(tiny, color_camera=str(out)).color_camera.intrinsics.fx == cam.intrinsics.fx
    assert main(["calibrate", str(tiny), "--frames", "3", "--out", str(out)]) == 1     # no overwrite
    assert "pass --force" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ run / eval / resume
RUN = ["--config", "synthetic", "--no-progress", "--max-frames", "3", "--set", "tracking.iterations=3",
       "--set", "mapping.iterations=3", "--set", "mapping.new_submap_iterations=3", "--set", "run.plot=false"]


def test_eval_and_resume_reopen_the_runs_camera(tiny, tmp_path):
    from lsw.cli import main
    from lsw.config import load_config
    from lsw.eval.run_eval import evaluate_run
    from lsw.io.datasets import open_dataset
    from lsw.slam.checkpoint import RunCheckpointer, open_resume
    from lsw.slam.system import SLAM

    path = tiny / FILE_NAME
    write_color_camera(path, _tiny_camera())
    try:
        out = tmp_path / "run"
        assert main(["run", str(tiny), "--out", str(out), *RUN]) == 0
        rec = json.loads((out / "metrics.json").read_text())["color_camera"]
        assert rec == camera_record(read_color_camera(path))
        kw = dict(mesh=False, refine_iterations=0, lpips=False)
        first = evaluate_run(out, **kw)[0]["render_global"]
        write_color_camera(path, _tiny_camera(fx=40.0, tx=-0.05))        # the folder changes after the run
        assert evaluate_run(out, **kw)[0]["render_global"] == first      # eval scores the run's colour
        # resume: a checkpoint of a run that used the first camera reopens the dataset with it
        cfg = load_config("synthetic", overrides=["tracking.iterations=2", "mapping.iterations=2"])
        ds = open_dataset(tiny, color_camera=_tiny_camera())
        slam = SLAM(cfg, ds.intrinsics)
        slam.step(ds[0])
        ck_dir = tmp_path / "ck"
        ck_dir.mkdir()
        info = {"dataset": str(tiny), "stride": 1, "max_frames": None, "dataset_len": len(ds), "checkpoint_every": 1,
                "color_camera": camera_record(ds.color_camera)}
        RunCheckpointer(ck_dir, 1, info).after_frame(slam, 0, [ds[0].c2w_gt], 0.0, stop=True)
        _, reopened = open_resume(ck_dir)
        assert reopened.color_camera.intrinsics.fx == 50.0
        assert np.array_equal(reopened[1].rgb, ds[1].rgb)
        del info["color_camera"]           # a checkpoint from before the camera model: its run was registered
        RunCheckpointer(ck_dir, 1, info).after_frame(slam, 0, [ds[0].c2w_gt], 0.0, stop=True)
        assert open_resume(ck_dir)[1].color_camera is None
    finally:
        path.unlink()


def test_colour_of_another_size_comes_out_at_the_depth_size(tmp_path):
    """A generic folder whose colour camera has its own size: frames at the depth size and K."""
    import cv2

    from lsw.io.datasets import open_dataset
    root = tmp_path / "g"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        cv2.imwrite(str(root / "rgb" / f"{k}.png"), rng.integers(0, 256, (72, 96, 3), dtype=np.uint8))
        cv2.imwrite(str(root / "depth" / f"{k}.png"), np.full((48, 64), 1500, np.uint16))
    write_color_camera(root / FILE_NAME, ColorCamera(Intrinsics(75.0, 75.0, 47.5, 35.5, 96, 72), _T([-0.02, 0, 0])))
    ds = open_dataset(root, fx=50.0, fy=50.0, cx=31.5, cy=23.5, depth_scale=1000.0)
    assert (ds.intrinsics.width, ds.intrinsics.height) == (64, 48)
    fr = ds[1]
    assert fr.rgb.shape == (48, 64, 3) and fr.color_valid[:, 2:].all()
    assert not fr.color_valid[:, 0].any()      # 2 cm to the right: the depth image's left column is out of view
    with pytest.raises(ValueError, match="colour .* is 96x72 but depth .* is 64x48"):
        open_dataset(root, fx=50.0, fy=50.0, cx=31.5, cy=23.5, depth_scale=1000.0, color_camera="registered")[0]
