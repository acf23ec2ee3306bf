"""Determinism on CPU: the same inputs and seed give a bit-identical trajectory and map, in one process
and across processes (a different PYTHONHASHSEED, so no set/dict order of strings leaks into results);
a different ``run.seed`` changes the run (the seed is really used). Why GPU runs differ: see the
docstring of lsw.slam.checkpoint."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from lsw.cli import main
from lsw.kernels.deterministic import add_fixed_scalar, fixed_add, fixed_scratch

# 4 submaps of 3 keyframes, loops closed (PGO), several keyframes per submap (the mapper's RNG draws)
LOOP = ["tracking.iterations=8", "mapping.iterations=5", "mapping.new_submap_iterations=8",
        "mapping.keyframe_every=1", "submaps.trigger=interval", "submaps.interval=3",
        "loop.closure.min_interval=1", "loop.closure.self_similarity_percentile=0.0",
        "loop.closure.overlap_min=0.0", "loop.registration.iterations=10", "loop.registration.top_k=1",
        "run.plot=false"]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from lsw.io.synthetic import generate_sequence
    return generate_sequence(tmp_path_factory.mktemp("det") / "tiny", size="tiny", seed=0)


def run_api(scene, overrides=()):
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM
    cfg = load_config("synthetic", overrides=LOOP + list(overrides))
    ds = open_dataset(scene)
    slam = SLAM(cfg, ds.intrinsics)
    slam.run(ds)
    return slam


def test_two_runs_bit_identical(scene):
    a, b = run_api(scene), run_api(scene)
    assert sum(bool(getattr(r, "pgo_ran", False)) for r in a.loop_reports) >= 1
    ta, tb = a.trajectory()[1], b.trajectory()[1]
    assert np.array_equal(ta, tb), f"max difference {np.abs(ta - tb).max():.3g}"
    for sa, sb in zip(a.submaps, b.submaps, strict=True):
        assert np.array_equal(sa.T_correction, sb.T_correction)
        ga, gb = sa.host_gaussians(), sb.host_gaussians()
        assert all(np.array_equal(ga[k], gb[k]) for k in ga)
    assert [r.tracking_loss for r in a.results[1:]] == [r.tracking_loss for r in b.results[1:]]


def test_seed_changes_the_run(scene):
    a, b = run_api(scene), run_api(scene, ["run.seed=1"])
    assert not np.array_equal(a.trajectory()[1], b.trajectory()[1])


def test_across_processes_bit_identical(scene, tmp_path):
    cli = ["--config", "synthetic", "--no-progress"] + [x for kv in LOOP for x in ("--set", kv)]
    assert main(["run", str(scene), "--out", str(tmp_path / "a"), *cli]) == 0
    env = dict(os.environ, PYTHONHASHSEED="4242")
    p = subprocess.run([sys.executable, "-m", "lsw", "run", str(scene), "--out", str(tmp_path / "b"), *cli],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    # trajectory.txt holds repr() floats: equal text = bit-identical poses
    assert (tmp_path / "a" / "trajectory.txt").read_text() == (tmp_path / "b" / "trajectory.txt").read_text()
    for ply in sorted((tmp_path / "a" / "submaps").glob("*.ply")):
        assert ply.read_bytes() == (tmp_path / "b" / "submaps" / ply.name).read_bytes(), ply.name


# ------------------------------------------------------------------ run.deterministic: the reduction kernels
# The deterministic kernels (lsw.kernels.deterministic) are exercised on the CPU with on_cpu=True: they must
# give the float-atomic results to float tolerance, the same bits on every launch, and (ordered partial sums)
# exactly the CPU atomics' bits.
@pytest.fixture
def det_on():
    from lsw.kernels.deterministic import set_deterministic
    set_deterministic(True, on_cpu=True)
    yield
    set_deterministic(False)


def _overlapping_scene(seed=3, n=80):
    from lsw.geometry import make_pose, so3_exp
    rng = np.random.default_rng(seed)
    params = dict(means=np.c_[rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n), rng.uniform(2.0, 3.0, n)],
                  log_scales=np.log(rng.uniform(0.05, 0.25, (n, 3))), quats=rng.normal(size=(n, 4)),
                  opacity_logits=rng.uniform(-1.0, 1.0, n), colors=rng.uniform(0.0, 1.0, (n, 3)))
    return params, make_pose(so3_exp(rng.normal(scale=0.05, size=3)), rng.normal(scale=0.05, size=3)), rng


def _render_grads(renderer, params, T_cw, rng_seed=0, w=48, h=40):
    """Gradients of every parameter and of the pose delta of a tracking-loss + SSIM objective."""
    dev = renderer.device
    from lsw.kernels import Camera, Gaussians, ssim_loss, tracking_loss
    rng = np.random.default_rng(rng_seed)
    g = Gaussians.from_numpy(**params, device=dev, requires_grad=True)
    pd = wp.array(np.array([0.01, -0.02, 0.01, 0.02, -0.01, 0.005], np.float32), dtype=float, device=dev,
                  requires_grad=True)
    cam = Camera(40.0, 41.0, 23.5, 19.5, w, h, T_cw)
    rgb = wp.array(rng.uniform(0, 1, (h, w, 3)).astype(np.float32), dtype=wp.vec3, device=dev)
    depth = wp.array(rng.uniform(1.5, 3.5, (h, w)).astype(np.float32), dtype=float, device=dev)
    loss = wp.zeros(1, dtype=float, device=dev, requires_grad=True)
    tape = wp.Tape()
    with tape:
        out = renderer(g, cam, (0.0, 0.0, 0.0), pose_delta=pd)
        tracking_loss(out, rgb, depth, None, 0.6, loss, scale=1.0 / (h * w))
        ssim_loss(out.color, rgb, loss, scale=0.2)
    tape.backward(loss)
    grads = {k: getattr(g, k).grad.numpy().copy() for k in params}
    grads["pose_delta"] = pd.grad.numpy().copy()
    grads["loss"] = loss.numpy().copy()
    return grads


def test_deterministic_adjoint_matches_atomics_and_repeats(request, device):
    """On the CPU (and with LSW_TEST_DEVICE=cuda:0 on a GPU, where it matters): the fixed-point adjoint and
    loss sums against the float atomics, and bit-identical over repeated launches."""
    from lsw.kernels import Renderer
    from lsw.kernels.deterministic import set_deterministic
    params, T_cw, _ = _overlapping_scene()
    ref = _render_grads(Renderer(device, tile_major=False), params, T_cw)
    set_deterministic(True, on_cpu=True)
    request.addfinalizer(lambda: set_deterministic(False))
    r = Renderer(device, tile_major=False, staged=False)    # the deterministic path takes the staged kernel
    a = _render_grads(r, params, T_cw)
    assert r._fixed is not None                             # the fixed-point adjoint ran
    b = _render_grads(r, params, T_cw)
    c = _render_grads(Renderer(device, tile_major=True), params, T_cw)    # also the deterministic adjoint
    more = [_render_grads(r, params, T_cw) for _ in range(3 if wp.get_device(device).is_cuda else 0)]
    for k in ref:
        assert np.all(np.isfinite(a[k])) and np.abs(ref[k]).max() > 0, k
        rel = np.linalg.norm(a[k] - ref[k]) / np.linalg.norm(ref[k])
        assert rel < 1e-5, f"{k}: relative difference {rel:.2e} to the float-atomic adjoint"
        assert all(np.array_equal(a[k], x[k]) for x in [b, *more]), f"{k}: not bit-identical"
        assert np.linalg.norm(c[k] - ref[k]) / np.linalg.norm(ref[k]) < 1e-5, k   # its forward: the exp walker
    assert not all(np.array_equal(a[k], ref[k]) for k in ("means", "colors")), "the fixed-point path did not run"


def test_ordered_pose_and_exposure_sums_equal_cpu_atomics(det_on):
    """The ordered partial sums add in the order the CPU atomics do: the same bits."""
    from lsw.kernels import project
    from lsw.kernels.deterministic import ordered_sum_kernel, set_deterministic
    from lsw.kernels.exposure import apply_exposure
    n = 1000                                                   # 4 chunks of POSE_CHUNK Gaussians
    r = np.random.default_rng(9)
    partial = wp.array((r.normal(size=12 * n) * 10.0 ** r.uniform(-6, 2, 12 * n)).astype(np.float32), dtype=float)
    touched = wp.array((r.uniform(size=n) > 0.2).astype(np.int32), dtype=int)
    chunks = (n + project.POSE_CHUNK - 1) // project.POSE_CHUNK
    atomic, ordered, sums = (wp.array(np.full(12, 0.5, np.float32), dtype=float), wp.array(np.full(12, 0.5, np.float32),
                             dtype=float), wp.zeros(12 * chunks, dtype=float))
    wp.launch(project.pose_reduce_kernel, dim=12 * chunks, inputs=[partial, touched, n, 0, atomic, atomic])
    wp.launch(project.pose_reduce_kernel, dim=12 * chunks, inputs=[partial, touched, n, 1, sums, ordered])
    wp.launch(ordered_sum_kernel, dim=12, inputs=[sums, chunks, 12], outputs=[ordered])
    assert np.array_equal(atomic.numpy(), ordered.numpy()) and np.abs(sums.numpy()).max() > 0

    def exposure_grad():
        color = wp.array(rng.uniform(0, 1, (64, 80, 3)).astype(np.float32), dtype=wp.vec3)
        p = wp.array(np.array([0.1, -0.05, 0.02, 0.01, 0.0, -0.02], np.float32), dtype=float, requires_grad=True)
        w = wp.array(np.random.default_rng(7).normal(size=(64, 80, 3)).astype(np.float32), dtype=wp.vec3)
        tape = wp.Tape()
        with tape:
            out = apply_exposure(color, p)
        tape.backward(grads={out: w})
        return p.grad.numpy().copy(), p

    rng = np.random.default_rng(11)
    e_det, p = exposure_grad()
    assert getattr(p, "_lsw_exposure_partials", None) is not None
    set_deterministic(False)
    rng = np.random.default_rng(11)
    e_ref, _ = exposure_grad()
    assert np.array_equal(e_det, e_ref) and np.abs(e_ref).max() > 0


@wp.kernel(enable_backward=False)
def _add_all_fixed(x: wp.array(dtype=float), acc: wp.array(dtype=wp.int64)):
    fixed_add(acc, 0, 2, x[wp.tid()])


def sum_fixed(x: np.ndarray) -> np.ndarray:
    """(1,) float32: the split fixed-point sum of x (launched in x's order, one thread each)."""
    xs = wp.array(np.asarray(x, np.float32), dtype=float, device="cpu")
    out = wp.zeros(1, dtype=float, device="cpu")
    acc = fixed_scratch(out, 1)
    wp.launch(_add_all_fixed, dim=xs.shape[0], inputs=[xs, acc], device="cpu")
    add_fixed_scalar(acc, out)
    return out.numpy()


@pytest.mark.parametrize("order_seed", [0, 1])
def test_fixed_point_sum_is_order_independent(order_seed):
    """Split fixed point: the same bits whatever the order, within 1e-7 relative of the float64 sum over
    magnitudes 1e-9..1e3; a non-finite contribution makes the value NaN."""
    rng = np.random.default_rng(42)
    x = (rng.normal(size=5000) * 10.0 ** rng.uniform(-9, 3, 5000)).astype(np.float32)
    base = sum_fixed(x)
    perm = np.random.default_rng(order_seed).permutation(x.size)
    assert sum_fixed(x[perm]).tobytes() == base.tobytes()
    exact = float(np.sum(x.astype(np.float64)))
    assert abs(float(base[0]) - exact) <= 1e-7 * max(abs(exact), np.abs(x).max())
    for v in (np.inf, np.nan, 1e13):
        bad = x.copy()
        bad[17] = v
        assert np.isnan(sum_fixed(bad)[0]), v
    assert np.isfinite(sum_fixed(x)[0])          # the flag word was cleared after the NaN read


def test_deterministic_loss_sums(det_on):
    """Loss values through the fixed-point sink: within float tolerance of the atomic sums, repeatable."""
    from lsw.kernels import isotropic_reg, l1_depth, l1_rgb
    from lsw.kernels.deterministic import set_deterministic
    rng = np.random.default_rng(2)
    a = wp.array(rng.uniform(0, 1, (50, 70, 3)).astype(np.float32), dtype=wp.vec3)
    b = wp.array(rng.uniform(0, 1, (50, 70, 3)).astype(np.float32), dtype=wp.vec3)
    da = wp.array(rng.uniform(0, 3, (50, 70)).astype(np.float32), dtype=float)
    db = wp.array(rng.uniform(0, 3, (50, 70)).astype(np.float32), dtype=float)
    ls = wp.array(rng.normal(-3, 0.5, (300, 3)).astype(np.float32), dtype=wp.vec3)

    def values():
        outs = []
        for fn, args in ((l1_rgb, (a, b)), (l1_depth, (da, db)), (isotropic_reg, (ls,))):
            out = wp.zeros(1, dtype=float)
            fn(*args, out, scale=1e-3)
            outs.append(out.numpy()[0])
        return np.array(outs)

    d1, d2 = values(), values()
    set_deterministic(False)
    ref = values()
    assert d1.tobytes() == d2.tobytes()
    np.testing.assert_allclose(d1, ref, rtol=1e-6)


def test_run_deterministic_config_key():
    from lsw.config import load_config
    from lsw.io.types import Intrinsics
    from lsw.kernels.deterministic import deterministic, set_deterministic
    from lsw.slam.system import SLAM
    assert load_config("synthetic").run.deterministic is False
    with pytest.raises(ValueError, match="run.deterministic"):
        load_config("synthetic", overrides=["run.deterministic=3"])
    cfg = load_config("synthetic", overrides=["run.deterministic=true", "loop.enabled=false"])
    try:
        slam = SLAM(cfg, Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48))
        assert deterministic("cuda:0") and not deterministic("cpu")      # CUDA launches only
        set_deterministic(False)
        slam.__setstate__(slam.__getstate__())                            # as a resumed checkpoint is restored
        assert deterministic("cuda:0")
    finally:
        set_deterministic(False)
