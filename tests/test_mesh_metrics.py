"""Mesh metrics (lsw.eval.mesh_metrics), mesh ray casting and the block-sparse TSDF on analytic scenes with
known answers."""
from __future__ import annotations

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")

from lsw.eval import mesh_metrics as MM  # noqa: E402
from lsw.kernels.mesh_raycast import MeshRaycaster  # noqa: E402
from lsw.kernels.tsdf import TSDFVolume  # noqa: E402
from lsw.kernels.tsdf_sparse import SparseTSDFVolume  # noqa: E402


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    b = trimesh.creation.box(extents=hi - lo)
    b.apply_translation((lo + hi) / 2)
    return b


def _box_depth(lo, hi, c2w, f, w, h):
    """Analytic z-depth from inside an axis-aligned box (NumPy, independent of the ray caster)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cx, cy = w / 2.0 - 0.5, h / 2.0 - 0.5
    d_cam = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    d = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (np.asarray(hi) - o) / d, (np.asarray(lo) - o) / d)
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf).min(-1)
    return t  # d_cam has z = 1, so the ray parameter is the z-depth


def test_vertex_f1_known_fractions():
    g = np.stack(np.meshgrid(np.arange(50) * 0.02, np.arange(40) * 0.02, indexing="ij"), -1).reshape(-1, 2)
    G = np.concatenate([g, np.zeros((len(g), 1))], 1)
    first = G[:, 0] < 0.49
    R = G + np.where(first, 0.005, 0.03)[:, None] * np.array([0, 0, 1.0])
    r = MM.vertex_f1(R, G, threshold=0.01)
    assert r["precision"] == pytest.approx(first.mean())
    assert r["recall"] == pytest.approx(first.mean())
    assert r["f1"] == pytest.approx(first.mean())
    assert MM.vertex_f1(G, G)["f1"] == 1.0
    with pytest.raises(ValueError, match="empty"):
        MM.vertex_f1(np.zeros((0, 3)), G)


def test_accuracy_completion_on_offset_spheres():
    gt = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    near = trimesh.creation.icosphere(subdivisions=4, radius=1.02)
    far = trimesh.creation.icosphere(subdivisions=4, radius=1.07)
    kw = dict(clean=False, align=False, n_points=20000, n_views=0)
    a = MM.evaluate_mesh(near, gt, **kw)
    assert 0.019 < a["accuracy"] < 0.027 and 0.019 < a["completion"] < 0.027
    assert a["completion_ratio"] == 1.0
    assert a["f1"] == 0.0                      # every vertex 2 cm from the other mesh's vertices
    b = MM.evaluate_mesh(far, gt, **kw)
    assert b["completion_ratio"] == 0.0 and b["accuracy"] > 0.069
    c = MM.evaluate_mesh(gt, gt, **kw)
    assert c["f1"] == 1.0 and c["accuracy"] < 0.015          # only the sample spacing (~1.2 cm here)
    assert a["accuracy"] > c["accuracy"] + 0.005


def test_icp_alignment_recovers_a_small_rigid_offset():
    gt = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    gt.vertices[:, 2] *= 0.6                   # an ellipsoid, so that the rotation about z is observable
    gt.vertices[:, 0] *= 1.4
    a = np.deg2rad(2.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [0.02, -0.01, 0.015]
    rec = gt.copy()
    rec.apply_transform(T)
    est = MM.icp_point_to_point(rec.vertices, gt.vertices)
    np.testing.assert_allclose(est @ T, np.eye(4), atol=2e-3)
    kw = dict(clean=False, n_points=5000, n_views=0)
    assert MM.evaluate_mesh(rec, gt, align=True, **kw)["f1"] > 0.99
    assert MM.evaluate_mesh(rec, gt, align=False, **kw)["f1"] < 0.5


def test_clean_mesh_drops_small_components():
    big = trimesh.creation.icosphere(subdivisions=3)            # 642 vertices
    small = trimesh.creation.icosphere(subdivisions=1)          # 42 vertices
    small.apply_translation((5, 0, 0))
    out = MM.clean_mesh(trimesh.util.concatenate([big, small]))
    assert len(out.vertices) == 642 and out.vertices[:, 0].max() < 1.5
    assert len(MM.clean_mesh(small).faces) == 0


def test_raycaster_matches_analytic_box_depth():
    lo, hi = (-1.5, -1.25, -1.5), (1.5, 1.25, 1.5)
    rc = MeshRaycaster(_box(lo, hi).vertices, _box(lo, hi).faces)
    views = MM.sample_novel_views(_box(lo, hi), n_views=3, seed=1)
    d = rc.render_depth(views, 30.0, 30.0, 23.5, 23.5, 48, 48)
    for T, di in zip(views, d):
        np.testing.assert_allclose(di, _box_depth(lo, hi, T, 30.0, 48, 48), atol=2e-4)
    outside = np.eye(4)
    outside[:3, 3] = (0, 0, -10.0)
    outside[:3, :3] = np.diag([1.0, -1.0, -1.0])           # looking away from the box
    assert not rc.render_depth(outside, 30.0, 30.0, 23.5, 23.5, 48, 48).any()


def test_novel_views_follow_the_protocol():
    room = _box((0, 0, 0), (6.0, 4.0, 3.0))
    views = MM.sample_novel_views(room, n_views=200, seed=3)
    assert views.shape == (200, 4, 4)
    np.testing.assert_allclose(views[:, :3, :3].transpose(0, 2, 1) @ views[:, :3, :3], np.tile(np.eye(3), (200, 1, 1)),
                               atol=1e-9)
    # centres: uniform in the oriented box scaled (0.3, 0.7, 0.7) along its axes, raised 0.4 m in z
    off = np.abs(views[:, :3, 3] - np.array([3.0, 2.0, 1.9])) / np.array([6.0, 4.0, 3.0])
    assert np.all(off <= 0.35 + 1e-9)
    assert np.sort(off.max(axis=0))[0] <= 0.15 + 1e-9 and np.sort(off.max(axis=0))[1] > 0.3
    fwd = views[:, :3, 2]
    assert abs(fwd.mean(axis=0)).max() < 0.15                  # random viewing directions
    np.testing.assert_array_equal(views, MM.sample_novel_views(room, n_views=200, seed=3))
    unseen = np.array([[3.0, 3.9, 1.5]])                      # a point near the +y wall
    vs = MM.sample_novel_views(room, n_views=20, seed=3, unseen_points=unseen)
    assert not any(MM._projects_into(unseen, T, 300.0, 300.0, 249.5, 249.5, 500, 500) for T in vs)


@pytest.mark.parametrize("mask", ["rec", "all"])
def test_depth_l1_matches_analytic_value(mask):
    lo, hi = np.array((-1.5, -1.25, -1.5)), np.array((1.5, 1.25, 1.5))
    lo_rec = lo + np.array([0, 0, 0.05])                   # the reconstruction's floor 5 cm too high
    gt, rec = _box(lo, hi), _box(lo_rec, hi)
    kw = dict(n_views=12, seed=5, width=40, height=30, focal=25.0)
    r = MM.depth_l1_novel_views(rec, gt, depth_mask=mask, **kw)
    views = MM.sample_novel_views(gt, n_views=12, seed=5, width=40, height=30, focal=25.0)
    want = np.mean([np.mean(np.abs(_box_depth(lo, hi, T, 25.0, 40, 30) - _box_depth(lo_rec, hi, T, 25.0, 40, 30)))
                    for T in views])
    assert r["n_views"] == 12
    assert r["depth_l1"] == pytest.approx(want, abs=2e-4)
    assert r["depth_l1"] > 0.002
    assert MM.depth_l1_novel_views(gt, gt, **kw)["depth_l1"] < 1e-4


ROOM = ((-1.6, -1.3, -1.05), (1.6, 1.3, 1.15))
INNER = ((0.3, -0.6, -1.05), (0.8, -0.1, -0.55))


def _room_frames(w=80, h=60, f=60.0, n=8):
    scene = trimesh.util.concatenate([_box(*ROOM), _box(*INNER)])
    rc = MeshRaycaster(scene.vertices, scene.faces)
    poses = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        z = np.array([np.cos(a), np.sin(a), -0.35])
        poses.append(MM.view_matrix(z, (0, 0, -1.0), (0.1 * np.cos(a), 0.1 * np.sin(a), 0.1)))
    depth = rc.render_depth(np.stack(poses), f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    return scene, poses, depth, (f, f, (w - 1) / 2, (h - 1) / 2)


def _dist_to_box_surface(p, lo, hi):
    lo, hi = np.asarray(lo), np.asarray(hi)
    inside = np.all((p >= lo) & (p <= hi), axis=1)
    d_in = np.minimum(p - lo, hi - p).min(axis=1)
    d_out = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)
    return np.where(inside, d_in, d_out)


def _dist_to_scene(p):
    return np.minimum(_dist_to_box_surface(p, *ROOM), _dist_to_box_surface(p, *INNER))


def test_sparse_tsdf_matches_dense_and_the_surface():
    from scipy.spatial import cKDTree

    scene, poses, depth, K = _room_frames()
    vox, tr = 0.04, 0.12
    dense = TSDFVolume((-1.7, -1.4, -1.15), (1.7, 1.4, 1.25), vox, tr)
    sparse = SparseTSDFVolume(vox, tr, origin=(-1.7, -1.4, -1.15))
    seams = SparseTSDFVolume(vox, tr, origin=(-1.7, -1.4, -1.15), block_size=4, chunk_blocks=2,
                             with_color=False, segment_blocks=64)   # blocks spread over many segments
    for T, d in zip(poses, depth):
        for vol in (dense, sparse, seams):
            vol.integrate(d, None, *K, T)
    vd, fd, _ = dense.extract_mesh()
    assert len(vd) > 1000
    for vol in (sparse, seams):
        v, f, _ = vol.extract_mesh()
        assert len(np.unique(np.round(v / 1e-6).astype(np.int64), axis=0)) == len(v)   # chunk seams welded
        assert f.min() >= 0 and f.max() < len(v)
        d_sd = cKDTree(vd).query(v)[0]
        d_ds = cKDTree(v).query(vd)[0]
        # the same surface as the dense grid, but for skirts at depth discontinuities (free space unallocated)
        assert np.mean(d_ds < 1e-4) > 0.98 and np.mean(d_sd < 1e-4) > 0.98
        assert np.percentile(_dist_to_scene(v), 99) < 0.5 * vox
    assert seams.num_blocks * 4 ** 3 < 0.5 * np.prod(dense.shape)      # only the band around surfaces
    assert seams.node_bytes == 8 and len(seams._segs) > 3
    assert seams.used_nbytes <= seams.nbytes <= seams.used_nbytes + 64 * (4 ** 3 * 8 + 12)


def test_tsdf_mesh_and_evaluate_on_the_fused_room():
    scene, poses, depth, K = _room_frames()
    v, f, c, info = MM.tsdf_mesh(((d, None, T) for d, T in zip(depth, poses)), *K, voxel_size=0.04)
    assert info["frames"] == len(poses) and info["num_blocks"] > 0 and info["peak_nbytes"] >= info["nbytes"]
    gv, gf = trimesh.remesh.subdivide_to_size(scene.vertices, scene.faces, max_edge=0.04)
    gt = trimesh.Trimesh(gv, gf, process=False)
    r = MM.evaluate_mesh((v, f), gt, f1_threshold=0.05, n_points=10000, n_views=2, seed=2)
    np.testing.assert_allclose(np.array(r["icp"]), np.eye(4), atol=0.01)
    assert r["precision"] > 0.95 and 0.05 < r["recall"] < 0.9          # unseen walls lower the recall
    assert r["accuracy"] < 0.045 and r["completion"] > r["accuracy"]
    assert r["depth_l1"] < 0.02 and r["depth_l1_views"] == 2
    shifted = MM.evaluate_mesh((v + np.array([0.0, 0.0, 0.1]), f), gt, align=False, f1_threshold=0.05,
                               n_points=5000, n_views=2, seed=2)
    assert shifted["precision"] < r["precision"] - 0.05 and shifted["depth_l1"] > 2 * r["depth_l1"] + 0.002
    with pytest.raises(ValueError, match="no triangles|holds no"):
        MM.evaluate_mesh((np.zeros((0, 3)), np.zeros((0, 3), np.int64)), scene)
