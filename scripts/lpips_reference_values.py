"""Reference LPIPS distances for tests/test_lpips.py, computed by the reference implementation (the
``lpips`` PyPI package, richzhang/PerceptualSimilarity) with lsw's AlexNet weights loaded into it.

Run it ONLY in a throwaway environment (lsw itself needs no torch):

    python -m venv /tmp/lpvenv && /tmp/lpvenv/bin/pip install torch==2.13.0 lpips numpy
    /tmp/lpvenv/bin/python scripts/lpips_reference_values.py

torchvision's pretrained AlexNet cannot be downloaded here (and a torchvision wheel matching a CPU torch
may not load), so ``lpips.LPIPS(net='alex', pretrained=True, pnet_rand=True)`` is built with a stand-in
``torchvision.models.alexnet`` whose ``features`` is torchvision's exact AlexNet layer stack
(conv 11/4 p2 → ReLU → maxpool 3/2 → conv 5 p2 → ReLU → maxpool → conv 3 p1 → ReLU → conv 3 p1 → ReLU →
conv 3 p1 → ReLU → maxpool), and the five convolutions' weights are loaded from
lsw/eval/data/lpips_alex_v0.1.npz. The v0.1 linear heads come from the lpips package's own
``weights/v0.1/alex.pth`` (pretrained=True); the script also prints how far lsw's heads are from them.
The pairs come from ``make_pairs()`` (NumPy only, fixed seed), which the test calls as well.
Prints the values as a Python dict to paste into the test.
"""
from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NPZ = ROOT / "lsw" / "eval" / "data" / "lpips_alex_v0.1.npz"
EXAMPLES = ROOT.parent / "shared" / "data" / "lpips-examples"


def _scene(rng, h, w):
    """A structured float32 image in [0, 1]: gradients, sinusoids, a few boxes and discs."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([xx / w, yy / h, 0.5 + 0.5 * np.sin(xx / 7.0) * np.cos(yy / 11.0)], axis=-1)
    for _ in range(12):
        y0, x0 = rng.integers(0, h - 8), rng.integers(0, w - 8)
        hh, ww = rng.integers(8, max(9, h // 3)), rng.integers(8, max(9, w // 3))
        img[y0:y0 + hh, x0:x0 + ww] = rng.uniform(0, 1, 3)
    for _ in range(6):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(4, min(h, w) / 5)
        img[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = rng.uniform(0, 1, 3)
    return np.clip(img, 0, 1).astype(np.float32)


def make_pairs() -> dict:
    """name -> (img0, img1), (H, W, 3) float32 in [0, 1], deterministic (seed 16)."""
    rng = np.random.default_rng(16)
    pairs = {}
    pairs["noise_256"] = (rng.uniform(0, 1, (256, 256, 3)).astype(np.float32),
                          rng.uniform(0, 1, (256, 256, 3)).astype(np.float32))
    a = _scene(rng, 256, 256)
    pairs["scene_vs_noisy_256"] = (a, np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1).astype(np.float32))
    b = _scene(rng, 480, 640)
    pairs["scene_vs_shifted_480x640"] = (b, np.roll(b, (2, 3), axis=(0, 1)) * np.float32(0.9))
    c = _scene(rng, 480, 640)
    blur = (c + np.roll(c, 1, 0) + np.roll(c, -1, 0) + np.roll(c, 1, 1) + np.roll(c, -1, 1)) / 5
    pairs["scene_vs_blurred_480x640"] = (c, blur.astype(np.float32))
    pairs["scene_vs_other_480x640"] = (c, b)
    return pairs


def _reference_model():
    import torch

    def features():
        nn = torch.nn
        return nn.Sequential(
            nn.Conv2d(3, 64, 11, stride=4, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
            nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
            nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2))

    tv = types.ModuleType("torchvision")
    tv.__version__ = "0.0-stand-in"
    tv.models = types.ModuleType("torchvision.models")
    tv.models.alexnet = lambda pretrained=False, weights=None, **kw: types.SimpleNamespace(features=features())
    sys.modules["torchvision"], sys.modules["torchvision.models"] = tv, tv.models
    import lpips

    model = lpips.LPIPS(net="alex", version="0.1", pretrained=True, pnet_rand=True, verbose=False).eval()
    with np.load(NPZ, allow_pickle=False) as z:
        w = {k: z[k] for k in z.files}
    convs = [m for s in (model.net.slice1, model.net.slice2, model.net.slice3, model.net.slice4,
                         model.net.slice5) for m in s if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 5
    with torch.no_grad():
        for i, conv in enumerate(convs):
            conv.weight.copy_(torch.from_numpy(w[f"conv{i}_weight"]))
            conv.bias.copy_(torch.from_numpy(w[f"conv{i}_bias"]))
        for i, lin in enumerate(model.lins):
            ref = lin.model[-1].weight.detach().numpy().reshape(-1)
            print(f"# lin{i}: max |lsw head - lpips package head| = {np.abs(ref - w[f'lin{i}_weight']).max():.3g}")
    return model


def main():
    import torch

    torch.set_num_threads(2)
    model = _reference_model()

    def dist(a, b):
        t = [torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None] for x in (a, b)]
        with torch.no_grad():
            return float(model(t[0], t[1], normalize=True).reshape(-1)[0])

    if EXAMPLES.is_dir():
        from PIL import Image

        def rd(n):
            return np.asarray(Image.open(EXAMPLES / n).convert("RGB"), dtype=np.float32) / 255.0

        ref = rd("ex_ref.png")
        print(f"# examples: ref-p0 {dist(ref, rd('ex_p0.png')):.6f}  ref-p1 {dist(ref, rd('ex_p1.png')):.6f}"
              "  (SOURCE.md: 0.722, 0.138)")
    print(f"# torch {torch.__version__}")
    print("REFERENCE = {")
    for name, (a, b) in make_pairs().items():
        print(f"    {name!r}: {dist(a, b):.6f},")
    print("}")


if __name__ == "__main__":
    main()
