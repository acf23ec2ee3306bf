"""Forward rasterizer vs the float64 NumPy reference (colour, depth, alpha to 1e-5), edge cases, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from lsw.geometry import make_pose, se3_exp, so3_exp
from lsw.kernels import Camera, Gaussians, Renderer, render
from lsw.kernels.reference import render_reference_camera

TOL = 1e-5


def random_scene(rng, n, spread=(1.0, 0.8), z=(1.5, 4.0), scale=(0.03, 0.2)):
    means = np.c_[rng.uniform(-spread[0], spread[0], n), rng.uniform(-spread[1], spread[1], n),
                  rng.uniform(z[0], z[1], n)]
    return dict(means=means, log_scales=np.log(rng.uniform(scale[0], scale[1], (n, 3))),
                quats=rng.normal(size=(n, 4)), opacity_logits=rng.uniform(-2.0, 2.5, n),
                colors=rng.uniform(0.0, 1.0, (n, 3)))


def check_against_reference(params, cam, background=(0.0, 0.0, 0.0), device="cpu", tile_major=None,
                            pose_delta=None):
    g = Gaussians.from_numpy(**params, device=device)
    pd = None if pose_delta is None else wp.array(np.asarray(pose_delta, np.float32), dtype=float, device=device)
    out = render(g, cam, background, pose_delta=pd, tile_major=tile_major)
    C, D, A = render_reference_camera(g.numpy(), cam, background,
                                      None if pose_delta is None else np.asarray(pose_delta, np.float32))
    assert out.color.shape == (cam.height, cam.width)
    np.testing.assert_allclose(out.color.numpy(), C, atol=TOL, rtol=0)
    np.testing.assert_allclose(out.depth.numpy(), D, atol=TOL, rtol=0)
    np.testing.assert_allclose(out.alpha.numpy(), A, atol=TOL, rtol=0)
    return out, (C, D, A)


@pytest.mark.parametrize("tile_major", [True, False])
@pytest.mark.parametrize("seed,size", [(0, (45, 37)), (1, (33, 17)), (2, (48, 40))])
def test_random_scenes_match_reference(device, seed, size, tile_major):
    rng = np.random.default_rng(seed)
    params = random_scene(rng, 80)
    w, h = size
    T_cw = make_pose(so3_exp(rng.normal(scale=0.05, size=3)), rng.normal(scale=0.05, size=3))
    cam = Camera(0.9 * w, 0.95 * w, 0.5 * (w - 1) + 0.7, 0.5 * (h - 1) - 0.4, w, h, T_cw)
    out, (C, D, A) = check_against_reference(params, cam, (0.2, 0.5, 0.1), device, tile_major)
    assert A.max() > 0.9 and A.min() < 0.5      # a real scene: saturated and open pixels
    assert out.n_intersections > 0


def test_edge_cases_match_reference(device):
    """Behind the camera, at the near plane, off-screen, huge, tiny, zero opacity, clamped Jacobian, saturating."""
    rng = np.random.default_rng(5)
    base = random_scene(rng, 20)
    extra = [  # (mean, scale, opacity logit)
        ((0.0, 0.0, -2.0), 0.3, 3.0),        # behind the camera
        ((0.1, 0.0, 0.005), 0.01, 3.0),      # in front of the camera but nearer than the near plane
        ((0.05, -0.02, 0.3), 0.5, 0.0),      # huge, covers the whole image
        ((30.0, 0.0, 2.0), 0.2, 3.0),        # far off-screen to the right
        ((0.0, -40.0, 2.0), 0.2, 3.0),       # far off-screen above
        ((0.2, 0.1, 2.0), 1e-5, 3.0),        # tiny (only the low-pass footprint)
        ((-0.2, 0.1, 2.5), 0.2, -40.0),      # zero opacity
        ((2.6, 0.3, 3.0), 0.5, 2.0),         # mean outside the 1.3×FOV clamp, footprint reaches into the image
        ((0.0, 0.0, 1.2), 0.3, 6.0),         # nearly opaque (α clamped to 0.99)
        ((0.01, 0.0, 1.21), 0.3, 6.0),       # second opaque layer: drives T below 1e-4
        ((0.02, 0.01, 1.22), 0.3, 6.0),
    ]
    params = {k: list(v) for k, v in base.items()}
    for mean, s, ol in extra:
        params["means"].append(mean)
        params["log_scales"].append(np.log([s, s * 1.3, s * 0.8]))
        params["quats"].append(rng.normal(size=4))
        params["opacity_logits"].append(ol)
        params["colors"].append(rng.uniform(size=3))
    params = {k: np.array(v, dtype=np.float64) for k, v in params.items()}
    cam = Camera(40.0, 40.0, 20.0, 15.5, 41, 31, np.eye(4))
    for tile_major in (True, False):
        check_against_reference(params, cam, (0.3, 0.3, 0.3), device, tile_major)


def test_empty_scene_renders_background(device):
    g = Gaussians.from_numpy(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3)),
                             device=device)
    out = render(g, Camera(30, 30, 15, 10, 31, 21, np.eye(4)), background=(0.25, 0.5, 0.75))
    assert np.allclose(out.color.numpy(), [0.25, 0.5, 0.75])
    assert not out.depth.numpy().any() and not out.alpha.numpy().any()


def test_single_gaussian(device):
    params = dict(means=[[0.05, -0.03, 2.0]], log_scales=[np.log([0.1, 0.05, 0.08])], quats=[[0.9, 0.1, 0.3, -0.2]],
                  opacity_logits=[1.0], colors=[[0.9, 0.2, 0.4]])
    params = {k: np.asarray(v, np.float64) for k, v in params.items()}
    cam = Camera(35, 37, 17.2, 12.9, 35, 27, np.eye(4))
    out, (C, D, A) = check_against_reference(params, cam, (0.0, 0.1, 0.0), device)
    assert out.n_intersections >= 1 and A.max() > 0.5


def test_pose_delta_equals_moved_camera(device):
    rng = np.random.default_rng(3)
    params = random_scene(rng, 40)
    T_cw = make_pose(so3_exp([0.02, -0.05, 0.01]), np.array([0.03, -0.02, 0.05]))
    delta = np.array([0.03, -0.02, 0.04, 0.05, -0.03, 0.02], np.float32)
    cam = Camera(36, 36, 19.5, 15.5, 40, 32, T_cw)
    out, _ = check_against_reference(params, cam, device=device, pose_delta=delta)
    moved = Camera(36, 36, 19.5, 15.5, 40, 32, se3_exp(delta.astype(np.float64)) @ T_cw)
    out2, _ = check_against_reference(params, moved, device=device)
    np.testing.assert_allclose(out.color.numpy(), out2.color.numpy(), atol=1e-5)


def test_renderer_reuses_and_grows_buffers(device):
    rng = np.random.default_rng(4)
    r = Renderer(device)
    for n, (w, h) in [(10, (20, 18)), (200, (20, 18)), (50, (37, 29)), (300, (37, 29))]:
        params = random_scene(rng, n)
        g = Gaussians.from_numpy(**params, device=device)
        cam = Camera(0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2, w, h, np.eye(4))
        out = r(g, cam)
        C, D, A = render_reference_camera(g.numpy(), cam)
        np.testing.assert_allclose(out.color.numpy(), C, atol=TOL)
        np.testing.assert_allclose(out.depth.numpy(), D, atol=TOL)
    assert r._cap_n >= 300


# ----------------------------------------------------------------------------------------------- bad input

def _ok_params(n=3):
    return dict(means=np.c_[np.zeros((n, 2)), np.full(n, 2.0)], log_scales=np.full((n, 3), -2.0),
                quats=np.tile([1.0, 0, 0, 0], (n, 1)), opacity_logits=np.zeros(n), colors=np.full((n, 3), 0.5))


def test_bad_gaussian_arrays_raise():
    p = _ok_params()
    p["colors"] = np.zeros((2, 3))
    with pytest.raises(ValueError, match="colors"):
        Gaussians.from_numpy(**p)
    p = _ok_params()
    p["quats"] = np.zeros((3, 3))
    with pytest.raises(ValueError, match="quats"):
        Gaussians.from_numpy(**p)
    p = _ok_params()
    p["log_scales"][1, 2] = np.inf
    with pytest.raises(ValueError, match="log_scales"):
        Gaussians.from_numpy(**p)
    g = Gaussians.from_numpy(**_ok_params())
    with pytest.raises(ValueError, match="opacity_logits"):
        Gaussians(g.means, g.log_scales, g.quats, wp.zeros(2, dtype=float), g.colors)


@pytest.mark.parametrize("name,slot", [("means", 0), ("log_scales", 1), ("quats", 2), ("opacity_logits", 3),
                                       ("colors", 4)])
def test_non_finite_device_parameters_raise(device, name, slot):
    g = Gaussians.from_numpy(**_ok_params(), device=device)
    host = g.numpy()
    host[name][1] = np.nan
    g.params()[slot].assign(host[name].astype(np.float32))
    cam = Camera(20, 20, 10, 8, 21, 17, np.eye(4))
    with pytest.raises(ValueError, match=name):
        render(g, cam)
    render(g, cam, check_inputs=False)  # the check can be switched off


def test_zero_quaternion_raises(device):
    p = _ok_params()
    p["quats"][0] = 0.0
    with pytest.raises(ValueError, match="quats"):
        render(Gaussians.from_numpy(**p, device=device), Camera(20, 20, 10, 8, 21, 17, np.eye(4)))


def test_bad_camera_raises():
    with pytest.raises(ValueError, match="width"):
        Camera(20, 20, 10, 8, 0, 17, np.eye(4))
    with pytest.raises(ValueError, match="height"):
        Camera(20, 20, 10, 8, 21, -3, np.eye(4))
    with pytest.raises(ValueError, match="fx"):
        Camera(0.0, 20, 10, 8, 21, 17, np.eye(4))
    with pytest.raises(ValueError, match="fy"):
        Camera(20, -1.0, 10, 8, 21, 17, np.eye(4))
    T = np.eye(4)
    T[0, 0] = 1.1
    with pytest.raises(ValueError, match="T_cw"):
        Camera(20, 20, 10, 8, 21, 17, T)
    with pytest.raises(ValueError, match="c2w"):
        Camera.from_c2w(20, 20, 10, 8, 21, 17, np.eye(3))


def test_bad_pose_delta_and_background_raise(device):
    g = Gaussians.from_numpy(**_ok_params(), device=device)
    cam = Camera(20, 20, 10, 8, 21, 17, np.eye(4))
    with pytest.raises(ValueError, match="pose_delta"):
        render(g, cam, pose_delta=wp.zeros(5, dtype=float, device=device))
    with pytest.raises(ValueError, match="pose_delta"):
        render(g, cam, pose_delta=np.zeros(6))
    with pytest.raises(ValueError, match="pose_delta"):
        render(g, cam, pose_delta=wp.array(np.array([0, 0, np.nan, 0, 0, 0], np.float32), dtype=float,
                                           device=device))
    with pytest.raises(ValueError, match="background"):
        render(g, cam, background=(0.0, 1.0))
