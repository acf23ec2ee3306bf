"""Keyframe mapping through the step harness: eager / capacity / graph agree, overflow recovery, early stop
on a loss plateau, keyframe selection (CPU, tiny scenes)."""
from __future__ import annotations

import numpy as np
import pytest

import lsw.kernels.rasterize as render_mod
from lsw.config import load_config
from lsw.geometry import invert_pose, make_pose, so3_exp
from lsw.io.types import Intrinsics
from lsw.slam.frontend.mapping import Mapper, is_keyframe

from helpers import tiny_capacity_at_begin

_INTR = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)


def _scene(rng, n=1500):
    """A textured wall (z≈2) and a box in front of it (z≈1.3)."""
    wall = np.stack([rng.uniform(-1.6, 1.6, n), rng.uniform(-1.2, 1.2, n), 2.0 + 0.02 * rng.normal(size=n)], 1)
    m = n // 3
    box = np.stack([rng.uniform(-0.4, 0.2, m), rng.uniform(-0.3, 0.3, m), rng.uniform(1.2, 1.4, m)], 1)
    means = np.concatenate([wall, box]).astype(np.float32)
    k = len(means)
    colors = rng.uniform(0, 1, (k, 3)).astype(np.float32)
    return dict(means=means, log_scales=np.full((k, 3), np.log(0.05), np.float32),
                quats=np.tile(np.array([1, 0, 0, 0], np.float32), (k, 1)),
                opacity_logits=np.full(k, 2.0, np.float32), colors=colors)


def _setup(device, rng, n_kf=2):
    """(truth params, a Submap with n_kf keyframes rendered from the truth)."""
    from lsw.kernels import Camera, Gaussians
    from lsw.kernels.rasterize import render
    from lsw.slam.submap import Submap
    params = _scene(rng)
    truth = Gaussians.from_numpy(**params, device=device)
    poses = [make_pose(so3_exp(np.array([0.0, 0.03 * k, 0.0])), np.array([0.05 * k, 0.0, 0.0])) for k in range(n_kf)]
    sub = Submap(id=0, gaussians=None)
    for k, c2w in enumerate(poses):
        out = render(truth, Camera(_INTR.fx, _INTR.fy, _INTR.cx, _INTR.cy, 64, 48, invert_pose(c2w)))
        a = out.alpha.numpy()
        sub.add_keyframe(k, c2w, out.color.numpy().astype(np.float32),
                         np.where(a > 0.5, out.depth.numpy() / np.maximum(a, 1e-6), 0.0).astype(np.float32))
    return params, sub


def _optimise(device, mapper, params, sub, iterations, perturb=0.1):
    from lsw.kernels import Gaussians
    start = {k: v.copy() for k, v in params.items()}
    start["colors"] = np.clip(start["colors"] + perturb, 0, 1).astype(np.float32)
    g = Gaussians.from_numpy(**start, device=device, requires_grad=True)
    loss = mapper.optimise(g, sub, iterations)
    return g.numpy(), loss


def test_mapping_harness_modes_match_eager_and_recover_from_overflow(device, rng, monkeypatch):
    """The same MappingStep through the harness: fixed capacity and captured (APIC on the CPU) update the
    Gaussians as the eager path does; a capacity overflow is detected at the next status read, the harness
    raises the capacity and the update finishes with it."""
    monkeypatch.setattr(render_mod, "_MAX_CPU_PARTS", 1)   # as a captured render: one host thread
    cfg = load_config("tum-paper", overrides=["mapping.newest_fraction=0.4"]).mapping
    params, sub = _setup(device, rng)
    runs = {}
    for mode in ("eager", "capacity", "graph"):
        m = Mapper(cfg, _INTR, device, seed=3, mode=mode)
        runs[mode] = (*_optimise(device, m, params, sub, 7), m)
    ge, le, me = runs["eager"]
    assert np.isfinite(le) and me.mode == "eager" and me.harness.fixed is None
    for mode in ("capacity", "graph"):
        g, loss, m = runs[mode]
        assert abs(loss - le) <= 1e-5 * abs(le), mode
        for key in ge:
            assert np.abs(ge[key] - g[key]).max() < 1e-6, (mode, key)
        assert m.n_overflows == 0 and m.harness.capacity >= m._max_count > 0
    assert runs["graph"][2].mode == "graph" and runs["graph"][2].n_captures == 1
    assert np.abs(ge["colors"] - np.clip(params["colors"] + 0.1, 0, 1)).max() > 1e-4   # the update did something
    # a far too small capacity: seen at the next status read, raised; the update goes on with it
    mc = runs["capacity"][2]
    tiny_capacity_at_begin(monkeypatch)
    mc.CHECK_EVERY = 2
    g, loss = _optimise(device, mc, params, sub, 7)
    assert np.isfinite(loss) and mc.n_overflows == 1 and mc.harness.capacity >= mc._max_count > 16
    assert mc.last_iterations == 7
    # a non-finite parameter fails as the eager path does
    bad = dict(params, means=params["means"].copy())
    bad["means"][0] = np.nan
    for mode in ("eager", "capacity"):
        with pytest.raises(ValueError):
            _optimise(device, Mapper(cfg, _INTR, device, seed=3, mode=mode), bad, sub, 3)


_FROZEN = ["mapping.lr_means=1e-9", "mapping.lr_log_scales=1e-9", "mapping.lr_quats=1e-9",
           "mapping.lr_opacity=1e-9", "mapping.lr_colors=1e-9"]     # nothing moves: a converged map


def test_mapping_early_stop_on_plateau(device):
    """early_stop_window N: a converged map stops after 2N iterations, one that improves runs its budget;
    off (the default) runs the whole budget. With two keyframes the plateau of the newest-keyframe phase
    moves on to the drawn keyframes (the same draws: the mapper's RNG is left as without the early stop)."""
    base = ["mapping.newest_fraction=0.5"]
    on = ["mapping.early_stop_window=4", "mapping.early_stop_rel=0.01"]
    from lsw.config import MappingConfig
    assert MappingConfig().early_stop_window == 0                 # off by default (and in the paper presets)
    cfg_off = load_config("tum-paper", overrides=base).mapping
    assert cfg_off.early_stop_window == 0
    params, sub = _setup(device, np.random.default_rng(7), n_kf=1)
    for extra, perturb, want in (([], 0.0, 40), (_FROZEN, 0.0, 40), (on + _FROZEN, 0.0, 8), (on, 0.3, 40)):
        m = Mapper(load_config("tum-paper", overrides=base + extra).mapping, _INTR, device, seed=3)
        _optimise(device, m, params, sub, 40, perturb=perturb)
        assert m.last_iterations == want, (extra, perturb)
    params2, sub2 = _setup(device, np.random.default_rng(7), n_kf=2)
    runs = {}
    for name, extra in (("off", _FROZEN), ("on", on + _FROZEN)):
        m = Mapper(load_config("tum-paper", overrides=base + extra).mapping, _INTR, device, seed=3)
        _optimise(device, m, params2, sub2, 40, perturb=0.0)
        runs[name] = (m.last_iterations, m._step.schedule_host.copy(), m.rng.integers(1 << 30))
    (n_off, s_off, r_off), (n_on, s_on, r_on) = runs["off"], runs["on"]
    assert n_off == 40 and 16 <= n_on < 40 and r_on == r_off       # the RNG drew the same numbers
    assert np.all(s_on[:8] == 1) and np.array_equal(s_on[8:28], s_off[20:40])   # newest phase cut at 8


def test_mapping_early_stop_modes_agree(device, rng, monkeypatch):
    """The early stop reads the loss history at the status checks: capacity / graph stop where eager does."""
    monkeypatch.setattr(render_mod, "_MAX_CPU_PARTS", 1)
    cfg = load_config("tum-paper", overrides=["mapping.early_stop_window=3", "mapping.early_stop_rel=0.05"]).mapping
    params, sub = _setup(device, rng)
    out = {}
    for mode in ("eager", "capacity", "graph"):
        m = Mapper(cfg, _INTR, device, seed=3, mode=mode)
        g, loss = _optimise(device, m, params, sub, 30, perturb=0.02)
        out[mode] = (m.last_iterations, g, loss)
    n, ge, le = out["eager"]
    assert n < 30
    for mode in ("capacity", "graph"):
        assert out[mode][0] == n and abs(out[mode][2] - le) <= 1e-5 * abs(le)
        assert max(np.abs(out[mode][1][k] - ge[k]).max() for k in ge) < 1e-6


def test_is_keyframe_every_and_motion():
    every = load_config("tum-paper", overrides=["mapping.keyframe_every=3"]).mapping
    assert [is_keyframe(j, np.eye(4), None if j == 0 else np.eye(4), j % 3 or 3, every) for j in range(7)] == \
        [True, False, False, True, False, False, True]
    motion = load_config("tum-paper", overrides=["mapping.keyframe_selection=motion", "mapping.keyframe_every=10",
                                           "mapping.keyframe_translation=0.05",
                                           "mapping.keyframe_rotation_deg=5"]).mapping
    last = make_pose(so3_exp([0.0, 0.2, 0.0]), [1.0, 0.0, 0.0])
    near = make_pose(so3_exp([0.0, 0.2 + np.radians(4.0), 0.0]), [1.04, 0.0, 0.0])
    assert is_keyframe(0, np.eye(4), None, 0, motion)                               # first frame
    assert not is_keyframe(5, near, last, 5, motion)                                # 4 cm, 4°: not yet
    assert is_keyframe(5, make_pose(last[:3, :3], [1.06, 0.0, 0.0]), last, 5, motion)   # 6 cm
    assert is_keyframe(5, make_pose(so3_exp([np.radians(6.0), 0.2, 0.0]), [1.0, 0.0, 0.0]), last, 5, motion)
    assert is_keyframe(10, near, last, 10, motion)                                  # keyframe_every frames
    assert is_keyframe(5, np.full((4, 4), np.nan), last, 5, motion)                 # lost: map it
    assert not is_keyframe(3, last, last, 3, motion)


def test_gaussians_append_and_take_on_the_device(device, rng):
    """The mapper's expansion and pruning move rows on the device: append_numpy keeps the old rows bit for bit
    and appends the new ones as from_numpy would; take gathers rows in the given order; bad input is refused."""
    from lsw.kernels import Gaussians

    def host(n):
        return {"means": rng.normal(size=(n, 3)), "log_scales": rng.normal(size=(n, 3)), "quats": rng.normal(size=(n, 4)),
                "opacity_logits": rng.normal(size=n), "colors": rng.random((n, 3))}

    a, b = host(7), host(5)
    g = Gaussians.from_numpy(**a, device=device)
    both = g.append_numpy(b, requires_grad=True)
    ref = Gaussians.from_numpy(**{k: np.concatenate([a[k], b[k]]) for k in a}, device=device).numpy()
    got = both.numpy()
    assert len(both) == 12 and all(np.array_equal(got[k], ref[k]) for k in ref)
    assert both.means.grad is not None and not np.any(both.means.grad.numpy())
    assert len(g.append_numpy(host(0))) == 7 and len(Gaussians.from_numpy(**host(0), device=device).append_numpy(b)) == 5
    rows = np.array([11, 0, 3, 3])
    took = both.take(rows, requires_grad=True).numpy()
    assert all(np.array_equal(took[k], ref[k][rows]) for k in ref)
    assert len(both.take(np.zeros(0, int))) == 0
    with pytest.raises(ValueError, match="row indices"):
        both.take(np.array([12]))
    bad = host(2)
    bad["colors"][1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        g.append_numpy(bad)


def test_mapper_device_neighbour_search_gives_the_kdtree_gaussians(device, rng):
    """mapping.neighbour_search grid (Warp hash grids over the submap's device means) and kdtree (SciPy on the
    host) expand a submap into the same Gaussians, bit for bit: a fresh submap, then a keyframe over it."""
    from lsw.slam.submap import Submap
    params, sub = _setup(device, rng, n_kf=2)
    runs = {}
    for how in ("kdtree", "grid"):
        cfg = load_config("tum-paper", overrides=[f"mapping.neighbour_search={how}", "mapping.iterations=0",
                                                  "mapping.new_submap_iterations=0"]).mapping
        m = Mapper(cfg, _INTR, device, seed=5)
        assert (m._neighbours() is None) == (how == "kdtree")
        s = Submap(id=0)
        for k in range(2):
            m.add_keyframe(s, k, sub.keyframe_rgb[k], sub.keyframe_depth[k], sub.keyframe_c2w[k])
        runs[how] = s.host_gaussians()
    assert len(runs["kdtree"]["means"]) > 100
    for key, ref in runs["kdtree"].items():
        np.testing.assert_array_equal(runs["grid"][key], ref, err_msg=key)


def test_neighbour_search_auto_is_the_grid_on_cuda_only():
    from lsw.config import MappingConfig
    assert MappingConfig().neighbour_search == "auto"
    assert Mapper(MappingConfig(), _INTR, "cpu")._neighbours() is None
    with pytest.raises(ValueError):
        load_config("tum", overrides=["mapping.neighbour_search=octree"])
