"""LPIPS-Alex v0.1 (lsw.eval.lpips) against the reference implementation: its example pairs and distances
computed by the ``lpips`` package with the same weights (scripts/lpips_reference_values.py, run in a
throwaway torch environment; the values are recorded here, the test needs no torch)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from lsw.eval import lpips as L

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT.parent / "shared" / "data" / "lpips-examples"

# /tmp/lpvenv/bin/python scripts/lpips_reference_values.py  (torch 2.13.0+cpu, lpips 0.1.4)
REFERENCE = {
    'noise_256': 0.185931,
    'scene_vs_noisy_256': 0.322796,
    'scene_vs_shifted_480x640': 0.104002,
    'scene_vs_blurred_480x640': 0.020520,
    'scene_vs_other_480x640': 0.591851,
}


def _reference_script():
    spec = importlib.util.spec_from_file_location("lpips_reference_values", ROOT / "scripts" /
                                                  "lpips_reference_values.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _read(name):
    import cv2

    path = EXAMPLES / name
    if not path.is_file():
        pytest.skip(f"{path} not present")
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


@pytest.fixture(scope="module")
def examples():
    return _read("ex_ref.png"), _read("ex_p0.png"), _read("ex_p1.png")


def test_reference_example_pairs(examples):
    ref, p0, p1 = examples
    assert L.lpips(ref, p0) == pytest.approx(0.722, abs=0.002)
    assert L.lpips(ref, p1) == pytest.approx(0.138, abs=0.002)


def test_matches_reference_package_on_large_images():
    pairs = _reference_script().make_pairs()
    assert set(pairs) == set(REFERENCE)
    got = L.lpips_batch([a for a, _ in pairs.values()], [b for _, b in pairs.values()])
    for (name, want), val in zip(REFERENCE.items(), got):
        assert val == pytest.approx(want, abs=1e-4), name


def test_warp_kernels_match_numpy_reference(examples):
    ref, p0, p1 = examples
    rng = np.random.default_rng(3)
    odd0 = rng.uniform(0, 1, (37, 45, 3)).astype(np.float32)   # odd size: padding, pooling floor
    odd1 = np.clip(odd0 + rng.normal(0, 0.1, odd0.shape), 0, 1).astype(np.float32)
    imgs0, imgs1 = [ref, ref, odd0, ref], [p0, p1, odd1, ref]
    want = L.lpips_batch(imgs0, imgs1, backend="numpy")
    model = L.LPIPS("cpu", backend="warp", batch_size=2)
    got = model.batch(imgs0, imgs1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert got[3] == 0.0 and want[3] == 0.0
    assert model(ref, p1) == pytest.approx(want[1], rel=1e-5)


def test_basic_properties(examples):
    ref, p0, p1 = examples
    assert L.lpips(ref, ref) == 0.0
    assert L.lpips(p0, ref) == pytest.approx(L.lpips(ref, p0), rel=1e-6)
    stack = L.lpips_batch(np.stack([ref, ref]), np.stack([p0, p1]))
    assert stack.shape == (2,) and stack[0] > stack[1] > 0.0
    # float64 input gives the float32 network the same values
    assert L.lpips(ref.astype(np.float64), p1.astype(np.float64)) == pytest.approx(stack[1], rel=1e-6)


@pytest.mark.parametrize("a, b, msg", [
    (np.zeros((64, 64, 3), np.float32), np.zeros((64, 60, 3), np.float32), "shapes differ"),
    (np.zeros((30, 64, 3), np.float32), np.zeros((30, 64, 3), np.float32), "at least 31x31"),
    (np.zeros((64, 64), np.float32), np.zeros((64, 64), np.float32), r"\(H, W, 3\)"),
    (np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8), "float"),
    (np.full((64, 64, 3), np.nan, np.float32), np.zeros((64, 64, 3), np.float32), "non-finite"),
])
def test_bad_input_is_refused(a, b, msg):
    with pytest.raises(ValueError, match=msg):
        L.lpips(a, b)


def test_weight_file_is_checked_and_never_unpickled(tmp_path):
    w = L.load_weights()
    assert sum(v.size for v in w.values()) == 2_470_848
    good = dict(w)
    bad_shape = dict(w, conv1_bias=np.zeros(7, np.float32))
    np.savez(tmp_path / "shape.npz", **bad_shape)
    with pytest.raises(ValueError, match="conv1_bias"):
        L.load_weights(tmp_path / "shape.npz")
    missing = {k: v for k, v in good.items() if k != "lin4_weight"}
    np.savez(tmp_path / "missing.npz", **missing)
    with pytest.raises(ValueError, match="lin4_weight"):
        L.load_weights(tmp_path / "missing.npz")
    np.savez(tmp_path / "pickled.npz", **dict(w, conv0_bias=np.array([{"x": 1}], dtype=object)))
    with pytest.raises(ValueError, match="cannot read|conv0_bias"):
        L.load_weights(tmp_path / "pickled.npz")
    with pytest.raises(FileNotFoundError):
        L.load_weights(tmp_path / "absent.npz")
