"""Synthetic benchmark generator: determinism, exact geometry, trajectory properties, TUM round trip, CLI."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from lsw.geometry import invert_pose, rotation_angle_deg
from lsw.io.synthetic import generate_sequence, make_scene, render_frames
from lsw.io.synthetic_scene import ROOM, distance_to_boxes


def _hashes(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny_views():
    scene = make_scene("tiny", 0)
    rgb, depth = render_frames(scene, [0, 2], device="cpu")
    return scene, rgb, depth


def _backproject(depth, K, c2w):
    """(H,W) depth -> (P,3) world points of valid pixels and their (P,) pixel indices."""
    H, W = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pc = np.stack([(u - K["cx"]) / K["fx"] * z, (v - K["cy"]) / K["fy"] * z, z], 1)
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    a = generate_sequence(tmp_path / "a", size="tiny", seed=3, noise=True, device="cpu")
    b = generate_sequence(tmp_path / "b", size="tiny", seed=3, noise=True, device="cpu")
    c = generate_sequence(tmp_path / "c", size="tiny", seed=4, noise=True, device="cpu")
    ha, hb, hc = _hashes(a), _hashes(b), _hashes(c)
    assert len(ha) == 10 * 2 + 6 and ha == hb
    frames = [k for k in ha if k.endswith(".png")]
    assert all(ha[k] != hc[k] for k in frames)


def test_depth_reprojects_between_frames(tiny_views):
    scene, _, depth = tiny_views
    K = scene.intrinsics
    da, db = depth[0], depth[1]
    pw = _backproject(da, K, scene.c2w[0])
    T_cw_b = invert_pose(scene.c2w[2])
    pb = pw @ T_cw_b[:3, :3].T + T_cw_b[:3, 3]
    u = pb[:, 0] / pb[:, 2] * K["fx"] + K["cx"]
    v = pb[:, 1] / pb[:, 2] * K["fy"] + K["cy"]
    H, W = db.shape
    inside = (pb[:, 2] > 0) & (u >= 0) & (v >= 0) & (u < W - 1) & (v < H - 1)
    u, v, zb = u[inside], v[inside], pb[inside, 2]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    nb = np.stack([db[v0, u0], db[v0, u0 + 1], db[v0 + 1, u0], db[v0 + 1, u0 + 1]], 1)
    # bilinear interpolation of inverse depth is exact on planes; skip pixels straddling an edge
    smooth = (nb.min(1) > 0) & (nb.max(1) < 1.02 * nb.min(1))
    fu, fv = u - u0, v - v0
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
    inv = (w / np.where(nb > 0, nb, 1.0)).sum(1)
    # visible from b: the interpolated depth is not in front of the projected point
    visible = smooth & (1.0 / inv > zb - 0.05)
    assert visible.sum() > 0.4 * da.size
    err = np.abs(1.0 / inv[visible] - zb[visible])
    assert np.median(err) < 1e-3
    assert np.percentile(err, 90) < 5e-3


def test_backprojected_points_lie_in_the_room(tiny_views):
    scene, rgb, depth = tiny_views
    assert (depth > 0).mean() > 0.99
    assert depth[depth > 0].min() > 0.3  # nothing closer than a Kinect can see
    assert np.all((rgb >= 0) & (rgb <= 1)) and rgb.std() > 0.05
    pw = _backproject(depth[0], scene.intrinsics, scene.c2w[0])
    assert np.all(pw > -1e-3) and np.all(pw < np.array(ROOM) + 1e-3)
    floor = pw[:, 2] < 0.01
    assert floor.sum() > 50 and np.abs(pw[floor, 2]).max() < 1e-3  # the floor is exactly z = 0


def test_texture_has_signal_everywhere(tiny_views):
    _, rgb, depth = tiny_views
    grey = rgb[0].mean(2)
    gy, gx = np.gradient(grey)
    g = np.hypot(gx, gy)
    # local gradient energy in 8x8 cells: every cell has texture
    cells = g[:48, :64].reshape(6, 8, 8, 8).mean((1, 3))
    assert cells.min() > 0.003 and np.median(cells) > 0.01


@pytest.mark.parametrize("size", ["small", "bench"])
def test_trajectory_loops_and_moves_like_a_handheld_camera(size):
    scene = make_scene(size, 0)
    P = scene.c2w
    n = len(P)
    assert n == {"small": 60, "bench": 600}[size]
    pos = P[:, :3, 3]
    # a revisit: a later pose within 0.3 m and 20 deg of an early one, at least 20 frames apart
    found = False
    for i in range(min(10, n)):
        for j in range(i + 20, n):
            if (np.linalg.norm(pos[j] - pos[i]) < 0.3
                    and rotation_angle_deg(P[i, :3, :3].T @ P[j, :3, :3]) < 20.0):
                found = True
    assert found
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    turn = np.array([rotation_angle_deg(P[i, :3, :3].T @ P[i + 1, :3, :3]) for i in range(n - 1)])
    lim_t, lim_r = (0.015, 1.0) if size == "bench" else (0.05, 3.0)
    assert step.max() <= lim_t and turn.max() <= lim_r and step.min() > 0.0
    assert np.all(P[:, 2, 1] < -0.7)  # image "down" points down in the world: never upside down
    assert distance_to_boxes(pos, scene.boxes).min() > 0.5  # never inside (or touching) furniture
    assert np.all((pos > 0.5) & (pos < np.array(ROOM) - 0.5))
    K = scene.intrinsics
    assert 0.8 * K["width"] <= K["fx"] <= 0.9 * K["width"] and K["cx"] == (K["width"] - 1) / 2


def test_written_sequence_loads_as_tum_with_exact_ground_truth(tmp_path, tiny_views):
    from lsw.io.datasets import open_dataset

    scene, rgb, depth = tiny_views
    out = generate_sequence(tmp_path / "exact", size="tiny", seed=0, noise=False, device="cpu")
    ds = open_dataset(out)
    assert ds.kind == "tum" and len(ds) == 10
    K = ds.intrinsics
    assert (K.fx, K.cx, K.width, K.height) == (scene.intrinsics["fx"], scene.intrinsics["cx"], 64, 48)
    for k, i in enumerate([0, 2]):
        f = ds[i]
        assert np.abs(f.c2w_gt - scene.c2w[i]).max() < 1e-6
        assert np.abs(f.depth - depth[k]).max() <= 0.5 / 5000 + 1e-6   # only quantised
        assert np.abs(f.rgb - rgb[k]).max() <= 0.5 / 255 + 1e-6
    import trimesh

    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert mesh.faces.shape == scene.faces.shape and np.allclose(mesh.vertices, scene.vertices, atol=1e-6)


def test_noise_model_is_kinect_like(tmp_path, tiny_views):
    from lsw.io.images import read_depth

    scene, _, depth = tiny_views
    out = generate_sequence(tmp_path / "noisy", size="tiny", seed=0, noise=True, device="cpu")
    noisy = read_depth(out / "depth" / "000002.png", 5000.0)
    exact = depth[1]
    valid = noisy > 0
    assert 0.75 < valid.mean() < 0.995  # holes and dropouts, but mostly valid
    err = noisy[valid] - exact[valid]
    assert 0.0005 < np.abs(err).mean() < 0.02 and abs(np.median(err)) < 0.002


def test_cli_writes_and_refuses_non_empty(tmp_path, capsys):
    from lsw.cli import main

    out = tmp_path / "cli"
    assert main(["synth", str(out), "--size", "tiny", "--seed", "2", "--no-noise", "--device", "cpu"]) == 0
    assert (out / "rgb" / "000009.png").is_file() and (out / "groundtruth.txt").is_file()
    assert "10 frames" in capsys.readouterr().out
    before = _hashes(out)
    assert main(["synth", str(out), "--size", "tiny", "--device", "cpu"]) == 1
    assert "not empty" in capsys.readouterr().err and _hashes(out) == before
    (out / "notes.txt").write_text("keep me")
    assert main(["synth", str(out), "--size", "tiny", "--seed", "2", "--device", "cpu", "--overwrite"]) == 0
    assert (out / "notes.txt").read_text() == "keep me" and _hashes(out) != before


def test_bad_arguments():
    with pytest.raises(ValueError, match="size"):
        make_scene("huge")
    with pytest.raises(ValueError, match="seed"):
        make_scene("tiny", -1)
    scene = make_scene("tiny")
    with pytest.raises(ValueError, match="indices"):
        render_frames(scene, [10], device="cpu")


def test_render_arbitrary_pose_matches_trajectory_view(tiny_views):
    scene, rgb, depth = tiny_views
    r, d = render_frames(scene, c2w=scene.c2w[2], device="cpu")
    assert np.array_equal(r[0], rgb[1]) and np.array_equal(d[0], depth[1])
    with pytest.raises(ValueError, match="c2w"):
        render_frames(scene, c2w=np.eye(3), device="cpu")


def test_holes_add_missing_depth_deterministically(tmp_path):
    from lsw.io.images import read_depth

    plain = generate_sequence(tmp_path / "plain", size="tiny", seed=5, device="cpu")
    a = generate_sequence(tmp_path / "a", size="tiny", seed=5, device="cpu", holes=True)
    b = generate_sequence(tmp_path / "b", size="tiny", seed=5, device="cpu", holes=True)
    ha, hb, hp = _hashes(a), _hashes(b), _hashes(plain)
    assert ha == hb                                              # same seed, same bytes
    assert all(ha[k] == hp[k] for k in ha if k.startswith("rgb/"))   # colour untouched
    invalid_plain, invalid_holes = [], []
    for i in range(10):
        dp = read_depth(plain / "depth" / f"{i:06d}.png", 5000.0)
        dh = read_depth(a / "depth" / f"{i:06d}.png", 5000.0)
        kept = dh > 0
        assert np.array_equal(dh[kept], dp[kept])                # holes only remove depth
        invalid_plain.append((dp == 0).mean())
        invalid_holes.append((dh == 0).mean())
    assert np.mean(invalid_holes) > np.mean(invalid_plain) + 0.01
    assert np.mean(invalid_holes) < 0.5                          # still mostly valid
    import yaml
    meta = yaml.safe_load((a / "scene.yaml").read_text())
    assert "depth_holes" in meta and "depth_holes" not in yaml.safe_load((plain / "scene.yaml").read_text())


def test_hole_mask_components():
    from lsw.io.synthetic import _hole_blobs, ir_shadow_mask, kinect_hole_mask

    # a 1 m foreground box on a 2 m wall: the projector at +x shadows a band left of the box,
    # fx·b·(1/1 - 1/2) = 525·0.075·0.5 ≈ 19.7 px wide, nothing on its right
    depth = np.full((40, 200), 2.0, np.float32)
    depth[10:30, 100:140] = 1.0
    sh = ir_shadow_mask(depth, 525.0)
    row = sh[20]
    assert row[81:100].all() and not row[:79].any() and not row[100:].any()
    assert not sh[:10].any() and not sh[30:].any()
    # blobs: deterministic for (seed, frame), temporally coherent (neighbouring frames overlap)
    b0, b1 = _hole_blobs(120, 160, 3, 50), _hole_blobs(120, 160, 3, 51)
    assert np.array_equal(b0, _hole_blobs(120, 160, 3, 50)) and b0.any()
    assert (b0 & b1).sum() > 0.5 * min(b0.sum(), b1.sum())
    # range and darkness
    rgb = np.full((40, 200, 3), 0.5, np.float32)
    cos = np.full((40, 200), 0.8, np.float32)
    far = np.full((40, 200), 4.0, np.float32)
    assert kinect_hole_mask(rgb, far, cos, 525.0, 0, 0).all()
    near = np.full((40, 200), 1.0, np.float32)
    assert kinect_hole_mask(rgb * 0.1, near, cos, 525.0, 0, 0).all()
    m = kinect_hole_mask(rgb, near, cos, 525.0, 0, 0)
    assert m.mean() < 0.2 and np.array_equal(m, kinect_hole_mask(rgb, near, cos, 525.0, 0, 0))


def test_frames_override_cuts_or_continues_the_path(tmp_path):
    from lsw.io.synthetic_scene import make_trajectory

    small = make_trajectory("small")
    long = make_trajectory("small", frames=500)
    assert len(long) == 500 and np.array_equal(long[:60], small)
    pos = long[:, :3, 3]
    scene = make_scene("small", 0, frames=500)
    assert scene.num_frames == 500 and len(scene.timestamps) == 500
    assert distance_to_boxes(pos, scene.boxes).min() > 0.5
    assert np.linalg.norm(np.diff(pos, axis=0), axis=1).max() < 0.05
    with pytest.raises(ValueError, match="frames"):
        make_trajectory("small", frames=0)
    out = generate_sequence(tmp_path / "short", size="tiny", seed=0, device="cpu", frames=3)
    assert sorted(p.name for p in (out / "rgb").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    from lsw.io.datasets import open_dataset
    assert len(open_dataset(out)) == 3


def test_cli_holes_and_frames(tmp_path, capsys):
    from lsw.cli import main

    out = tmp_path / "cli_holes"
    assert main(["synth", str(out), "--size", "tiny", "--frames", "12", "--holes", "--device", "cpu"]) == 0
    assert (out / "depth" / "000011.png").is_file()
    printed = capsys.readouterr().out
    assert "12 frames" in printed and "with holes" in printed
