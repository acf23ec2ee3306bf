"""End-to-end optimisation through the rasterizer: Adam over Gaussians, and over pose_delta only."""
from __future__ import annotations

import numpy as np
import warp as wp

from lsw.geometry import invert_pose, make_pose, rotation_angle_deg, se3_exp, so3_exp
from lsw.kernels import Adam, Camera, Gaussians, Renderer, l1_depth, l1_rgb


def wall_scene(rng, n, depth=(1.8, 2.6), extent=(1.2, 0.9)):
    """Gaussians covering the view of a camera at the origin: a bumpy textured wall."""
    means = np.c_[rng.uniform(-extent[0], extent[0], n), rng.uniform(-extent[1], extent[1], n),
                  rng.uniform(depth[0], depth[1], n)]
    return dict(means=means, log_scales=np.log(rng.uniform(0.04, 0.12, (n, 3))), quats=rng.normal(size=(n, 4)),
                opacity_logits=rng.uniform(0.0, 2.0, n), colors=rng.uniform(0.0, 1.0, (n, 3)))


def test_adam_fit_of_gaussians_to_image(device):
    rng = np.random.default_rng(7)
    w, h = 48, 36
    cam = Camera(40.0, 40.0, (w - 1) / 2, (h - 1) / 2, w, h, np.eye(4))
    truth = wall_scene(rng, 300)
    renderer = Renderer(device)
    target = wp.clone(renderer(Gaussians.from_numpy(**truth, device=device), cam).color)

    init = {k: v.copy() for k, v in truth.items()}
    init["colors"] = np.full((300, 3), 0.5)
    init["means"] = truth["means"] + rng.normal(scale=0.02, size=(300, 3))
    init["log_scales"] = truth["log_scales"] + 0.2
    init["opacity_logits"] = np.zeros(300)
    g = Gaussians.from_numpy(**init, device=device, requires_grad=True)
    opt = Adam([(g.means, 1e-3), (g.log_scales, 5e-3), (g.quats, 5e-3), (g.opacity_logits, 5e-2),
                (g.colors, 2e-2)])
    losses = []
    for _ in range(100):
        loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            out = renderer(g, cam)
            l1_rgb(out.color, target, loss, scale=1.0 / (w * h))
        tape.backward(loss)
        opt.step()
        tape.zero()
        losses.append(float(loss.numpy()[0]))
    assert losses[-1] * 10 <= losses[0], f"loss {losses[0]:.4f} -> {losses[-1]:.4f}"


def test_pose_only_fit_recovers_perturbation(device):
    rng = np.random.default_rng(8)
    w, h = 64, 48
    scene = wall_scene(rng, 400, depth=(1.0, 4.0), extent=(1.5, 1.1))
    g = Gaussians.from_numpy(**scene, device=device)
    T_true = make_pose(so3_exp([0.01, -0.02, 0.005]), np.array([0.02, 0.01, -0.03]))
    K = (50.0, 50.0, (w - 1) / 2, (h - 1) / 2)
    renderer = Renderer(device)
    out = renderer(g, Camera(*K, w, h, T_true))
    rgb, depth = wp.clone(out.color), wp.clone(out.depth)

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t_dir = rng.normal(size=3)
    t_dir /= np.linalg.norm(t_dir)
    T_init = make_pose(so3_exp(np.radians(3.0) * axis), 0.05 * t_dir) @ T_true   # 5 cm / 3° off
    cam = Camera(*K, w, h, T_init)
    delta = wp.zeros(6, dtype=float, device=device, requires_grad=True)
    lt, lr = 1e-2, 1e-2    # m, rad per step at the start; decayed by 0.98 per step
    opt = Adam([(delta, [lt, lt, lt, lr, lr, lr])])
    n_steps = 200
    for it in range(n_steps):
        loss = wp.zeros(1, dtype=float, device=device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            out = renderer(g, cam, pose_delta=delta)
            l1_rgb(out.color, rgb, loss, scale=1.0 / (w * h))
            l1_depth(out.depth, depth, loss, scale=1.0 / (w * h))
        tape.backward(loss)
        opt.step()
        tape.zero()
        f = 0.98 ** (it + 1)
        opt.set_lr(0, [lt * f] * 3 + [lr * f] * 3)
    T_est = se3_exp(delta.numpy().astype(np.float64)) @ T_init
    E = T_est @ invert_pose(T_true)
    t_err = np.linalg.norm(invert_pose(T_est)[:3, 3] - invert_pose(T_true)[:3, 3])
    r_err = rotation_angle_deg(E[:3, :3])
    assert t_err <= 1e-3 and r_err <= 0.05, f"pose error {t_err * 1000:.2f} mm / {r_err:.3f} deg"
