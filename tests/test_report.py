"""Run report (self-contained HTML + PNGs) and ``lsw eval`` on a real tiny run folder."""
from __future__ import annotations

import json
import re
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import tiny_lsw_run

from lsw.geometry import make_pose, so3_exp


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A real `lsw run` on the tiny synthetic scene (8 frames, few iterations): (scene, out, slam, gts)."""
    return tiny_lsw_run(tmp_path_factory.mktemp("report"))


def _check_self_contained(text: str):
    assert text.startswith("<!DOCTYPE html>")
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", text, re.I)
    assert "<script" not in text.lower() and "<link" not in text.lower()
    assert "@import" not in text


def test_report_with_slam_object(tiny_run):
    from lsw.eval.report import write_report
    scene, out, slam, gts = tiny_run
    p = write_report(out, slam=slam, gt_c2w=gts)
    text = p.read_text()
    _check_self_contained(text)
    m = json.loads((out / "metrics.json").read_text())
    # the metrics table carries the run's numbers
    assert f"{m['ate']['rmse'] * 100:.2f} cm" in text
    assert f"{m['keyframe_render']['psnr']:.2f} dB" in text
    assert "Loop closure" in text and "Timings per stage" in text and "tracking (per frame)" in text
    imgs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(imgs) >= 4          # trajectory, ATE over time, views, timings
    import base64
    assert all(base64.b64decode(s)[:8] == b"\x89PNG\r\n\x1a\n" for s in imgs)
    for name in ("report_trajectory.png", "report_ate.png", "report_views.png", "report_timing.png"):
        assert (out / name).stat().st_size > 1000, name
    # the ground truth was stored next to the trajectory; loop info merged into metrics.json
    from lsw.io.trajectory import read_tum_trajectory
    _, gt = read_tum_trajectory(out / "trajectory_gt.txt")
    np.testing.assert_allclose(gt[:, :3, 3], np.stack(gts)[:, :3, 3], atol=1e-9)
    assert m["loop_edges"] == [] and m["frames"] == 8


def test_report_from_files_with_loop_edges(tiny_run, tmp_path):
    from lsw.eval.report import loop_info_from_slam, update_metrics, write_report
    from lsw.slam.loop.closer import LoopCandidate, LoopClosureReport, LoopEdgeRecord
    _, out, _, _ = tiny_run
    d = tmp_path / "copy"
    d.mkdir()
    for name in ("metrics.json", "trajectory.txt"):
        shutil.copy(out / name, d / name)
    T = make_pose(so3_exp([0.0, 0.0, np.radians(3.0)]), [0.04, 0.0, 0.03])
    fake = SimpleNamespace(
        loop_closer=SimpleNamespace(loop_edges=[LoopEdgeRecord(P=0, Q=0, T_PQ=T, information=np.eye(6),
                                                               residual=0.0123, kept=False)]),
        loop_reports=[LoopClosureReport(submap_id=0, seconds={"detect": 0.25, "register": 1.5},
                                        candidates=[LoopCandidate(0, 0, 0.81, 0.5, overlap=0.33,
                                                                  accepted=True, registered=True)])])
    info = loop_info_from_slam(fake)
    assert info["loop_edges"][0]["translation_m"] == pytest.approx(0.05)
    assert info["loop_edges"][0]["rotation_deg"] == pytest.approx(3.0)
    update_metrics(d, info)
    text = write_report(d).read_text()
    _check_self_contained(text)
    assert "loop register" in text and "1.50" in text            # timing row of the loop stage
    assert "0.0123" in text and "5.00" in text and '">no</td>' in text   # edge row: residual, |t| cm, not kept
    assert "1 loop candidates, 1 passed the overlap test, 1 registered" in text
    assert "No ground truth available" in text and "No views" in text
    assert (d / "report_trajectory.png").is_file() and not (d / "report_views.png").exists()
    with pytest.raises(FileNotFoundError, match="no such folder"):
        write_report(tmp_path / "missing")


def test_lsw_eval_on_run_folder(tiny_run, capsys):
    from lsw.cli import main
    scene, out, _, _ = tiny_run
    before = json.loads((out / "metrics.json").read_text())
    rc = main(["eval", str(out), "--dataset", str(scene), "--mesh-points", "5000", "--refine-iterations", "20",
               "--voxel-size", "0.03", "--mesh-views", "3", "--no-lpips"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "ATE RMSE (rigid)" in printed and "F1" in printed and "PSNR" in printed
    m = json.loads((out / "metrics.json").read_text())
    ev = m["eval"]
    assert m["frames"] == before["frames"] and m["ate"] == before["ate"]      # run keys kept
    # same trajectory, same ground truth, same (rigid) alignment as the run's own ATE
    assert ev["trajectory"]["ate"]["rmse"] == pytest.approx(before["ate"]["rmse"], abs=1e-6)
    assert ev["trajectory"]["matched_frames"] == 8 and ev["trajectory"]["rpe"]["n"] == 7
    # keyframes re-rendered from the saved submaps match the run's own evaluation
    assert ev["render_submaps"]["n"] == before["keyframes"]
    assert ev["render_submaps"]["psnr"] == pytest.approx(before["keyframe_render"]["psnr"], abs=0.05)
    assert ev["render_submaps"]["depth_l1"] == pytest.approx(before["keyframe_render"]["depth_l1"], abs=1e-3)
    assert ev["render_global"]["psnr"] > 12 and ev["refine"]["iterations"] == 20 and ev["render_global"]["n"] == 8
    rec = ev["reconstruction"]
    assert 0.0 <= rec["f1"] <= 1.0 and 0 < rec["accuracy"] < 0.5
    assert rec["culled_to_views"]["reference_culled_to_views"]
    assert 0.0 < rec["culled_to_views"]["f1"] <= 1.0 and rec["depth_l1_views"] >= 1 and rec["depth_l1"] < 0.5
    assert ev["mesh"]["faces"] > 100
    from lsw.io.mesh import read_mesh
    from lsw.io.ply import read_gaussians_ply
    assert len(read_mesh(out / "mesh.ply").faces) == ev["mesh"]["faces"]
    assert len(read_gaussians_ply(out / "global_map.ply")["means"]) == ev["global_map"]["gaussians"]
    text = (out / "report.html").read_text()
    _check_self_contained(text)
    assert "F1" in text and f"{rec['f1']:.3f}" in text and "Rendered vs input views" in text
    assert "refined global map" in text


def test_lsw_eval_bad_input(tmp_path, capsys):
    from lsw.cli import main
    assert main(["eval", str(tmp_path / "nope")]) == 1
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["eval", str(tmp_path / "empty")]) == 1
    assert "trajectory.txt" in capsys.readouterr().err


def test_lsw_eval_without_keyframe_records(tiny_run, tmp_path):
    """A run folder whose metrics.json lacks the per-frame/per-keyframe records: keyframes every
    mapping.keyframe_every frames (config.yaml), rendered from the merged global map."""
    from lsw.cli import main
    scene, out, _, _ = tiny_run
    d = tmp_path / "bare"
    shutil.copytree(out / "submaps", d / "submaps")
    for name in ("trajectory.txt", "config.yaml"):
        shutil.copy(out / name, d / name)
    (d / "metrics.json").write_text(json.dumps({"frames": 8}))
    assert main(["eval", str(d), "--dataset", str(scene), "--no-mesh", "--no-report", "--refine-iterations", "0",
                 "--no-lpips"]) == 0
    ev = json.loads((d / "metrics.json").read_text())["eval"]
    assert "render_submaps" not in ev and ev["render_global"]["n"] == 8      # every frame, from the global map
    assert [r["row"] for r in ev["render_global"]["per_view"]] == list(range(8))
    assert "mesh" not in ev and not (d / "report.html").exists()


def test_cull_points_to_views():
    from lsw.eval.run_eval import cull_points_to_views
    from lsw.io.types import Intrinsics
    intr = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    pts = np.array([[0.0, 0.0, 1.0],      # in view, in front of the depth (2 m)
                    [0.0, 0.0, 3.0],      # in view, hidden behind the 2 m surface
                    [0.0, 0.0, -1.0],     # behind the camera
                    [5.0, 0.0, 1.0]])     # outside the image
    depth = np.full((48, 64), 2.0, np.float32)
    np.testing.assert_array_equal(cull_points_to_views(pts, [(np.eye(4), depth)], intr), [True, False, False, False])
    np.testing.assert_array_equal(cull_points_to_views(pts, iter([(np.eye(4), None)]), intr),
                                  [True, True, False, False])
    # a second view turned by 180° about y sees the point behind the first camera
    flip = make_pose(so3_exp([0.0, np.pi, 0.0]), [0.0, 0.0, 0.0])
    seen = cull_points_to_views(pts, [(np.eye(4), depth), (flip, depth)], intr)
    np.testing.assert_array_equal(seen, [True, False, True, False])


def test_plot_preload_runs_once_in_the_background():
    """``lsw run`` imports the report's matplotlib in one daemon thread while the frames run."""
    import sys

    from lsw.eval import plots
    plots.preload()
    first = plots._preload
    plots.preload()
    assert plots._preload is first and first.daemon and first.name == "lsw-preload-plots"
    first.join(timeout=120)
    assert not first.is_alive() and "matplotlib.pyplot" in sys.modules
    assert plots.plot_ate_over_time(np.arange(5.0), np.full(5, 0.01))[:8] == b"\x89PNG\r\n\x1a\n"
