"""3DGS registration: fusion of relative-pose estimates, information matrix, exposure kernel, and
end-to-end submap registration with the Warp renderer on a tiny textured scene (CPU)."""
from __future__ import annotations

import numpy as np
import pytest

from lsw.config import RegistrationConfig
from lsw.geometry import invert_pose, make_pose, rotation_angle_deg, se3_exp, so3_exp
from lsw.slam.loop.registration.register import fuse_estimates, information_matrix, select_keyframe_pairs

from helpers import tiny_capacity_at_begin


def _perturb(T, rng, rot_sigma, trans_sigma):
    xi = np.concatenate([rng.normal(0, trans_sigma, 3), rng.normal(0, rot_sigma, 3)])
    return se3_exp(xi) @ T


# ------------------------------------------------------------------------------ fuse_estimates
def test_fuse_estimates_exact_and_inverted(rng):
    T = make_pose(so3_exp([0.02, -0.04, 0.03]), [0.04, -0.01, 0.03])
    Ts = np.stack([T, T, invert_pose(T), invert_pose(T)])
    out = fuse_estimates(Ts, [0.1, 0.2, 0.3, 0.4], [1, "PQ", -1, "QP"])
    assert np.allclose(out, T, atol=1e-12)


def test_fuse_estimates_weights_downweight_bad_estimate(rng):
    T = make_pose(so3_exp([0.03, 0.01, -0.05]), [0.05, 0.02, -0.03])
    good = [_perturb(T, rng, 1e-3, 1e-3) for _ in range(3)]
    bad = _perturb(T, rng, 0.2, 0.3)            # ~10°, ~0.5 m off
    Ts = np.stack([good[0], invert_pose(good[1]), good[2], invert_pose(bad)])
    dirs = ["PQ", "QP", "PQ", "QP"]
    fused = fuse_estimates(Ts, [0.01, 0.012, 0.011, 10.0], dirs)
    assert rotation_angle_deg(fused[:3, :3].T @ T[:3, :3]) < 0.2
    assert np.linalg.norm(fused[:3, 3] - T[:3, 3]) < 0.005
    equal = fuse_estimates(Ts, [1.0, 1.0, 1.0, 1.0], dirs)      # the bad one now pulls it away
    assert np.linalg.norm(equal[:3, 3] - T[:3, 3]) > 0.02
    # a non-finite residual means weight 0
    assert np.allclose(fuse_estimates(Ts, [0.01, 0.012, 0.011, np.inf], dirs), fused, atol=1e-3)


def test_fuse_estimates_rotation_is_weighted_chordal_mean(rng):
    T = make_pose(so3_exp([0.3, -0.2, 0.1]), [0.0, 0.0, 0.0])
    Ts = np.stack([_perturb(T, rng, 0.05, 0.01) for _ in range(4)])
    eps = np.array([0.1, 0.3, 0.2, 0.5])
    R = fuse_estimates(Ts, eps, [1, 1, 1, 1])[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0

    def cost(Rc):
        return sum((1.0 / e) * np.sum((Rc - Ti[:3, :3]) ** 2) for e, Ti in zip(eps, Ts))

    c0 = cost(R)
    for _ in range(20):
        assert cost(so3_exp(rng.normal(0, 1e-3, 3)) @ R) >= c0 - 1e-12


def test_fuse_estimates_rejects_bad_input():
    with pytest.raises(ValueError):
        fuse_estimates(np.eye(4)[None], [np.nan], [1])
    with pytest.raises(ValueError):
        fuse_estimates(np.eye(4)[None], [0.1], ["XY"])
    with pytest.raises(ValueError):
        fuse_estimates(np.eye(4)[None], [0.1, 0.2], [1])


# ------------------------------------------------------------------------------ information_matrix
def _numeric_hessian(f, h=1e-4):
    H = np.zeros((6, 6))
    for a in range(6):
        for b in range(6):
            ea, eb = np.eye(6)[a] * h, np.eye(6)[b] * h
            H[a, b] = (f(ea + eb) - f(ea - eb) - f(-ea + eb) + f(-ea - eb)) / (4 * h * h)
    return H


@pytest.mark.parametrize("frame", ["P", "Q"])
def test_information_matrix_is_gauss_newton_hessian(rng, frame):
    T = make_pose(so3_exp([0.02, 0.01, -0.03]), [0.03, -0.02, 0.01])
    Q = rng.uniform(-1, 1, (200, 3)) + np.array([0.0, 0.0, 2.0])
    P = (Q - T[:3, 3]) @ T[:3, :3]               # P = T⁻¹ Q: exact correspondences
    info, n = information_matrix(P, Q, T, max_distance=1e-3, frame=frame)
    assert n == 200
    assert np.allclose(info, info.T) and np.linalg.eigvalsh(info).min() > 0
    if frame == "P":   # right perturbation of T_PQ: residual T·Exp(δ)·p − T·p (norm = Exp(δ)p − p)
        def f(d):
            return 0.5 * np.sum(((P @ se3_exp(d)[:3, :3].T + se3_exp(d)[:3, 3]) - P) ** 2)
    else:              # left perturbation in Q's frame: Exp(δ)·q − q
        def f(d):
            return 0.5 * np.sum(((Q @ se3_exp(d)[:3, :3].T + se3_exp(d)[:3, 3]) - Q) ** 2)
    assert np.allclose(_numeric_hessian(f), info, rtol=1e-4, atol=1e-3)


def test_information_matrix_null_space_and_distance(rng):
    c = np.array([0.3, -0.2, 1.5])
    d = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    line = c + rng.uniform(-1, 1, (50, 1)) * d
    info, n = information_matrix(line, line, np.eye(4), 1e-3)
    w, V = np.linalg.eigh(info)
    assert n == 50 and w[0] < 1e-9 * w[-1] and w[1] > 1e-6 * w[-1]          # rank 5
    null = np.concatenate([np.cross(c, d), d])    # rotation about the line: (c × d, d)
    assert np.linalg.norm(info @ null) < 1e-9 * np.linalg.norm(info)
    one = np.tile(c, (5, 1))                      # one point: any rotation about it, rank 3
    w = np.linalg.eigvalsh(information_matrix(one, one, np.eye(4), 1e-3)[0])
    assert np.sum(w < 1e-9 * w[-1]) == 3
    plane = np.c_[rng.uniform(-1, 1, (80, 2)), np.zeros(80)]    # point-to-point: a plane fixes all 6
    w = np.linalg.eigvalsh(information_matrix(plane, plane, np.eye(4), 1e-3)[0])
    assert w[0] > 1e-3 * w[-1]
    # correspondences beyond max_distance are dropped; subsampling scales the matrix
    far = plane + np.array([0.0, 0.0, 0.1])
    assert information_matrix(far, plane, np.eye(4), 0.05) == (pytest.approx(np.zeros((6, 6))), 0)
    full, nf = information_matrix(plane, plane, np.eye(4), 1e-3)
    sub, ns = information_matrix(plane, plane, np.eye(4), 1e-3, max_points=40)
    assert ns == 40 and sub[0, 0] == pytest.approx(full[0, 0])


# ------------------------------------------------------------------------------ pair selection
def test_select_keyframe_pairs_descriptors_and_poses(rng):
    dP = rng.normal(size=(4, 16))
    dQ = rng.normal(size=(5, 16))
    dQ[3] = dP[1] + 0.01 * rng.normal(size=16)
    dQ[0] = dP[2] + 0.05 * rng.normal(size=16)
    dQ[4] = dP[1] + 0.02 * rng.normal(size=16)    # second match of P[1]: reused only if needed
    poses = np.stack([np.eye(4)] * 5)
    pairs = select_keyframe_pairs(dP, dQ, poses[:4], poses, k=2)
    assert [(a, b) for a, b, _ in pairs] == [(1, 3), (2, 0)]
    posesP = np.stack([make_pose(np.eye(3), [x, 0, 0]) for x in (0.0, 1.0, 2.0)])
    posesQ = np.stack([make_pose(np.eye(3), [x, 0.05, 0]) for x in (2.0, 5.0, 0.1)])
    pairs = select_keyframe_pairs(None, None, posesP, posesQ, k=2)
    assert [(a, b) for a, b, _ in pairs] == [(2, 0), (0, 2)]
    assert len(select_keyframe_pairs(None, None, posesP[:1], posesQ[:1], k=2)) == 1


def test_registration_config_presets():
    c = RegistrationConfig.preset("synthetic", iterations=7)
    assert (c.lr_rotation, c.lr_translation, c.lr_exposure, c.iterations) == (0.003, 0.001, 0.01, 7)
    assert RegistrationConfig().top_k == 2
    with pytest.raises(ValueError):
        RegistrationConfig.preset("nope")


# ------------------------------------------------------------------------------ exposure kernel
def test_apply_exposure_forward_and_adjoint_match_finite_differences(rng, device):
    import warp as wp

    from lsw.kernels.exposure import apply_exposure

    H, W = 6, 9
    c = rng.random((H, W, 3)).astype(np.float32)
    p = (0.3 * rng.standard_normal(6)).astype(np.float32)
    tgt = rng.random((H, W, 3))
    wgt = rng.random((H, W, 3))

    def f(cc, pp):  # float64 reference: a weighted squared error of the exposed image
        return float(np.sum(wgt * (np.exp(pp[:3]) * cc + pp[3:] - tgt) ** 2))

    col = wp.array(c, dtype=wp.vec3, device=device, requires_grad=True)
    par = wp.array(p, dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = apply_exposure(col, par)
    o = out.numpy()
    assert np.allclose(o, np.exp(p[:3]) * c + p[3:], atol=1e-6)
    tape.backward(grads={out: wp.array((2 * wgt * (o - tgt)).astype(np.float32), dtype=wp.vec3,
                                       device=device)})
    h = 1e-3
    num_p = np.array([(f(c, p + h * e) - f(c, p - h * e)) / (2 * h) for e in np.eye(6)])
    assert np.allclose(par.grad.numpy(), num_p, rtol=1e-3, atol=1e-3)
    num_c = np.zeros((H, W, 3))
    for idx in np.ndindex(c.shape):
        e = np.zeros_like(c, dtype=np.float64)
        e[idx] = h
        num_c[idx] = (f(c + e, p) - f(c - e, p)) / (2 * h)
    assert np.allclose(col.grad.numpy(), num_c, rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError):
        apply_exposure(col, wp.zeros(5, dtype=float, device=device))


def test_alpha_weight_and_keep_best(device):
    import warp as wp

    from lsw.kernels.exposure import alpha_weight, keep_best

    alpha = wp.array(np.array([[0.5, 1.0], [0.2, 0.0]], np.float32), dtype=float, device=device)
    depth = wp.array(np.array([[1.0, 0.0], [2.0, 1.0]], np.float32), dtype=float, device=device)
    out = wp.zeros((2, 2), dtype=float, device=device)
    assert np.allclose(alpha_weight(alpha, depth, out, power=3.0).numpy(), [[0.125, 0.0], [0.008, 0.0]])
    assert np.allclose(alpha_weight(alpha, depth, out, power=0.0, min_alpha=0.3).numpy(),
                       [[1.0, 0.0], [0.0, 0.0]])
    best_loss = wp.array([np.inf], dtype=float, device=device)
    best_a, best_b = wp.zeros(6, dtype=float, device=device), wp.zeros(6, dtype=float, device=device)
    for value, tag in ((2.0, 1.0), (1.0, 2.0), (np.nan, 3.0), (1.5, 4.0)):
        loss = wp.array([value], dtype=float, device=device)
        a = wp.full(6, tag, dtype=float, device=device)
        keep_best(loss, a, a, best_loss, best_a, best_b)
    assert best_loss.numpy()[0] == 1.0 and np.all(best_a.numpy() == 2.0) and np.all(best_b.numpy() == 2.0)


# ------------------------------------------------------------------------------ end to end
# A room corner (back wall z = 2.5, floor y = 1, left wall x = -1.6; OpenCV axes, y down) with a smooth
# colour texture. Submaps are Gaussians on a grid over these planes; keyframes are exact ray casts.
_PLANES = [  # (normal axis, offset, (axis u, range), (axis v, range))
    (2, 2.5, (0, (-1.6, 1.6)), (1, (-1.2, 1.0))),
    (1, 1.0, (0, (-1.6, 1.6)), (2, (0.6, 2.5))),
    (0, -1.6, (2, (0.6, 2.5)), (1, (-1.2, 1.0))),
]
_FX, _W, _H = 44.0, 64, 48


def _texture(x):
    """Colour (…,3) in [0.1, 0.9] of world points x (…,3): low-frequency sinusoids."""
    r = (0.5 + 0.2 * np.sin(2.1 * x[..., 0] + 1.3 * x[..., 1] + 0.5)
         + 0.15 * np.sin(3.7 * x[..., 2] - 1.1 * x[..., 0]))
    g = 0.5 + 0.2 * np.sin(1.7 * x[..., 1] - 2.9 * x[..., 2] + 1.0) + 0.15 * np.cos(4.1 * x[..., 0] + 0.3)
    b = 0.5 + 0.25 * np.cos(2.5 * x[..., 0] + 2.2 * x[..., 2] - 0.7 * x[..., 1])
    return np.clip(np.stack([r, g, b], axis=-1), 0.1, 0.9)


def _scene_gaussians(spacing, offset, x_max=np.inf):
    """Gaussians on a grid (spacing, phase offset in spacings) over the planes, those with x ≤ x_max."""
    from lsw.geometry import rotmat_to_quat

    means, quats = [], []
    for axis, off, (ua, (u0, u1)), (va, (v0, v1)) in _PLANES:
        us = np.arange(u0 + offset * spacing, u1, spacing)
        vs = np.arange(v0 + offset * spacing, v1, spacing)
        U, V = np.meshgrid(us, vs, indexing="ij")
        m = np.zeros((U.size, 3))
        m[:, axis], m[:, ua], m[:, va] = off, U.ravel(), V.ravel()
        R = np.zeros((3, 3))                      # local z → plane normal
        R[ua, 0], R[va, 1], R[axis, 2] = 1.0, 1.0, 1.0
        if np.linalg.det(R) < 0:
            R[:, 0] *= -1
        means.append(m)
        quats.append(np.tile(rotmat_to_quat(R), (len(m), 1)))
    means, quats = np.concatenate(means), np.concatenate(quats)
    keep = means[:, 0] <= x_max
    means, quats = means[keep], quats[keep]
    n = len(means)
    return {"means": means.astype(np.float32),
            "log_scales": np.tile(np.log([0.6 * spacing, 0.6 * spacing, 0.004]), (n, 1)).astype(np.float32),
            "quats": quats.astype(np.float32),
            "opacity_logits": np.full(n, 4.0, np.float32),
            "colors": _texture(means).astype(np.float32)}


def _raycast(c2w):
    """Exact RGB-D image of the planes seen from c2w: rgb (H,W,3), depth (H,W) (z in the camera)."""
    v, u = np.mgrid[0:_H, 0:_W].astype(np.float64)
    d_cam = np.stack([(u - (_W - 1) / 2) / _FX, (v - (_H - 1) / 2) / _FX, np.ones_like(u)], -1)
    d = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    best = np.full((_H, _W), np.inf)
    for axis, off, (ua, (u0, u1)), (va, (v0, v1)) in _PLANES:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (off - o[axis]) / d[..., axis]
        x = o + t[..., None] * d
        inside = (t > 0) & (x[..., ua] >= u0) & (x[..., ua] <= u1) & (x[..., va] >= v0) & (x[..., va] <= v1)
        best = np.where(inside & (t < best), t, best)
    hit = np.isfinite(best)
    x = o + np.where(hit, best, 0.0)[..., None] * d
    rgb = np.where(hit[..., None], _texture(x), 0.0).astype(np.float32)
    return rgb, np.where(hit, best, 0.0).astype(np.float32)       # d_cam has z = 1: t is the depth


def _look(position, yaw_deg, pitch_deg):
    R = so3_exp([0.0, np.radians(yaw_deg), 0.0]) @ so3_exp([np.radians(pitch_deg), 0.0, 0.0])
    return make_pose(R, position)


def _render_keyframe(g, c2w, device):
    """RGB-D keyframe as a perfectly fitted submap would reproduce it: the render of its own Gaussians
    (depth = accumulated depth where alpha > 0.5, else invalid)."""
    from lsw.kernels import Camera, Gaussians
    from lsw.kernels.rasterize import render

    G = Gaussians.from_numpy(g["means"], g["log_scales"], g["quats"], g["opacity_logits"], g["colors"],
                             device=device)
    out = render(G, Camera.from_c2w(_FX, _FX, (_W - 1) / 2, (_H - 1) / 2, _W, _H, c2w))
    alpha = out.alpha.numpy()
    return out.color.numpy(), np.where(alpha > 0.5, out.depth.numpy(), 0.0).astype(np.float32)


def _submap(sid, gaussians_true, kf_true, T_local_from_true, device):
    """A Submap whose local frame is T_local_from_true · (true frame)."""
    from lsw.geometry import quat_multiply, rotmat_to_quat
    from lsw.slam.submap import Submap

    R, t = T_local_from_true[:3, :3], T_local_from_true[:3, 3]
    g = dict(gaussians_true)
    g["means"] = (gaussians_true["means"] @ R.T + t).astype(np.float32)
    g["quats"] = quat_multiply(rotmat_to_quat(R), gaussians_true["quats"]).astype(np.float32)
    s = Submap(id=sid, gaussians=g)
    for k, c2w in enumerate(kf_true):
        rgb, depth = _render_keyframe(gaussians_true, c2w, device)
        s.add_keyframe(k, T_local_from_true @ c2w, rgb, depth)
    return s


def _loop_pair(device, T_PQ):
    """Submaps Q (local = true frame) and P (local = T_PQ⁻¹ · true), differently sampled Gaussians of
    one scene, two keyframes each; Q lacks the scene at x > 0 (partial overlap: P's keyframes see
    parts that Q does not have); P's keyframes, and so its Gaussians' colours, have another exposure
    (gain, offset)."""
    Q = _submap(1, _scene_gaussians(0.06, 0.0, x_max=0.0), [_look([0.0, -0.1, 0.0], -12, -10),
                                                 _look([0.15, -0.1, 0.1], -20, -8)], np.eye(4), device)
    P = _submap(0, _scene_gaussians(0.06, 0.5), [_look([0.05, -0.05, 0.05], -15, -12),
                                                 _look([0.2, -0.1, 0.0], -25, -10)], invert_pose(T_PQ), device)
    gain = np.array([1.1, 1.05, 0.95], np.float32)
    P.keyframe_rgb = [np.clip(P.keyframe_color(k) * gain + 0.03, 0.0, 1.0).astype(np.float32)
                      for k in range(len(P.keyframe_rgb))]
    P.gaussians["colors"] = np.clip(P.gaussians["colors"] * gain + 0.03, 0.0, 1.0).astype(np.float32)
    return P, Q


@pytest.mark.parametrize("method", ["gauss_newton", "adam"])
def test_register_submaps_recovers_known_transform(device, method):
    from lsw.io.types import Intrinsics
    from lsw.slam.loop.registration.register import register_submaps

    T_PQ = make_pose(so3_exp(np.radians([1.5, -2.0, 1.0])), [0.03, -0.02, 0.025])   # 4.4 cm, 2.7°
    P, Q = _loop_pair(device, T_PQ)
    intr = Intrinsics(_FX, _FX, (_W - 1) / 2, (_H - 1) / 2, _W, _H)
    cfg = RegistrationConfig.preset("synthetic", iterations=200, method=method)
    res = register_submaps(P, Q, intr, cfg, device=device)
    E = invert_pose(T_PQ) @ res.T_PQ
    assert np.linalg.norm(E[:3, 3]) <= 0.01, (np.linalg.norm(E[:3, 3]), res.estimates)
    assert rotation_angle_deg(E[:3, :3]) <= 0.5
    assert res.success, res.message
    assert len(res.pairs) == 2 and len(res.estimates) == 4
    assert {e["direction"] for e in res.estimates} == {"PQ", "QP"}
    assert 0 < res.residual < cfg.max_residual
    assert res.n_correspondences >= cfg.min_correspondences
    assert np.allclose(res.information, res.information.T) and np.linalg.eigvalsh(res.information).min() > 0
    # the initial error was 4.4 cm / 2.7°: every single-view estimate improved on it substantially
    for est in res.estimates:
        Ee = invert_pose(T_PQ) @ est["T_PQ"]
        assert np.linalg.norm(Ee[:3, 3]) < 0.02 and rotation_angle_deg(Ee[:3, :3]) < 1.0
        # exposure: Q's render → P's keyframe needs gain (1.1, 1.05, 0.95); P's render → Q's its inverse
        gain = np.exp(est["exposure"][:3])
        want = np.array([1.1, 1.05, 0.95]) ** (1 if est["direction"] == "PQ" else -1)
        offset = 0.03 if est["direction"] == "PQ" else -0.03 / np.array([1.1, 1.05, 0.95])
        assert np.allclose(gain, want, atol=0.01), (est["direction"], gain)
        assert np.allclose(est["exposure"][3:], offset, atol=0.01), (est["direction"], est["exposure"])


def test_register_submaps_rejects_unrelated_keyframes(device, rng, caplog):
    from lsw.io.types import Intrinsics
    from lsw.slam.loop.registration.register import localize_keyframe, register_submaps

    P, Q = _loop_pair(device, np.eye(4))
    P.keyframe_rgb = [rng.random(im.shape).astype(np.float32) for im in P.keyframe_rgb]   # another place
    P.keyframe_depth = [rng.uniform(0.5, 4.0, d.shape).astype(np.float32) for d in P.keyframe_depth]
    intr = Intrinsics(_FX, _FX, (_W - 1) / 2, (_H - 1) / 2, _W, _H)
    for method in ("gauss_newton", "adam"):
        res = register_submaps(P, Q, intr, RegistrationConfig.preset("synthetic", iterations=10, method=method),
                               device=device)
        assert not res.success and "no fit of P" in res.message and "Q's keyframes" not in res.message
        # a keyframe without valid depth cannot be localised: (init, inf)
        c2w0 = Q.keyframe_c2w[0]
        c2w, eps = localize_keyframe(Q.host_gaussians(), intr, Q.keyframe_color(0),
                                     np.zeros((_H, _W), np.float32), c2w0,
                                     RegistrationConfig(iterations=2, method=method), device=device)
        assert eps == np.inf and np.allclose(c2w, c2w0)
    # a diverging optimisation (infinite step) stops and keeps its best iterate, the initial pose
    c2w, eps = localize_keyframe(Q.host_gaussians(), intr, Q.keyframe_color(0), Q.keyframe_depth[0], c2w0,
                                 RegistrationConfig(iterations=5, lr_translation=1e38, method="adam"),
                                 device=device)
    assert np.isfinite(eps) and np.allclose(c2w, c2w0, atol=1e-6)
    assert "view stopped at iteration" in caplog.text


# ------------------------------------------------------------------------------ execution modes
def _mode_pair(device):
    from lsw.io.types import Intrinsics
    T_PQ = make_pose(so3_exp(np.radians([1.0, -1.0, 0.5])), [0.02, -0.01, 0.015])
    P, Q = _loop_pair(device, T_PQ)
    return P, Q, Intrinsics(_FX, _FX, (_W - 1) / 2, (_H - 1) / 2, _W, _H), T_PQ


def test_registration_capacity_and_graph_modes_match_eager(device):
    """The fixed-capacity loop (lsw.slam.loop.registration.adam through lsw.slam.harness) runs the same
    iterations as the eager one; the captured one (APIC on the CPU, CUDA graphs on a GPU) agrees to float
    rounding."""
    from lsw.slam.loop.registration.register import register_submaps
    P, Q, intr, T_PQ = _mode_pair(device)
    runs = {}
    for mode in ("eager", "capacity", "graph"):
        cfg = RegistrationConfig.preset("synthetic", iterations=60, mode=mode, check_every=20, method="adam")
        runs[mode] = register_submaps(P, Q, intr, cfg, device=device)
    e, c, g = runs["eager"], runs["capacity"], runs["graph"]
    assert [x["iterations"] for x in c.estimates] == [x["iterations"] for x in e.estimates]
    assert np.allclose(c.T_PQ, e.T_PQ, atol=1e-5) and abs(c.residual - e.residual) < 1e-5
    assert np.allclose(g.T_PQ, e.T_PQ, atol=2e-3)
    for res in runs.values():
        E = invert_pose(T_PQ) @ res.T_PQ
        assert res.success and np.linalg.norm(E[:3, 3]) < 0.01 and rotation_angle_deg(E[:3, :3]) < 0.5


def test_registration_capacity_overflow_reruns_eagerly(device, monkeypatch, caplog):
    import logging

    from lsw.slam.loop.registration.register import register_submaps
    P, Q, intr, _ = _mode_pair(device)
    cfg = dict(iterations=20, check_every=10, method="adam")
    eager = register_submaps(P, Q, intr, RegistrationConfig.preset("synthetic", mode="eager", **cfg),
                             device=device)
    tiny_capacity_at_begin(monkeypatch)                   # far too small: every view overflows
    with caplog.at_level(logging.INFO, logger="lsw.slam.loop.registration.register"):
        res = register_submaps(P, Q, intr, RegistrationConfig.preset("synthetic", mode="capacity", **cfg),
                               device=device)
    assert "overflowed the fixed render capacity" in caplog.text
    assert np.allclose(res.T_PQ, eager.T_PQ, atol=1e-6)


def test_gauss_newton_capacity_mode_matches_eager_and_survives_overflow(device, monkeypatch):
    """Fixed-capacity renders (the CUDA default, here on the CPU) give the eager results; a capacity that
    is far too small is raised and the overflowed evaluations are redone."""
    from lsw.slam.loop.registration.register import register_submaps
    P, Q, intr, T_PQ = _mode_pair(device)
    runs = {mode: register_submaps(P, Q, intr, RegistrationConfig.preset("synthetic", mode=mode), device=device)
            for mode in ("eager", "capacity")}
    tiny_capacity_at_begin(monkeypatch)
    runs["overflow"] = register_submaps(P, Q, intr, RegistrationConfig.preset("synthetic", mode="capacity"),
                                        device=device)
    e = runs["eager"]
    E = invert_pose(T_PQ) @ e.T_PQ
    assert e.success and np.linalg.norm(E[:3, 3]) < 0.01 and rotation_angle_deg(E[:3, :3]) < 0.5
    for name in ("capacity", "overflow"):
        r = runs[name]
        assert np.allclose(r.T_PQ, e.T_PQ, atol=1e-5) and abs(r.residual - e.residual) < 1e-6, name
    assert ([x["iterations"] for x in runs["overflow"].estimates]
            > [x["iterations"] for x in e.estimates])          # the redone evaluations are counted
    one = register_submaps(P, Q, intr, RegistrationConfig.preset("synthetic", gn_iterations=1), device=device)
    assert [x["iterations"] for x in one.estimates] == [1] * len(one.estimates)   # 64 px wide: one level


def test_plateau_update_drops_rate_then_stops():
    import types as _types

    from lsw.slam.loop.registration.register import plateau_update
    cfg = RegistrationConfig(early_stop_rel=0.01, plateau_lr_factor=0.1)
    st = _types.SimpleNamespace(last_check=np.inf, lr_scale=1.0)
    assert not plateau_update(st, 1.0, cfg)            # first check: nothing to compare with
    assert not plateau_update(st, 0.5, cfg)            # improving
    assert not plateau_update(st, 0.499, cfg) and st.lr_scale == 0.1   # plateau: fine phase
    assert not plateau_update(st, 0.45, cfg)           # (re-armed) ...
    assert not plateau_update(st, 0.40, cfg)
    assert plateau_update(st, 0.3999, cfg)             # second plateau: converged
    st = _types.SimpleNamespace(last_check=np.inf, lr_scale=1.0)
    cfg1 = RegistrationConfig(early_stop_rel=0.01, plateau_lr_factor=1.0)
    assert not plateau_update(st, 1.0, cfg1) and plateau_update(st, 0.999, cfg1)


def test_registration_rejects_bad_mode(device):
    from lsw.slam.loop.registration.register import localize_keyframes
    with pytest.raises(ValueError, match="mode"):
        localize_keyframes([], RegistrationConfig(mode="fast", method="adam"), device=device)
    with pytest.raises(ValueError, match="lr_decay"):
        localize_keyframes([], RegistrationConfig(lr_decay=0.0, method="adam"), device=device)
    with pytest.raises(ValueError, match="method"):
        localize_keyframes([], RegistrationConfig(method="newton"), device=device)
    with pytest.raises(ValueError, match="gn_iterations"):
        localize_keyframes([], RegistrationConfig(gn_iterations=0), device=device)


@pytest.mark.parametrize("depth_normalized,sigma_ref", [(False, 0.0), (True, 0.0), (True, 0.3), (False, 0.3)],
                         ids=["blended", "surface", "surface-z2", "blended-z2"])
def test_dense_align_gradient_matches_finite_differences(device, depth_normalized, sigma_ref):
    """The Gauss–Newton gradient g (lsw.kernels.dense_align, plain least squares) is the derivative of
    the cost it reports, within the linearisation of the render (direct-alignment Jacobians) — for the
    blended and the surface depth residual, with and without the z² depth-noise weights."""
    import warp as wp

    from lsw.kernels import Camera, Gaussians, Renderer
    from lsw.kernels.dense_align import N_OUT, launch_align, unpack_normal_equations
    g = _scene_gaussians(0.06, 0.0)
    G = Gaussians.from_numpy(g["means"], g["log_scales"], g["quats"], g["opacity_logits"], g["colors"],
                             device=device)
    c2w = _look([0.05, -0.05, 0.05], -15, -12)
    rgb, depth = _render_keyframe(g, c2w, device)
    obs_rgb = wp.array(rgb, dtype=wp.vec3, device=device)
    obs_depth = wp.array(depth, dtype=float, device=device)
    pin = (_FX, _FX, (_W - 1) / 2, (_H - 1) / 2)
    renderer = Renderer(device)
    sums = wp.zeros(N_OUT, dtype=wp.float64, device=device)
    expo = np.array([0.05, -0.03, 0.02, 0.01, 0.0, -0.02])
    sigma = wp.array(np.array([sigma_ref], np.float32), dtype=float, device=device)

    def evaluate(T_cw, ex):
        out = renderer(G, Camera(*pin, _W, _H, T_cw))
        launch_align(out.color, out.depth, out.alpha, obs_rgb, obs_depth,
                     wp.array(np.asarray(ex, np.float32), dtype=float, device=device), pin, sums,
                     huber_color=0.0, huber_depth=0.0, depth_normalized=depth_normalized, depth_sigma_ref=sigma)
        return unpack_normal_equations(sums.numpy())

    T_base = se3_exp([0.01, -0.005, 0.008, 0.004, -0.006, 0.003]) @ invert_pose(c2w)   # r ≠ 0
    H, grad, cost, wsum, n_color, n_depth, l1 = evaluate(T_base, expo)
    assert n_color > 0.8 * (_W - 2) * (_H - 2) and n_depth > 0.5 * n_color and wsum > 0
    # the L1 sums give the registration's ε exactly as the host-side render_residual computes it
    from lsw.slam.loop.registration.register import render_residual
    out = renderer(G, Camera(*pin, _W, _H, T_base))
    eps = render_residual(out.color.numpy(), out.depth.numpy(), out.alpha.numpy(), rgb, depth,
                          int((depth > 0).sum()), expo, RegistrationConfig())
    assert abs(l1 / wsum - eps) <= 1e-4 * eps, (l1 / wsum, eps)
    assert np.allclose(H, H.T) and np.linalg.eigvalsh(H).min() > 0
    h = 1e-3
    for k in range(12):
        d = np.eye(12)[k] * h
        cp = evaluate(se3_exp(d[:6]) @ T_base, expo + d[6:])[2]
        cm = evaluate(se3_exp(-d[:6]) @ T_base, expo - d[6:])[2]
        fd = (cp - cm) / (2 * h)
        tol = 1e-3 * abs(grad[k]) + 1e-6 if k >= 6 else 0.15 * abs(grad[k]) + 0.02 * np.abs(grad[:6]).max()
        assert abs(fd - grad[k]) <= tol, (k, fd, grad[k])


def test_pyramid_factors():
    from lsw.slam.align import pyramid_factors
    assert pyramid_factors(320, 3, 40) == [4, 2, 1]
    assert pyramid_factors(64, 3, 40) == [1]
    assert pyramid_factors(160, 1, 40) == [1]
    assert pyramid_factors(640, 5, 60) == [8, 4, 2, 1]


# ------------------------------------------------------------------------------ host-side helpers
def test_downscale_depth_block_mean_and_edges():
    from lsw.slam.submap import downscale_depth, downscale_rgb
    d = np.array([[1.0, 1.02, 2.0, 2.0],
                  [1.0, 1.02, 2.0, 5.0],
                  [0.0, np.nan, 3.0, 0.0],
                  [0.0, 4.0, np.inf, 3.0]], np.float32)
    out = downscale_depth(d, 2)
    assert out.shape == (2, 2) and out.dtype == np.float32
    assert np.isclose(out[0, 0], 1.01)          # mean of the block
    assert out[0, 1] == 0.0                     # 2 m next to 5 m: a discontinuity, not averaged
    assert out[1, 0] == 4.0                     # the one valid depth (0, NaN are invalid)
    assert out[1, 1] == 3.0                     # inf is invalid
    rgb = np.arange(4 * 4 * 3, dtype=np.float32).reshape(4, 4, 3)
    assert np.allclose(downscale_rgb(rgb, 2), rgb.reshape(2, 2, 2, 2, 3).mean(axis=(1, 3)))
    assert downscale_depth(d, 1) is d


def test_auto_image_downscale_and_cached_centre_tree(rng):
    from lsw.slam.loop.registration.register import _downscale_factor, information_matrix
    from lsw.slam.submap import Submap
    cfg = RegistrationConfig()
    assert [_downscale_factor(cfg, w) for w in (64, 320, 321, 640, 1200)] == [1, 1, 2, 2, 4]
    assert _downscale_factor(RegistrationConfig(image_downscale=3), 640) == 3
    with pytest.raises(ValueError):
        _downscale_factor(RegistrationConfig(image_downscale=-1), 640)
    means = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    s = Submap(id=0, gaussians={"means": means})
    tree = s.centre_tree()
    assert s.centre_tree() is tree and "_centre_tree" not in s.__getstate__()
    info, n = information_matrix(means[:100], means, np.eye(4), 1e-3, tree_Q=tree)
    assert n == 100 and np.allclose(info, information_matrix(means[:100], means, np.eye(4), 1e-3)[0])
    with pytest.raises(ValueError, match="tree_Q"):
        information_matrix(means[:100], means[:50], np.eye(4), 1e-3, tree_Q=tree)
    s.gaussians = {"means": means[:400].copy()}                # new geometry: a new tree
    assert s.centre_tree() is not tree and s.centre_tree().n == 400
