"""``lsw eval`` with the paper's protocol on a real tiny run folder: refinement of the global map, metrics
on every training view and on held-out views, paper-style tables (one run, runs side by side), the
report, Ctrl-C leaving the folder as it was, and one-line errors for bad input."""
from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
from helpers import tiny_lsw_run



@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A real `lsw run` on the tiny synthetic scene (8 frames, few iterations): (scene, run folder)."""
    scene, out, _, _ = tiny_lsw_run(tmp_path_factory.mktemp("evalproto"))
    return scene, out


def _copy(run, dst):
    shutil.copytree(run, dst)
    return dst


def _snapshot(d):
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            for p in sorted(d.rglob("*"))}


def test_lsw_eval_refines_and_scores_every_view(tiny_run, tmp_path, capsys):
    from lsw.cli import main
    from lsw.io.ply import read_gaussians_ply
    scene, run = tiny_run
    d = _copy(run, tmp_path / "a")
    rc = main(["eval", str(d), "--dataset", str(scene), "--refine-iterations", "60", "--holdout-every", "4",
               "--voxel-size", "0.03", "--mesh-points", "4000", "--mesh-views", "3"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "LPIPS (refined global map)" in printed and "eval.md" in printed
    ev = json.loads((d / "metrics.json").read_text())["eval"]
    # every frame but the held-out ones (rows 3 and 7) trained and scored; those two scored as novel views
    rg, nv = ev["render_global"], ev["render_novel"]
    assert [r["row"] for r in rg["per_view"]] == [0, 1, 2, 4, 5, 6]
    assert [r["row"] for r in nv["per_view"]] == [3, 7] and "stride split: every 4-th frame" in nv["source"]
    assert ev["refine"]["train_views"] == 6 and ev["refine"]["iterations"] == 60
    for r in rg["per_view"] + nv["per_view"]:
        assert 0.0 < r["lpips"] < 1.0 and 0.0 < r["ssim"] <= 1.0 and np.isfinite(r["psnr"])
    assert rg["psnr"] > nv["psnr"] - 10 and rg["psnr"] > 18
    g = read_gaussians_ply(d / "global_map.ply")
    assert len(g["means"]) == ev["global_map"]["gaussians"] == ev["refine"]["gaussians_final"]
    assert ev["global_map"]["refined"]
    # paper-style table, markdown + JSON
    tab = json.loads((d / "eval.json").read_text())
    assert tab["psnr"] == pytest.approx(rg["psnr"]) and tab["lpips"] == pytest.approx(rg["lpips"])
    assert tab["nvs_psnr"] == pytest.approx(nv["psnr"]) and tab["ate_rmse_cm"] == pytest.approx(
        100 * ev["trajectory"]["ate"]["rmse"])
    md = (d / "eval.md").read_text()
    assert "PSNR [dB]" in md and "NVS LPIPS" in md and "held-out" in md
    assert f"{rg['psnr']:.2f}" in md and f"{nv['lpips']:.3f}" in md
    # report: refined renders next to the inputs, the per-view PSNR/LPIPS figure
    text = (d / "report.html").read_text()
    assert "refined global map" in text and "Rendering on every view" in text
    assert (d / "report_view_metrics.png").stat().st_size > 1000
    assert not list(d.glob(".lsw-eval-*"))


def test_lsw_eval_sets_runs_side_by_side(tiny_run, tmp_path, capsys):
    from lsw.cli import main
    scene, run = tiny_run
    a, b = _copy(run, tmp_path / "runA"), _copy(run, tmp_path / "runB")
    table = tmp_path / "side.md"
    assert main(["eval", str(a), str(b), "--dataset", str(scene), "--refine-iterations", "0", "--no-mesh",
                 "--no-report", "--no-lpips", "--table", str(table)]) == 0
    printed = capsys.readouterr().out
    lines = [ln for ln in table.read_text().splitlines() if ln.startswith("| ")]
    assert len(lines) == 3 and str(a) in lines[1] and str(b) in lines[2]
    assert lines[1].split("|")[2:] == lines[2].split("|")[2:]          # the same run twice: same numbers
    assert "LPIPS" not in lines[0] and "PSNR" in lines[0] and lines[1] in printed
    ev = json.loads((a / "metrics.json").read_text())["eval"]
    assert "refine" not in ev and not ev["global_map"]["refined"] and ev["render_global"]["n"] == 8


def test_ctrl_c_during_refinement_leaves_the_run_folder_as_it_was(tiny_run, tmp_path):
    from lsw.eval.run_eval import evaluate_run
    scene, run = tiny_run
    d = _copy(run, tmp_path / "c")
    before = _snapshot(d)

    def interrupt(it, n):
        if it == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate_run(d, dataset=scene, refine_iterations=50, voxel_size=0.03, mesh_points=2000, mesh_views=3,
                     refine_callback=interrupt)
    assert _snapshot(d) == before


def test_bad_input_gives_one_line_errors(tiny_run, tmp_path, capsys):
    from lsw.cli import main
    scene, run = tiny_run
    # no submaps
    d = tmp_path / "nomap"
    d.mkdir()
    for name in ("trajectory.txt", "metrics.json", "config.yaml"):
        shutil.copy(run / name, d / name)
    assert main(["eval", str(d), "--dataset", str(scene)]) == 1
    err = capsys.readouterr().err.strip()
    assert "submap_NNN.ply" in err and "\n" not in err
    # missing dataset (given, and recorded in metrics.json but gone)
    e = _copy(run, tmp_path / "nodata")
    assert main(["eval", str(e), "--dataset", str(tmp_path / "gone")]) == 1
    err = capsys.readouterr().err.strip()
    assert "no such folder" in err and "\n" not in err
    m = json.loads((e / "metrics.json").read_text())
    m["dataset_path"] = str(tmp_path / "moved")
    (e / "metrics.json").write_text(json.dumps(m))
    assert main(["eval", str(e)]) == 1
    err = capsys.readouterr().err.strip()
    assert "moved" in err and "--dataset" in err and "\n" not in err
    # a reference mesh that does not load: fails before any refinement, folder untouched
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 99\nend_header\n1 2\n")
    before = _snapshot(e)
    assert main(["eval", str(e), "--dataset", str(scene), "--gt-mesh", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert "bad.ply" in err and "\n" not in err
    assert _snapshot(e) == before
    assert main(["eval", str(e), "--dataset", str(scene), "--holdout-every", "1"]) == 1
    assert "--holdout-every" in capsys.readouterr().err


def test_pose_alignment_recovers_a_rigid_motion_on_a_straight_path():
    from lsw.eval.metrics import ate, pose_alignment
    from lsw.geometry import make_pose, so3_exp
    rng = np.random.default_rng(3)
    est = np.stack([make_pose(so3_exp(rng.normal(scale=0.2, size=3)), [0.1 * k, 0.0, 0.0]) for k in range(6)])
    T = make_pose(so3_exp([0.3, -1.1, 0.7]), [2.0, -1.0, 0.5])
    gt = T @ est
    np.testing.assert_allclose(pose_alignment(est, gt), T, atol=1e-9)
    np.testing.assert_allclose(pose_alignment(est[:1], gt[:1]), T, atol=1e-9)    # one pose suffices
    # positions alone leave the rotation about the (straight) path free: the ATE alignment cannot be relied on
    assert ate(est, gt)["rmse"] < 1e-9
    with pytest.raises(ValueError, match="same non-zero"):
        pose_alignment(est[:2], gt[:3])


def test_scannetpp_test_split_is_scored_at_aligned_poses(tiny_run, tmp_path):
    """The ScanNet++ test frames are the novel views: their ground-truth poses are brought into the
    estimate's frame by the inverse alignment, their images preprocessed as the run did."""
    import cv2

    from lsw.config import load_config
    from lsw.eval.run_eval import _novel_views
    from lsw.geometry import make_pose, so3_exp
    from lsw.io.datasets import open_dataset
    scene, run = tiny_run
    src = open_dataset(scene, max_frames=5)
    dslr = tmp_path / "pp" / "dslr"
    for sub in ("undistorted_images", "undistorted_depths", "nerfstudio"):
        (dslr / sub).mkdir(parents=True)
    P = np.diag([1.0, -1.0, -1.0, 1.0])
    frames = []
    for i in range(len(src)):
        f = src[i]
        name = f"DSC{i:05d}.JPG"
        ok, buf = cv2.imencode(".png", cv2.cvtColor((np.asarray(f.rgb) * 255).round().astype(np.uint8),
                                                    cv2.COLOR_RGB2BGR))
        (dslr / "undistorted_images" / name).write_bytes(buf.tobytes())
        cv2.imwrite(str(dslr / "undistorted_depths" / f"DSC{i:05d}.png"),
                    (np.asarray(f.depth) * 1000).astype(np.uint16))
        frames.append({"file_path": name, "transform_matrix": (P @ f.c2w_gt @ P.T).tolist()})
    K = src.intrinsics
    meta = {"fl_x": K.fx, "fl_y": K.fy, "cx": K.cx, "cy": K.cy, "w": K.width, "h": K.height,
            "frames": frames[:3], "test_frames": frames[3:]}
    (dslr / "nerfstudio" / "transforms_undistorted.json").write_text(json.dumps(meta))
    ds = open_dataset(tmp_path / "pp")
    assert ds.kind == "scannetpp" and len(ds) == 3
    cfg = load_config(run / "config.yaml")
    T = make_pose(so3_exp([0.1, 0.2, -0.3]), [0.5, 0.0, -0.2])
    source, views = _novel_views(ds, cfg, None, {}, [], 0, T)
    views = list(views)
    assert "ScanNet++ test split, 2 frames" in source and [v[0] for v in views] == [0, 1]
    for k, (_, rgb, depth, c2w) in enumerate(views):
        np.testing.assert_allclose(T @ c2w, src[3 + k].c2w_gt, atol=1e-9)
        assert rgb.shape == (K.height, K.width, 3) and np.abs(depth - src[3 + k].depth).max() < 1e-3
    assert _novel_views(ds, cfg, None, {}, [], 0, None) == (None, None)     # no alignment: skipped


def test_bench_eval_script_on_a_tiny_run(tiny_run, tmp_path):
    """scripts/bench_eval.py on an existing tiny run (no child processes): the JSON holds the measured
    figures and each target with its verdict. Structure only: a tiny CPU run says nothing about speed."""
    import importlib.util
    from pathlib import Path
    scene, run = tiny_run
    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_eval.py"
    spec = importlib.util.spec_from_file_location("bench_eval", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "bench.json"
    assert mod.main(["--device", "cpu", "--size", "tiny", "--scene", str(scene), "--run-dir", str(run),
                     "--iterations", "10", "--voxel-size", "0.03", "--no-mesh", "--no-lpips",
                     "--work", str(tmp_path / "work"), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["views_evaluated"] == 8 and d["all_view_eval"]["views"] == 8 and d["refine_iterations"] == 10
    assert d["refined_psnr"] > 0 and d["run_keyframe_psnr_per_submap"] > 0 and d["all_view_eval_s"] > 0
    t = d["targets"]
    assert t["refine_s_30k"]["scaled"] and t["refine_s_30k"]["value"] == pytest.approx(3000 * d["refine_s"])
    assert t["refined_psnr_ge_keyframe_psnr"]["met"] == (d["refined_psnr"] >= d["run_keyframe_psnr_per_submap"])
    assert not (run / "eval.json").exists()          # the run folder itself is left alone


def test_ms_ssim_definition():
    """pytorch_msssim's MS-SSIM: its finest-scale SSIM is scikit-image's (valid Gaussian filtering, the same
    window); 1 for equal images, lower with noise; odd sizes take the padded pooling; > 160 px needed."""
    from lsw.eval.metrics import _ssim_cs, ms_ssim, ssim
    rng = np.random.default_rng(0)
    a = rng.random((171, 203, 3))
    b = np.clip(a + 0.05 * rng.normal(size=a.shape), 0, 1)
    c = np.clip(a + 0.2 * rng.normal(size=a.shape), 0, 1)
    w = np.exp(-((np.arange(11) - 5.0) ** 2) / 4.5)
    s0, _ = _ssim_cs(np.moveaxis(a, -1, 0), np.moveaxis(b, -1, 0), w / w.sum(), 1e-4, 9e-4)
    assert s0.mean() == pytest.approx(ssim(a, b), abs=1e-12)
    assert ms_ssim(a, a) == pytest.approx(1.0)
    assert 1.0 > ms_ssim(a, b) > ms_ssim(a, c) > 0.0
    with pytest.raises(ValueError, match="160"):
        ms_ssim(a[:160], b[:160])


def test_render_metrics_scores_every_view():
    from lsw.eval.views import render_metrics, summarise
    from lsw.io.types import Intrinsics
    from lsw.kernels import Gaussians
    rng = np.random.default_rng(1)
    n = 300
    means = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(2, 3, n)]
    g = Gaussians.from_numpy(means, np.full((n, 3), np.log(0.08)), np.tile([1.0, 0, 0, 0], (n, 1)), np.full(n, 2.0),
                             rng.random((n, 3)))
    intr = Intrinsics(150.0, 150.0, 99.5, 84.5, 200, 170)
    views = [(k, np.full((170, 200, 3), 0.5, np.float32), np.full((170, 200), 2.5, np.float32), np.eye(4))
             for k in (3, 9)]
    rows, kept, t = render_metrics(g, intr, views, lpips=False, keep={9})
    assert [r["row"] for r in rows] == [3, 9] and [k["row"] for k in kept] == [9]
    assert all(0 < r["ms_ssim"] < 1 and np.isfinite(r["psnr"]) and 0 < r["depth_l1"] for r in rows)
    assert rows[0]["psnr"] == pytest.approx(rows[1]["psnr"])          # the same view twice
    s = summarise(rows)
    assert s["n"] == 2 and "lpips" not in s and s["ms_ssim"] == pytest.approx(rows[0]["ms_ssim"])
    assert t["metrics"] > 0
