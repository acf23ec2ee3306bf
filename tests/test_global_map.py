"""Global map: merging corrected submaps, TSDF mesh of rendered depth (refinement: test_refine.py)."""
from __future__ import annotations

import numpy as np
import pytest

from lsw.geometry import make_pose, quat_to_rotmat, so3_exp
from lsw.io.types import Intrinsics
from lsw.eval.global_map import extract_mesh, merge_submaps, write_global_map
from lsw.slam.submap import Submap

INTR = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)


def _toy(n, rng, offset=0.0):
    q = rng.normal(size=(n, 4)).astype(np.float32)
    return {"means": (rng.uniform(-1, 1, (n, 3)) + offset).astype(np.float32),
            "log_scales": np.full((n, 3), np.log(0.01), np.float32), "quats": q,
            "opacity_logits": rng.normal(size=n).astype(np.float32),
            "colors": rng.uniform(0, 1, (n, 3)).astype(np.float32)}


def _plane(z=2.0, half=1.6, step=0.025, color=None):
    """Gaussians tiling the plane z = const (world) in x, y ∈ [−half, half]."""
    xs = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(xs, xs)
    n = X.size
    means = np.stack([X.ravel(), Y.ravel(), np.full(n, z)], 1).astype(np.float32)
    if color is None:
        color = np.stack([0.5 + 0.4 * np.sin(3 * X.ravel()), 0.5 + 0.4 * np.cos(2 * Y.ravel()),
                          np.full(n, 0.5)], 1)
    return {"means": means, "log_scales": np.full((n, 3), np.log(step * 0.8), np.float32),
            "quats": np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
            "opacity_logits": np.full(n, 4.0, np.float32), "colors": np.asarray(color, np.float32)}


def test_merge_applies_corrections_and_dedups(rng):
    a, b = _toy(50, rng), _toy(30, rng, offset=5.0)
    T = make_pose(so3_exp([0.1, -0.4, 0.3]), [1.0, 2.0, -0.5])
    sm_a = Submap(id=0, gaussians=a)
    sm_b = Submap(id=1, gaussians=b, T_correction=T)
    g, owner = merge_submaps([sm_a, sm_b], return_owner=True)
    assert set(g) == {"means", "log_scales", "quats", "opacity_logits", "colors"}
    assert len(g["means"]) == 80 and owner.tolist() == [0] * 50 + [1] * 30
    np.testing.assert_allclose(g["means"][:50], a["means"], atol=1e-6)
    np.testing.assert_allclose(g["means"][50:], b["means"] @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    # rotations compose on the left: R(q') = R_T R(q)
    for k in (0, 7, 29):
        np.testing.assert_allclose(quat_to_rotmat(g["quats"][50 + k] / np.linalg.norm(g["quats"][50 + k])),
                                   T[:3, :3] @ quat_to_rotmat(b["quats"][k] / np.linalg.norm(b["quats"][k])),
                                   atol=1e-5)
    np.testing.assert_array_equal(g["colors"][50:], b["colors"])
    np.testing.assert_array_equal(g["opacity_logits"][50:], b["opacity_logits"])
    # de-duplication: a copy of submap a (shifted by 1 mm) is dropped entirely, new points survive
    c = {k: v.copy() for k, v in a.items()}
    c["means"] = c["means"] + 0.001
    extra = _toy(10, rng, offset=20.0)
    c = {k: np.concatenate([c[k], extra[k]]) for k in c}
    d = merge_submaps([sm_a, Submap(id=2, gaussians=c)], dedup_radius=0.01)
    assert len(d["means"]) == 60
    np.testing.assert_allclose(d["means"][50:], extra["means"], atol=1e-6)
    assert len(merge_submaps([sm_a, Submap(id=2, gaussians=c)])["means"]) == 110
    with pytest.raises(ValueError, match="dedup_radius"):
        merge_submaps([sm_a], dedup_radius=-1)


def test_write_global_map_roundtrip(tmp_path, rng):
    from lsw.io.ply import read_gaussians_ply
    g = merge_submaps([Submap(id=0, gaussians=_toy(20, rng))])
    write_global_map(tmp_path / "global.ply", g)
    back = read_gaussians_ply(tmp_path / "global.ply")
    np.testing.assert_array_equal(back["means"], g["means"])


def test_extract_mesh_of_a_plane(device):
    # the submap's Gaussians live in a local frame; T_correction moves them (and the keyframes) to
    # the world, where the plane is z = 2 m
    T = make_pose(so3_exp([0.0, 0.3, 0.0]), [0.2, -0.1, 0.3])
    Tinv = np.linalg.inv(T)
    g_world = _plane(z=2.0)
    sm = Submap(id=0, gaussians=merge_submaps([Submap(id=0, gaussians=g_world, T_correction=Tinv)]),
                T_correction=T)
    for c2w in (np.eye(4), make_pose(so3_exp([0.05, -0.1, 0.0]), [0.1, 0.05, 0.0])):
        sm.add_keyframe(len(sm.keyframe_ids), Tinv @ c2w, np.zeros((48, 64, 3), np.float32),
                        np.zeros((48, 64), np.float32))
    v, f, c = extract_mesh([sm], INTR, device=device, voxel_size=0.04, depth_max=5.0)
    assert len(f) > 50 and f.max() < len(v)
    assert np.all(np.abs(v[:, 2] - 2.0) < 0.03), np.abs(v[:, 2] - 2.0).max()
    # the mesh spans the visible part of the plane (≈ ±1.2 m × ±0.9 m at 2 m)
    assert np.ptp(v[:, 0]) > 1.5 and np.ptp(v[:, 1]) > 1.0
    assert c.shape == v.shape and 0.05 < c.mean() < 0.95


def test_extract_mesh_refuses_a_huge_grid():
    sm = Submap(id=0, gaussians=_plane(z=2.0, half=1.6, step=0.4))
    sm.add_keyframe(0, np.eye(4), np.zeros((48, 64, 3), np.float32), np.zeros((48, 64), np.float32))
    with pytest.raises(ValueError, match="larger voxel size"):
        extract_mesh([sm], INTR, voxel_size=0.001, max_nodes=10_000_000)
    with pytest.raises(ValueError, match="no Gaussians"):
        extract_mesh([Submap(id=0)], INTR)
