"""``lsw synth OUT``: write a synthetic RGB-D loop sequence (TUM layout) with exact ground truth."""
from __future__ import annotations

import time


def add_parser(subparsers):
    p = subparsers.add_parser(
        "synth", help="write a synthetic RGB-D loop sequence (TUM layout + ground truth mesh)",
        description="Ray cast a furnished, textured room along a looping camera path and write it in the TUM "
                    "RGB-D layout (rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt) with intrinsics.yaml, "
                    "mesh.ply and scene.yaml.")
    p.add_argument("out", metavar="OUT", help="output folder (must be empty or absent unless --overwrite)")
    p.add_argument("--size", choices=("tiny", "small", "bench"), default="small",
                   help="tiny: 64x48, 10 frames; small: 160x120, 60 frames, one loop (default); "
                        "bench: 640x480, 600 frames, two loops")
    p.add_argument("--seed", type=int, default=0, help="scene colours/clutter and sensor noise (default 0)")
    p.add_argument("--no-noise", dest="noise", action="store_false",
                   help="exact depth (no Kinect-like noise or holes) and noise-free colour")
    p.add_argument("--holes", action="store_true",
                   help="add Kinect-like missing-depth regions: drifting blobs, dark / specular-looking and far "
                        "surfaces, IR-shadow bands beside depth edges (off by default)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="sequence length other than the size's (the same camera path cut short or continued "
                        "periodically, e.g. --size small --frames 2000 for a long run)")
    p.add_argument("--device", default=None, help="Warp device for ray casting, e.g. cpu or cuda:0 (default: Warp's)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier sequence in OUT")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from lsw.io.console import progress as progress_display
    from lsw.io.synthetic import SIZES, generate_sequence

    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    cfg = SIZES[args.size]
    frames = cfg["frames"] if args.frames is None else args.frames
    bar = None

    def progress(done, total):
        nonlocal bar
        if bar is None:
            bar = progress_display(total, desc=f"synth {args.size}", unit="frame", leave=False)
        bar.update(done - bar.n)

    t0 = time.perf_counter()
    try:
        out = generate_sequence(args.out, size=args.size, seed=args.seed, noise=args.noise, device=args.device,
                                overwrite=args.overwrite, progress=progress, holes=args.holes, frames=args.frames)
    finally:
        if bar is not None:
            bar.close()
    print(f"wrote {frames} frames {cfg['width']}x{cfg['height']} ({args.size}, seed {args.seed}, "
          f"{'noisy' if args.noise else 'exact'} depth{' with holes' if args.holes else ''}) to {out} in "
          f"{time.perf_counter() - t0:.1f} s")
    return 0
