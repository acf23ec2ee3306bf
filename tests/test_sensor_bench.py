"""The sensor-like benchmark: mesh ray casting (Warp vs NumPy), the Kinect-v1 depth model (noise statistics,
quantisation, dropouts, IR shadows), the colour camera's geometry and exposure, the writer and the builder."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lsw.geometry import invert_pose, make_pose
from lsw.io.color_camera import read_color_camera, write_color_camera
from lsw.io.kinect_v1 import (KinectV1Model, default_color_camera, depth_dropout_mask, depth_step, disparity_depth,
                              exposure_gains)
from lsw.io.mesh_raycast import MeshScene, raycast, raycast_reference
from lsw.io.sensor_bench import extend_path, write_sensor_sequence
from lsw.io.types import Intrinsics

SHARED_7SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-0-499"
QUIET = KinectV1Model(blobs=False, dark_surfaces=False)


def _quad(z, half_w, half_h, cx=0.0, cy=0.0):
    v = np.array([[cx - half_w, cy - half_h, z], [cx + half_w, cy - half_h, z], [cx + half_w, cy + half_h, z],
                  [cx - half_w, cy + half_h, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def wall_and_card(card_z=1.5, wall_z=3.0, card_half=0.3):
    """A wall at z = wall_z and a square card at card_z in front of it (world = camera at identity), coloured
    by position so interpolation is visible."""
    vw, fw = _quad(wall_z, 4.0, 3.0)
    vc, fc = _quad(card_z, card_half, card_half)
    v = np.concatenate([vw, vc])
    f = np.concatenate([fw, fc + 4])
    c = np.clip(0.5 + 0.1 * v[:, [0, 1, 2]], 0, 1).astype(np.float32)
    return v, f, c


def test_raycast_matches_numpy_reference():
    v, f, c = wall_and_card()
    c2w = make_pose(np.eye(3), [0.05, -0.02, 0.0])
    args = (c2w, 20.0, 20.0, 7.5, 5.5, 16, 12)
    got = raycast(MeshScene(v, f, c, device="cpu"), *args, projector_offset=(0.3, 0.0, 0.0))
    ref = raycast_reference(v, f, c, *args, projector_offset=(0.3, 0.0, 0.0))
    np.testing.assert_allclose(got["depth"], ref["depth"], atol=1e-5)
    np.testing.assert_allclose(got["cos"], ref["cos"], atol=1e-5)
    np.testing.assert_allclose(got["rgb"], ref["rgb"], atol=1e-4)
    assert (got["shadow"] == ref["shadow"]).all() and ref["shadow"].any() and not ref["shadow"].all()


def test_ir_shadow_band_left_of_the_card_with_the_projected_width():
    v, f, c = wall_and_card()
    fx, W, H = 146.25, 160, 120
    out = raycast(MeshScene(v, f, c, device="cpu"), np.eye(4), fx, fx, 79.5, 59.5, W, H,
                  projector_offset=(0.075, 0.0, 0.0))
    row = out["shadow"][0, 60]
    cols = np.nonzero(row)[0]
    card = np.nonzero(np.abs(out["depth"][0, 60] - 1.5) < 1e-3)[0]
    assert cols.size and cols.max() < card.min()                       # on the left of the card
    want = fx * 0.075 * (1 / 1.5 - 1 / 3.0)                            # 3.66 px
    assert abs(cols.size - want) <= 1.0 and cols.max() == card.min() - 1


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_depth_noise_follows_sigma_z_squared_and_the_disparity_lattice(z):
    fx = 585.0
    rng = np.random.default_rng(0)
    meas = disparity_depth(np.full((480, 640), z, np.float32), fx, QUIET, rng).astype(np.float64)
    assert (meas > 0).all()
    sigma = QUIET.sigma_z_coeff * z * z
    assert abs(meas.std() / sigma - 1.0) < 0.12
    assert abs(meas.mean() - z) < 0.2 * sigma + 1e-4
    disp = fx * QUIET.baseline_m / meas / QUIET.disparity_step_px      # multiples of the 1/8-px step
    assert np.abs(disp - np.round(disp)).max() < 1e-3
    levels = np.unique(np.round(meas, 6))
    near = levels[np.abs(levels - z) < 3 * max(sigma, depth_step(z, fx, QUIET))]
    step = np.median(np.diff(near))
    assert abs(step / depth_step(z, fx, QUIET) - 1.0) < 0.05


def test_dropouts_range_grazing_edges_and_shadow():
    H, W = 120, 160
    rng = np.random.default_rng(1)
    z = np.full((H, W), 2.0)
    z[:, 80:] = 3.0                                                    # a depth edge at column 80
    z[:10] = 4.5                                                       # beyond the range
    z[10:20] = 0.6                                                     # too close
    cos = np.full((H, W), 0.9)
    cos[20:30] = 0.1                                                   # grazing
    shadow = np.zeros((H, W), bool)
    shadow[100:, :5] = True
    drop = depth_dropout_mask(z, z, cos, shadow, np.full((H, W, 3), 0.5), QUIET, rng, 0, 0)
    assert drop[:30].all() and drop[100:, :5].all()
    edge = drop[30:100, 78:82]
    assert 0.4 < edge.mean() < 0.8                                     # edge_drop_p 0.6 in a 1-px band
    assert not drop[30:100, 10:70].any() and not drop[30:100, 90:150].any()


def test_exposure_gains_are_smooth_with_steps_and_seeded():
    m = KinectV1Model(gain_steps=3)
    g = exposure_gains(600, 30.0, m, seed=4)
    assert g.shape == (600, 3) and (g > 0).all()
    np.testing.assert_array_equal(g, exposure_gains(600, 30.0, m, seed=4))
    jumps = np.abs(np.diff(np.log(g[:, 1])))
    assert (jumps > 0.09).sum() == 3 and np.sort(jumps)[-4] < 0.02   # three AE steps, smooth elsewhere
    assert not np.allclose(g[:, 0], g[:, 1])                          # white balance drifts per channel


def _tiny_sequence(tmp_path, name="seq", frames=3, **kw):
    v, f, c = wall_and_card()
    c2w = np.stack([make_pose(np.eye(3), [0.01 * i, 0.0, 0.0]) for i in range(frames)])
    K = Intrinsics(146.25, 146.25, 80.0, 60.0, 160, 120)
    cam = default_color_camera(160, 120)
    out = write_sensor_sequence(tmp_path / name, v, f, c, c2w, depth_intrinsics=K, color_camera=cam, seed=3,
                                device="cpu", **kw)
    return out, c2w, K


def test_colour_camera_geometry_and_exposure_in_the_written_sequence(tmp_path):
    import cv2

    from lsw.io.datasets import open_dataset

    v, f, _ = wall_and_card()
    c = np.full((len(v), 3), 0.1, np.float32)
    c[4:] = 0.9                                                       # a bright card on a dark wall
    c2w = np.stack([make_pose(np.eye(3), [0.0, 0.0, 0.0])] * 2)
    K = Intrinsics(146.25, 146.25, 80.0, 60.0, 160, 120)
    out = write_sensor_sequence(tmp_path / "geo", v, f, c, c2w, depth_intrinsics=K,
                                color_camera=default_color_camera(160, 120), seed=0, device="cpu",
                                model=KinectV1Model(blur_sigma_px=0.0, color_noise_sigma=0.0, gain_steps=1))
    cam = read_color_camera(out / "color_camera.yaml")
    rgb = cv2.imread(str(out / "rgb" / "000000.png"))[:, :, ::-1].astype(np.float64) / 255
    bright = rgb.mean(2) > 0.5
    ys, xs = np.nonzero(bright)
    T_cw = cam.T_color_depth @ invert_pose(c2w[0])                   # world -> colour camera
    p = T_cw[:3, :3] @ np.array([0.0, 0.0, 1.5]) + T_cw[:3, 3]       # the card's centre
    k = cam.intrinsics
    u, w = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
    assert abs(xs.mean() - u) < 0.5 and abs(ys.mean() - w) < 0.5
    assert abs(u - K.cx) > 2.0                                        # unregistered: the depth camera sees it at cx
    ds = open_dataset(out)
    assert len(ds) == 2 and ds.intrinsics.fx == K.fx
    np.testing.assert_allclose(ds[0].c2w_gt, c2w[0], atol=1e-6)
    gains = np.loadtxt(out / "exposure.txt")[:, 1:]
    lin = [(cv2.imread(str(out / "rgb" / f"{i:06d}.png")).astype(np.float64) / 255) ** 2.2 for i in (0, 1)]
    ratio = lin[1][bright].mean() / lin[0][bright].mean()
    assert abs(ratio / (gains[1].mean() / gains[0].mean()) - 1.0) < 0.03   # brightness follows the gain curve


def test_writer_is_deterministic_and_writes_the_tum_layout(tmp_path):
    a, c2w, _ = _tiny_sequence(tmp_path, "a")
    b, _, _ = _tiny_sequence(tmp_path, "b")
    for rel in ("rgb/000002.png", "depth/000002.png", "groundtruth.txt", "color_camera.yaml", "exposure.txt"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "mesh.ply").is_file() and (a / "sensor_bench.yaml").is_file()
    with pytest.raises(FileExistsError):
        _tiny_sequence(tmp_path, "a")
    np.testing.assert_array_equal(extend_path(c2w, 7)[:, 0, 3], [0.0, 0.01, 0.02, 0.01, 0.0, 0.01, 0.02])


@pytest.mark.skipif(not SHARED_7SCENES.is_dir(), reason="shared 7-Scenes frames not present")
def test_builder_from_real_frames(tmp_path):
    from lsw.cli import main
    from lsw.io.datasets import open_dataset

    out = tmp_path / "k1"
    assert main(["synth", str(out), "--sensor", "kinect1", "--from-frames", str(SHARED_7SCENES), "--source-frames",
                 "3", "--voxel", "0.05", "--color-stride", "2", "--frames", "4", "--device", "cpu"]) == 0
    ds = open_dataset(out)
    assert len(ds) == 4 and ds.kind == "tum"
    src = open_dataset(SHARED_7SCENES, max_frames=3)
    np.testing.assert_allclose(ds[3].c2w_gt[:3, 3], src[1].c2w_gt[:3, 3], atol=1e-4)   # path 0 1 2 1
    d = ds[0].depth
    assert 0.5 < (d > 0).mean() < 0.97 and d[d > 0].min() >= 0.8 and d.max() <= 4.0
    assert read_color_camera(out / "color_camera.yaml").intrinsics.fx == 525.0
    ctrl = tmp_path / "k1reg"                 # the control variant on the same scene and path
    assert main(["synth", str(ctrl), "--sensor", "kinect1", "--from-frames", str(SHARED_7SCENES), "--source-frames",
                 "3", "--mesh", str(out / "mesh.ply"), "--registered-color", "--frames", "4", "--device", "cpu"]) == 0
    cam = read_color_camera(ctrl / "color_camera.yaml")
    assert cam.intrinsics == ds.intrinsics and np.array_equal(cam.T_color_depth, np.eye(4))
    assert (ctrl / "depth" / "000003.png").read_bytes() == (out / "depth" / "000003.png").read_bytes()
    own = default_color_camera()
    write_color_camera(tmp_path / "cam.yaml", type(own)(Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480),
                                                        own.T_color_depth, "test"))
    assert main(["synth", str(tmp_path / "k1cam"), "--sensor", "kinect1", "--from-frames", str(SHARED_7SCENES),
                 "--source-frames", "3", "--mesh", str(out / "mesh.ply"), "--color-camera", str(tmp_path / "cam.yaml"),
                 "--frames", "1", "--device", "cpu"]) == 0
    assert read_color_camera(tmp_path / "k1cam" / "color_camera.yaml").intrinsics.fx == 600.0


def test_smooth_path_keeps_a_straight_constant_path():
    c2w = np.stack([make_pose(np.eye(3), [0.1 * i, 0.0, 0.0]) for i in range(20)])
    from lsw.io.sensor_bench import smooth_path

    s = smooth_path(c2w, 2.0)
    np.testing.assert_allclose(s[8:12], c2w[8:12], atol=1e-9)   # beyond the filter's reach of the ends
    np.testing.assert_array_equal(smooth_path(c2w, 0.0), c2w)


def test_cli_model_settings_are_checked(tmp_path, capsys):
    from lsw.cli import main
    from lsw.cli.synth import sensor_model

    assert sensor_model(["gain_steps=0", "grazing_cos=[0.4, 0.2]", "blobs=false"]) == KinectV1Model(
        gain_steps=0, grazing_cos=(0.4, 0.2), blobs=False)
    for bad in ("nope=1", "gain_steps=abc", "blobs=1", "gain_drift_sigma=-1"):
        with pytest.raises(ValueError):
            sensor_model([bad])
    rc = main(["synth", str(tmp_path / "x"), "--sensor", "kinect1", "--from-frames", str(tmp_path),
               "--model-set", "nope=1"])
    assert rc != 0 and "nope" in capsys.readouterr().err and not (tmp_path / "x").exists()
    write_color_camera(tmp_path / "cam.yaml", default_color_camera())
    rc = main(["synth", str(tmp_path / "y"), "--sensor", "kinect1", "--from-frames", str(tmp_path),
               "--registered-color", "--color-camera", str(tmp_path / "cam.yaml")])
    assert rc != 0 and "exclude" in capsys.readouterr().err and not (tmp_path / "y").exists()
