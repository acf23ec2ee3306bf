"""LoopCloser: map correction, pose-graph algebra, online/offline loop closure on a drifted toy chain."""
from __future__ import annotations

import copy
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import warp as wp

from lsw.config import LoopClosureConfig
from lsw.geometry import invert_pose, make_pose, quat_to_rotmat, rotation_angle_deg, se3_exp
from lsw.slam.loop.closer import LoopCloser, apply_correction
from lsw.slam.pgo.solver import optimize_pose_graph
from lsw.slam.submap import Submap


# ------------------------------------------------------------------------------ apply_correction

def _toy_gaussians(rng, n=50):
    q = rng.normal(size=(n, 4))
    return {"means": rng.uniform(-1, 1, (n, 3)).astype(np.float32) + np.float32([0, 0, 3]),
            "log_scales": np.log(rng.uniform(0.01, 0.1, (n, 3))).astype(np.float32),
            "quats": (q * rng.uniform(0.5, 2.0, (n, 1))).astype(np.float32),
            "opacity_logits": rng.normal(size=n).astype(np.float32),
            "colors": rng.uniform(0, 1, (n, 3)).astype(np.float32)}


def _camera_frame(sm, k=0):
    """Means and Gaussian rotations as seen from keyframe k (camera coordinates)."""
    g = sm.host_gaussians()
    T_cw = invert_pose(sm.keyframe_c2w[k])
    m = np.asarray(g["means"], np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    R = T_cw[:3, :3] @ quat_to_rotmat(g["quats"])
    return m, R


def test_apply_correction_keeps_camera_coordinates(rng):
    sm = Submap(id=0, gaussians=_toy_gaussians(rng))
    for k in range(2):
        sm.add_keyframe(k, se3_exp(rng.normal(0, 0.3, 6)), np.zeros((4, 4, 3), np.float32),
                        np.zeros((4, 4), np.float32))
    before = copy.deepcopy(sm.gaussians)
    m0, R0 = _camera_frame(sm, 1)
    T = se3_exp(np.array([0.3, -0.2, 0.1, 0.2, -0.4, 0.3]))
    apply_correction(sm, T)
    m1, R1 = _camera_frame(sm, 1)
    assert np.allclose(m0, m1, atol=1e-5) and np.allclose(R0, R1, atol=1e-5)
    g = sm.gaussians
    assert np.allclose(g["means"], before["means"] @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    assert np.allclose(np.linalg.norm(g["quats"], axis=1), np.linalg.norm(before["quats"], axis=1), rtol=1e-5)
    # covariance R Σ Rᵀ
    S = np.exp(before["log_scales"][0].astype(np.float64))
    Rq0 = quat_to_rotmat(before["quats"][0])
    Sig0 = Rq0 @ np.diag(S**2) @ Rq0.T
    Rq1 = quat_to_rotmat(g["quats"][0])
    assert np.allclose(Rq1 @ np.diag(S**2) @ Rq1.T, T[:3, :3] @ Sig0 @ T[:3, :3].T, atol=1e-6)
    for key in ("log_scales", "opacity_logits", "colors"):
        assert np.array_equal(g[key], before[key])
    assert np.allclose(sm.first_c2w, sm.keyframe_c2w[0])
    with pytest.raises(ValueError, match="not a rigid"):
        apply_correction(sm, np.diag([2.0, 1, 1, 1]))


def test_apply_correction_on_device_arrays(rng, device):
    host = _toy_gaussians(rng, 20)
    dev = SimpleNamespace(means=wp.array(host["means"], dtype=wp.vec3, device=device),
                          quats=wp.array(host["quats"], dtype=wp.vec4, device=device))
    sm = Submap(id=1, gaussians=dev)
    T = se3_exp(np.array([0.1, 0.2, 0.3, -0.1, 0.2, 0.05]))
    apply_correction(sm, T)
    ref = Submap(id=2, gaussians=copy.deepcopy(host))
    apply_correction(ref, T)
    assert np.allclose(dev.means.numpy(), ref.gaussians["means"], atol=1e-5)
    assert np.allclose(dev.quats.numpy(), ref.gaussians["quats"], atol=1e-5)


# ------------------------------------------------------------------------------ toy drifted chain

N_SEG = 8           # places around a circular room; submap N_SEG revisits place 0
WALL_R, CAM_R = 3.0, 2.0


def _place_views(seg: int, offsets, gain=1.0):
    r = np.random.default_rng(1000 + seg)
    pano = np.full((120, 480, 3), r.uniform(0.2, 0.8, 3), np.float32)
    for _ in range(60):
        c = tuple(float(x) for x in r.uniform(0, 1, 3))
        a = tuple(int(v) for v in r.integers(0, [480, 120]))
        if r.integers(2):
            cv2.circle(pano, a, int(r.integers(3, 20)), c, -1)
        else:
            cv2.rectangle(pano, a, tuple(int(v) for v in np.array(a) + r.integers(5, 40, 2)), c, -1)
    return [np.clip(pano[:, o:o + 160] * gain, 0, 1).astype(np.float32) for o in offsets]


def _wall_points(seg: int, rng, n=1500, half_width_deg=32.0):
    """GT points (n,3) on the room's wall around place seg, with stable ids (for the stub registration)."""
    ids = []
    centre = 360.0 / N_SEG * (seg % N_SEG)
    ang = np.radians(centre + rng.uniform(-half_width_deg, half_width_deg, n))
    z = rng.uniform(0.0, 1.0, n)
    return np.stack([WALL_R * np.cos(ang), WALL_R * np.sin(ang), z], axis=1), ids


def _cam_pose(angle_deg):
    """Camera on the inner circle looking outward (OpenCV axes: z forward, y down)."""
    a = np.radians(angle_deg)
    pos = np.array([CAM_R * np.cos(a), CAM_R * np.sin(a), 0.5])
    z = np.array([np.cos(a), np.sin(a), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    return make_pose(np.stack([x, y, z], axis=1), pos)


def make_chain(n_revisit_segments=(0,), step=None, seed=0):
    """Submaps 0..N_SEG-1 around the room, then revisits of the given places; submap i is stored in a
    local frame drifted by D_i = δ^i. Returns (submaps, gt c2w per submap, D per submap)."""
    rng = np.random.default_rng(seed)
    delta = se3_exp(np.array([0.004, 0.003, 0.002, 0.0, 0.0, np.radians(0.25)])) if step is None else step
    # a fixed bank of wall points: each place samples its own ids, revisits reuse the same points
    bank, bank_seg = [], []
    for seg in range(N_SEG):
        p, _ = _wall_points(seg, rng)
        bank.append(p)
        bank_seg.append(np.full(len(p), seg))
    bank = np.concatenate(bank)
    bank_seg = np.concatenate(bank_seg)
    centre_deg = np.degrees(np.arctan2(bank[:, 1], bank[:, 0])) % 360
    segs = list(range(N_SEG)) + list(n_revisit_segments)
    subs, gts, Ds = [], [], []
    D = np.eye(4)
    for i, seg in enumerate(segs):
        if i > 0:
            D = D @ delta
        c = 360.0 / N_SEG * seg
        dang = (centre_deg - c + 180) % 360 - 180
        ids = np.flatnonzero(np.abs(dang) < 32.0)
        g = {"means": (bank[ids] @ D[:3, :3].T + D[:3, 3]).astype(np.float32),
             "log_scales": np.full((len(ids), 3), np.log(0.02), np.float32),
             "quats": np.tile(np.float32([1, 0, 0, 0]), (len(ids), 1)),
             "opacity_logits": np.zeros(len(ids), np.float32),
             "colors": np.full((len(ids), 3), 0.5, np.float32)}
        sm = Submap(id=i, gaussians=g)
        sm.gt_ids = ids
        offsets = (0, 40, 80) if i < N_SEG else (20, 60, 100)
        views = _place_views(seg, offsets, gain=1.0 if i < N_SEG else 0.85)
        gt_c2w = [_cam_pose(c + a) for a in (-8.0, 0.0, 8.0)]
        for k, (im, T) in enumerate(zip(views, gt_c2w)):
            sm.add_keyframe(10 * i + k, D @ T, im, np.full((120, 160), 1.0, np.float32))
        subs.append(sm)
        gts.append(gt_c2w)
        Ds.append(D.copy())
    return subs, gts, Ds


def kabsch_register(calls):
    """Stub registration: Kabsch on the Gaussians shared by P and Q (same GT point ids)."""
    from lsw.slam.loop.registration.register import information_matrix

    def register(P, Q, intrinsics, config):
        calls.append((P.id, Q.id))
        common, ia, ib = np.intersect1d(P.gt_ids, Q.gt_ids, return_indices=True)
        if len(common) < 10:
            return SimpleNamespace(T_PQ=np.full((4, 4), np.nan), information=np.full((6, 6), np.nan),
                                   residual=np.inf, success=False, message="no overlap")
        a = P.gaussians["means"][ia].astype(np.float64)
        b = Q.gaussians["means"][ib].astype(np.float64)
        ca, cb = a.mean(0), b.mean(0)
        U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
        Dg = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ Dg @ U.T
        T = make_pose(R, cb - R @ ca)
        info, _ = information_matrix(P.gaussians["means"], Q.gaussians["means"], T, 0.05, frame="P")
        return SimpleNamespace(T_PQ=T, information=info, residual=0.01, success=True, message="")
    return register


def keyframe_errors(subs, gts):
    """Translation errors [m] of every keyframe's corrected world pose vs GT (node 0 is the gauge)."""
    err = []
    for sm, gt in zip(subs, gts):
        for c2w, g in zip(sm.world_keyframe_c2w(), gt):
            err.append(np.linalg.norm(c2w[:3, 3] - g[:3, 3]))
    return np.asarray(err)


def _config(**kw):
    base = dict(min_interval=2, overlap_tau=0.2, overlap_min=0.2, pgo_robust=True,
                orb_features=300, vocab_iterations=4)          # a cheaper vocabulary for the tests
    base.update(kw)
    return LoopClosureConfig(**base)


def test_loop_closer_corrects_drift_online():
    pgo = optimize_pose_graph
    subs, gts, Ds = make_chain()
    calls = []
    lc = LoopCloser(_config(), intrinsics=None, register_fn=kabsch_register(calls), pgo_fn=pgo)
    before = keyframe_errors(subs, gts)
    reports = [lc.on_submap_finished(s) for s in subs]
    after = keyframe_errors(subs, gts)
    assert before.max() > 0.05                      # the drift is real (~8 cm at the revisit)
    assert sum(r.pgo_ran for r in reports) == 1 and reports[-1].pgo_ran
    last = reports[-1]
    matched = {c.match for c in last.candidates if c.registered}
    assert 0 in matched                             # the true loop 8 → 0 was found and registered
    assert all((p == N_SEG) for p, _ in calls)      # no registration before the revisit
    assert all(c.overlap <= 0.2 for c in last.candidates if not c.accepted)
    assert last.num_loop_edges_kept == last.num_loop_edges >= 1
    # the node corrections: submap 0 fixed, every T_correction updated and returned
    assert np.allclose(subs[0].T_correction, np.eye(4))
    assert set(last.corrections) == {s.id for s in subs}
    for s in subs:
        assert np.allclose(last.corrections[s.id], s.T_correction)
    assert np.allclose(last.newest_correction, subs[-1].T_correction)
    # drift corrected: the revisit lands on the place it revisits (~10 cm → < 1 mm); along the chain the
    # loop error is spread over the identity odometry edges by their correspondence information (the
    # least-squares optimum of the paper's graph, not the true piecewise drift: RMS 5.8 → 2.4 cm)
    assert after[-3:].max() < 0.05 * before[-3:].max()
    assert np.sqrt(np.mean(after**2)) < 0.5 * np.sqrt(np.mean(before**2))
    assert after.max() < 0.5 * before.max()


def test_loop_edge_algebra():
    """Edge(i=Q, j=P, T_PQ): with the true corrections C = D⁻¹ the edge is exactly consistent."""
    subs, gts, Ds = make_chain()
    P, Q = subs[N_SEG], subs[0]
    T = kabsch_register([])(P, Q, None, None).T_PQ
    C_P, C_Q = invert_pose(Ds[N_SEG]), invert_pose(Ds[0])
    assert np.allclose(invert_pose(C_Q) @ C_P, T, atol=1e-6)
    # x_Q = T_PQ x_P on the shared points
    common, ia, ib = np.intersect1d(P.gt_ids, Q.gt_ids, return_indices=True)
    xP = P.gaussians["means"][ia].astype(np.float64)
    assert np.allclose(xP @ T[:3, :3].T + T[:3, 3], Q.gaussians["means"][ib], atol=1e-5)
    lc = LoopCloser(_config(), register_fn=kabsch_register([]))
    for s in subs:
        lc._add_submap(s)
    lc._register_candidates(lc.detect(N_SEG))
    g = lc.build_graph()
    loop = [e for e in g.edges if e.is_loop]
    assert loop and all(e.j == N_SEG and e.i < N_SEG for e in loop)
    assert all(not e.is_loop and e.j == e.i + 1 and np.allclose(e.T_ij, np.eye(4))
               for e in g.edges[: len(subs) - 1])
    assert g.node_ids == list(range(len(subs)))


def test_online_two_pgos_compose_and_match_offline():
    pgo = optimize_pose_graph
    subs_on, gts, Ds = make_chain(n_revisit_segments=(0, 1, 2))
    before = keyframe_errors(subs_on, gts)
    lc = LoopCloser(_config(), register_fn=kabsch_register([]), pgo_fn=pgo)
    reports = [lc.on_submap_finished(s) for s in subs_on]
    assert sum(r.pgo_ran for r in reports) >= 2              # corrections applied more than once
    subs_off, _, _ = make_chain(n_revisit_segments=(0, 1, 2))
    lc_off = LoopCloser(_config(online=False), register_fn=kabsch_register([]), pgo_fn=pgo)
    assert not any(lc_off.on_submap_finished(s).pgo_ran for s in subs_off)
    rep = lc_off.finalize()
    assert rep.pgo_ran and rep.num_loop_edges == lc.reports[-1].num_loop_edges
    # same edges → same optimum, whether reached in steps (online, warm-started) or at once (offline)
    for a, b in zip(subs_on, subs_off):
        E = invert_pose(b.T_correction) @ a.T_correction
        assert np.linalg.norm(E[:3, 3]) < 1e-3 and rotation_angle_deg(E[:3, :3]) < 0.01
    err = keyframe_errors(subs_on, gts)
    assert err.max() < 0.5 * before.max() and np.sqrt(np.mean(err**2)) < 0.5 * np.sqrt(np.mean(before**2))
    # incremental corrections compose: C_new = increment · C_old
    r = [r for r in reports if r.pgo_ran][-1]
    assert set(r.increments) == set(r.corrections)


def test_false_visual_candidate_rejected_by_overlap():
    """Submap 8 looks like place 0 but lies at place 4: visual candidate, no geometric overlap."""
    subs, gts, Ds = make_chain(n_revisit_segments=(4,))
    subs[-1].keyframe_rgb = _place_views(0, (20, 60, 100), gain=0.85)
    calls = []
    lc = LoopCloser(_config(), register_fn=kabsch_register(calls), pgo_fn=lambda g, **kw: 1 / 0)
    reports = [lc.on_submap_finished(s) for s in subs]
    cands = reports[-1].candidates
    c0 = [c for c in cands if c.match == 0]
    assert c0 and not c0[0].accepted and c0[0].overlap < 0.05 and "overlap" in c0[0].message
    assert (N_SEG, 0) not in calls
    # the geometrically overlapping true place (4) is not visually similar and never gets registered
    assert (N_SEG, 4) not in calls


def test_disabled_and_config_plumbing():
    from lsw.config import Config

    cfg = Config()
    assert isinstance(cfg.loop.closure, LoopClosureConfig)
    cfg.loop.enabled = False
    subs, _, _ = make_chain()
    lc = LoopCloser(cfg, None, "cpu", register_fn=kabsch_register([]))
    assert not any(lc.on_submap_finished(s).candidates for s in subs)
    assert all(np.allclose(s.T_correction, np.eye(4)) for s in subs)
    p = LoopClosureConfig.preset("scannetpp")
    assert (p.self_similarity_percentile, p.min_interval, p.overlap_tau, p.overlap_min) == (33.0, 1, 0.2, 0.2)
    assert LoopClosureConfig.preset("replica").overlap_tau == 0.1
    with pytest.raises(ValueError, match="unknown dataset kind"):
        LoopClosureConfig.preset("kitti")
    with pytest.raises(ValueError, match="cross_statistic"):
        LoopCloser(LoopClosureConfig(cross_statistic="mean"))
    with pytest.raises(ValueError, match="already added"):
        lc.on_submap_finished(subs[0])


def test_wrong_registration_is_rejected_by_robust_pgo():
    """A visually similar, wrongly registered pair (no true overlap) must not bend the map."""
    pgo = optimize_pose_graph
    subs, gts, Ds = make_chain(n_revisit_segments=(4,))
    subs[-1].keyframe_rgb = _place_views(0, (20, 60, 100), gain=0.85)
    before = [np.array(s.T_correction) for s in subs]
    good = kabsch_register([])

    def register(P, Q, intrinsics, config):
        res = good(P, Q, intrinsics, config)
        if not res.success:          # a wrong registration: 0.5 m / 10° off, with confident information
            res = SimpleNamespace(T_PQ=se3_exp(np.array([0.5, 0.0, 0.0, 0.0, 0.0, np.radians(10.0)])),
                                  information=good(P, P, None, None).information, residual=0.01,
                                  success=True, message="")
        return res

    lc = LoopCloser(_config(overlap_min=-1.0), register_fn=register, pgo_fn=pgo)
    reports = [lc.on_submap_finished(s) for s in subs]
    assert any(c.match == 0 and c.registered for c in reports[-1].candidates)
    assert reports[-1].pgo_ran
    assert not [e for e in lc.loop_edges if e.Q == 0][0].kept
    for s, T0 in zip(subs, before):
        E = invert_pose(T0) @ s.T_correction
        assert np.linalg.norm(E[:3, 3]) < 0.01 and rotation_angle_deg(E[:3, :3]) < 0.2
