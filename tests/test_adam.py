"""Adam over Warp arrays vs a NumPy float64 Adam; state round trip; resize; a quadratic."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lsw.kernels import Adam


def numpy_adam(p, grads, lr, betas=(0.9, 0.999), eps=1e-15):
    """PyTorch's Adam in float64 over a list of per-step gradients."""
    p = p.astype(np.float64).copy()
    m = np.zeros_like(p)
    v = np.zeros_like(p)
    b1, b2 = betas
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        p -= (lr / (1 - b1 ** t)) * m / (np.sqrt(v) / np.sqrt(1 - b2 ** t) + eps)
    return p, m, v


def _arr(a, dtype, device):
    return wp.array(a.astype(np.float32), dtype=dtype, device=device, requires_grad=True)


def test_matches_numpy_adam_float_vec3_vec4_per_element_lr(rng, device):
    shapes = [((7,), float, 0.01), ((5, 3), wp.vec3, 0.003), ((4, 4), wp.vec4, 0.02),
              ((6,), float, np.array([1e-3, 1e-3, 1e-3, 5e-3, 5e-3, 5e-3]))]
    init = [rng.standard_normal(s) for s, _, _ in shapes]
    arrays = [_arr(x, dt, device) for x, (_, dt, _) in zip(init, shapes)]
    opt = Adam([(a, lr) for a, (_, _, lr) in zip(arrays, shapes)], betas=(0.9, 0.999), eps=1e-8)
    grads = [[rng.standard_normal(s).astype(np.float32) for s, _, _ in shapes] for _ in range(5)]
    for step in grads:
        for a, g in zip(arrays, step):
            a.grad.assign(g)
        opt.step()
    for k, (a, x0, (_, _, lr)) in enumerate(zip(arrays, init, shapes)):
        ref_p, ref_m, ref_v = numpy_adam(x0.astype(np.float32), [s[k] for s in grads], lr, eps=1e-8)
        np.testing.assert_allclose(a.numpy(), ref_p, rtol=1e-5, atol=1e-6)
        sd = opt.state_dict()
        np.testing.assert_allclose(sd[f"m_{k}"], ref_m, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(sd[f"v_{k}"], ref_v, rtol=1e-4, atol=1e-8)  # float32 (1 − β2)
        assert int(sd[f"step_{k}"]) == 5 and opt.steps()[k] == 5
    # step() did not zero the gradients; zero_grad() does
    assert np.any(arrays[0].grad.numpy() != 0)
    opt.zero_grad()
    assert all(np.all(a.grad.numpy() == 0) for a in arrays)


def test_state_round_trip_is_exact(rng, device, tmp_path):
    x0 = rng.standard_normal((9, 3))
    a = _arr(x0, wp.vec3, device)
    b = _arr(x0, wp.vec3, device)
    pose = _arr(np.zeros(6), float, device)
    opt_a = Adam([(a, 0.01), (pose, [1e-3] * 3 + [2e-3] * 3)])
    grads = [rng.standard_normal((9, 3)).astype(np.float32) for _ in range(6)]
    gpose = [rng.standard_normal(6).astype(np.float32) for _ in range(6)]
    for g, gp in zip(grads[:3], gpose[:3]):
        a.grad.assign(g)
        pose.grad.assign(gp)
        opt_a.step()
    sd = opt_a.state_dict()
    np.savez(tmp_path / "adam.npz", **sd)  # a checkpoint writes it like this
    with np.load(tmp_path / "adam.npz") as z:
        loaded = {k: z[k] for k in z.files}
    b.assign(a.numpy())
    pose_b = _arr(pose.numpy(), float, device)
    opt_b = Adam([(b, 0.5), (pose_b, 0.7)], betas=(0.5, 0.6), eps=1.0)  # overwritten by load
    opt_b.load_state_dict(loaded)
    sd_b = opt_b.state_dict()
    assert sd_b.keys() == sd.keys()
    for k in sd:
        np.testing.assert_array_equal(sd_b[k], sd[k])
    for g, gp in zip(grads[3:], gpose[3:]):
        for arr, parr in ((a, pose), (b, pose_b)):
            arr.grad.assign(g)
            parr.grad.assign(gp)
        opt_a.step()
        opt_b.step()
    np.testing.assert_array_equal(a.numpy(), b.numpy())
    np.testing.assert_array_equal(pose.numpy(), pose_b.numpy())
    with pytest.raises(ValueError, match="groups"):
        Adam([(a, 0.1)]).load_state_dict(sd)
    bad = dict(sd)
    bad["m_0"] = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="m_0"):
        opt_b.load_state_dict(bad)


def test_reset_set_lr_and_resize(rng, device):
    x0 = rng.standard_normal((4, 3))
    a = _arr(x0, wp.vec3, device)
    opt = Adam([(a, 0.1)])
    a.grad.assign(np.ones((4, 3), np.float32))
    opt.step()
    sd = opt.state_dict()
    m_old = sd["m_0"].copy()
    # prune row 1 and append two new rows: keep maps new row -> old row (-1 = new)
    keep = np.array([0, 2, 3, -1, -1])
    new = _arr(rng.standard_normal((5, 3)), wp.vec3, device)
    opt.resize(0, new, keep=keep)
    sd2 = opt.state_dict()
    assert sd2["m_0"].shape == (5, 3) and int(sd2["step_0"]) == 1
    np.testing.assert_array_equal(sd2["m_0"][:3], m_old[[0, 2, 3]])
    assert np.all(sd2["m_0"][3:] == 0) and np.all(sd2["v_0"][3:] == 0)
    assert opt.array(0) is new
    # keep=None: append at the end
    bigger = _arr(rng.standard_normal((7, 3)), wp.vec3, device)
    opt.resize(0, bigger)
    np.testing.assert_array_equal(opt.state_dict()["m_0"][:5], sd2["m_0"])
    with pytest.raises(ValueError, match="keep"):
        opt.resize(0, new, keep=np.array([0, 1]))
    with pytest.raises(ValueError, match="new_array"):
        opt.resize(0, _arr(np.zeros(3), float, device))
    opt.set_lr(0, 0.5)
    assert opt.get_lr(0) == 0.5
    with pytest.raises(ValueError, match="lr"):
        opt.set_lr(0, [0.1, 0.2])  # per-element rates need a flat float array
    opt.reset()
    sd3 = opt.state_dict()
    assert int(sd3["step_0"]) == 0 and np.all(sd3["m_0"] == 0) and np.all(sd3["v_0"] == 0)
    with pytest.raises(ValueError, match="requires_grad"):
        Adam([(wp.zeros(3, dtype=float, device=device), 0.1)])
    with pytest.raises(ValueError, match="params\\[0\\]"):
        Adam([(wp.zeros(3, dtype=wp.int32, device=device, requires_grad=True), 0.1)])


def test_minimises_a_quadratic(rng, device):
    """f(p) = Σ c_k (p_k − t_k)² with the gradient put into .grad; Adam drives f to ~0."""
    target = rng.standard_normal((10, 4))
    curv = rng.uniform(0.5, 5.0, (10, 4))
    p = _arr(np.zeros((10, 4)), wp.vec4, device)
    opt = Adam([(p, 0.05)])

    def f(x):
        return float(np.sum(curv * (x - target) ** 2))

    f0 = f(p.numpy())
    for _ in range(400):
        x = p.numpy().astype(np.float64)
        p.grad.assign((2 * curv * (x - target)).astype(np.float32))
        opt.step()
    assert f(p.numpy()) < 1e-4 * f0
