"""``lsw batch`` (lsw.batch): the local executor on two tiny synthetic sequences x two configs (+ a missing
folder that fails), the same results as ``lsw run`` + ``lsw eval``, a re-run that skips finished jobs,
a killed worker, the Ray executor giving the same table, and one-line errors for bad SPECs."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lsw.batch.driver import run_batch
from lsw.batch.job import read_record
from lsw.cli import main
from lsw.cli.run import default_preset

SET = {"mapping.iterations": 3, "mapping.new_submap_iterations": 4, "run.plot": False}
SPEC = """
datasets:
  - seq_a
  - {{path: seq_b, preset: synthetic}}
  - no_such_scene
configs:
  m3: {{set: {set_a}}}
  m6: {{preset: synthetic, set: {set_b}}}
eval: {{mesh: false, report: false, refine_iterations: 0}}
"""
# columns that must be identical between two CPU runs of the same jobs (not times or memory)
RESULT_COLUMNS = ["dataset", "config", "repeat", "status", "ate_rmse_cm", "rpe_trans_cm", "rpe_rot_deg", "psnr",
                  "ssim", "lpips", "depth_l1_cm", "frames", "error"]


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """A SPEC file beside two tiny synthetic sequences (3 frames, different scenes)."""
    from lsw.io.synthetic import generate_sequence
    root = tmp_path_factory.mktemp("batch")
    generate_sequence(root / "seq_a", size="tiny", seed=0, frames=3)
    generate_sequence(root / "seq_b", size="tiny", seed=1, frames=3)
    spec = root / "suite.yaml"
    spec.write_text(SPEC.format(set_a=json.dumps(SET), set_b=json.dumps({**SET, "mapping.iterations": 6})))
    return spec


@pytest.fixture(scope="module")
def local_run(suite):
    out = suite.parent / "out_local"
    res = run_batch(suite, out, workers=2, default_preset=default_preset)
    return out, res


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_local_batch_runs_every_job_and_records_the_failure(local_run):
    out, res = local_run
    assert res.jobs == 6 and res.counts["ok"] == 4 and res.counts["failed"] == 2 and not res.interrupted
    rows = read_csv(out / "results.csv")
    assert [(r["dataset"], r["config"]) for r in rows] == [
        ("seq_a", "m3"), ("seq_a", "m6"), ("seq_b", "m3"), ("seq_b", "m6"), ("no_such_scene", "m3"),
        ("no_such_scene", "m6")]
    for r in rows[:4]:
        assert r["status"] == "ok" and r["error"] == ""
        assert 0 < float(r["ate_rmse_cm"]) < 20 and float(r["psnr"]) > 10 and int(r["frames"]) == 3
        assert float(r["fps"]) > 0 and float(r["tracking_ms"]) > 0 and float(r["peak_host_mib"]) > 50
        job = out / r["folder"]
        m = json.loads((job / "metrics.json").read_text())
        assert "eval" in m and abs(m["eval"]["trajectory"]["ate"]["rmse"] * 100 - float(r["ate_rmse_cm"])) < 1e-4
        assert (job / "trajectory.txt").is_file() and (job / "config.yaml").is_file()
        assert "=== ok" in (job / "log.txt").read_text()
        assert not (job / "checkpoint.pkl").exists()
    for r in rows[4:]:
        assert r["status"] == "failed" and "no_such_scene" in r["error"] and "no such folder" in r["error"]
    # the two configs really differ (mapping iterations), and so do the two scenes
    assert rows[0]["psnr"] != rows[1]["psnr"] and rows[0]["ate_rmse_cm"] != rows[2]["ate_rmse_cm"]
    md = (out / "results.md").read_text()
    assert "## ATE RMSE [cm]" in md and "| m3 |" in md and "no such folder" in md
    page = (out / "results.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "<style>" in page
    assert "http" not in page and "<script" not in page and "<img" not in page   # self-contained
    plan = json.loads((out / "batch.json").read_text())
    assert len(plan["jobs"]) == 6 and all(len(j["fingerprint"]) == 16 for j in plan["jobs"])


def test_a_job_is_what_lsw_run_and_lsw_eval_give(local_run, suite, tmp_path):
    out, _ = local_run
    run_dir = tmp_path / "run"
    sets = [a for k, v in {**SET, "mapping.iterations": 6}.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    assert main(["run", str(suite.parent / "seq_b"), "--out", str(run_dir), "--config", "synthetic",
                 "--no-progress", *sets]) == 0
    assert main(["eval", str(run_dir), "--no-mesh", "--no-report", "--refine-iterations", "0"]) == 0
    job = out / "runs" / "seq_b__m6"
    a, b = np.loadtxt(run_dir / "trajectory.txt"), np.loadtxt(job / "trajectory.txt")
    assert np.array_equal(a, b)                     # CPU runs are deterministic: bit for bit
    ev_cli = json.loads((run_dir / "metrics.json").read_text())["eval"]
    ev_job = json.loads((job / "metrics.json").read_text())["eval"]
    assert ev_cli["trajectory"] == ev_job["trajectory"]
    assert ev_cli["render_global"]["psnr"] == ev_job["render_global"]["psnr"]


def test_rerun_skips_finished_jobs(local_run, suite, capsys):
    out, _ = local_run
    assert main(["batch", str(suite), "--out", str(out), "--dry-run"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert sum(line.endswith(" done") for line in listed) == 4 and sum("cannot run" in line for line in listed) == 2
    before = {p.parent.name: p.read_text() for p in (out / "runs").glob("*/job.json")}
    never = [sys.executable, "-c", "raise SystemExit('a worker was started')"]
    res = run_batch(suite, out, workers=2, default_preset=default_preset, worker_argv=never)
    assert res.counts["skipped"] == 4 and res.counts["ok"] == 0 and res.counts["failed"] == 2
    after = {p.parent.name: p.read_text() for p in (out / "runs").glob("*/job.json")}
    assert all(after[k] == before[k] for k in before if not k.startswith("no_such_scene"))
    assert [r["status"] for r in read_csv(out / "results.csv")] == ["ok"] * 4 + ["failed"] * 2
    # --table re-renders the same table
    text = (out / "results.csv").read_text()
    (out / "results.csv").unlink()
    assert main(["batch", "--table", str(out)]) == 0
    assert (out / "results.csv").read_text() == text


FAKE_WORKER = r"""
import json, os, signal, sys
job = json.loads(sys.stdin.read())
if job["id"].startswith("boom"):
    os.kill(os.getpid(), signal.SIGKILL)
from lsw.batch.job import write_record
write_record(sys.argv[1], {"id": job["id"], "fingerprint": job["fingerprint"], "pid": os.getpid(), "status": "ok"})
"""


def test_a_killed_worker_is_recorded_and_the_pool_goes_on(tmp_path):
    from lsw.batch.local import LocalPool, Slot
    jobs = [{"id": i, "dataset_name": "d", "dataset": "/d", "config_name": "c", "repeat": 0, "fingerprint": i}
            for i in ("boom1", "fine1", "boom2", "fine2")]
    pool = LocalPool([Slot("cpu"), Slot("cpu")], worker_argv=[sys.executable, "-c", FAKE_WORKER], poll_s=0.05)
    done = []
    recs = pool.run([(j, tmp_path / j["id"]) for j in jobs], on_done=lambda j, r: done.append(j["id"]))
    assert sorted(done) == sorted(j["id"] for j in jobs) and not pool.interrupted
    for i in ("boom1", "boom2"):
        assert recs[i]["status"] == "failed" and "killed by SIGKILL" in recs[i]["error"]
        assert read_record(tmp_path / i)["status"] == "failed"      # written by the pool
    assert recs["fine1"]["status"] == recs["fine2"]["status"] == "ok"


def test_ray_executor_gives_the_same_table(local_run, suite):
    ray = pytest.importorskip("ray")
    out_local, _ = local_run
    out = suite.parent / "out_ray"
    # a local Ray instance started (and shut down) by the batch; return_files: as for workers without a
    # shared file system, each task runs in a temporary folder and returns its files for the driver to write
    res = run_batch(suite, out, executor="ray", return_files=True, default_preset=default_preset,
                    ray_init={"num_cpus": 2, "include_dashboard": False})
    assert res.counts["ok"] == 4 and res.counts["failed"] == 2 and not ray.is_initialized()
    a, b = read_csv(out_local / "results.csv"), read_csv(out / "results.csv")
    assert [[r[k] for k in RESULT_COLUMNS] for r in a] == [[r[k] for k in RESULT_COLUMNS] for r in b]
    for job in ("seq_a__m3", "seq_b__m6"):
        ray_job, local_job = out / "runs" / job, out_local / "runs" / job
        assert (ray_job / "trajectory.txt").read_bytes() == (local_job / "trajectory.txt").read_bytes()
        assert "=== ok" in (ray_job / "log.txt").read_text()
        assert read_record(ray_job)["status"] == "ok"


# ------------------------------------------------------------------------------------------- bad SPECs
BAD_SPECS = [
    ("datasets: [seq_a]\nconfig: {}\n", "config: unknown key"),
    ("configs: {a: {}}\n", "datasets: missing"),
    ("datasets: [seq_a]\nconfigs: {a: {sett: {}}}\n", "configs.a.sett: unknown key"),
    ("datasets: [seq_a]\nconfigs: {a: {set: {tracking.iteratons: 3}}}\n", "tracking.iteratons"),
    ("datasets: [seq_a]\nconfigs: {a: {set: {tracking.iterations: many}}}\n", "tracking.iterations must be"),
    ("datasets: [seq_a]\nconfigs: {a: {grid: {tracking.iterations: 20}}}\n", "configs.a.grid.tracking.iterations"),
    ("datasets: [seq_a]\nconfigs: {a: {preset: nope}}\n", "configs.a.preset"),
    ("datasets: [seq_a]\nrepeats: 0\n", "repeats: must be an integer >= 1"),
    ("datasets: [seq_a]\ndevice: gpu\n", "device: must be cpu, cuda:N or all"),
    ("datasets: [nothing_here_*]\n", "matches no folder"),
    ("datasets: [{path: seq_a, preset: tum, colour: red}]\n", "datasets[0].colour: unknown key"),
    ("datasets: [seq_a, seq_a]\n", "listed twice"),
    ("datasets: [seq_a]\nconfigs: {a: {}}\nconfigs: {b: {}}\n", "duplicate key 'configs'"),
    ("datasets: [seq_a]\neval: {mesh_points: 0}\n", "eval.mesh_points: must be an integer >= 1"),
    ("datasets: [seq_a\n", "invalid YAML"),
    ("- seq_a\n", "top level must be a mapping"),
    ("datasets: [seq_a]\nconfigs: {a: !!python/object/apply:os.system [echo hi]}\n", "invalid YAML"),
]


@pytest.mark.parametrize("text,needle", BAD_SPECS)
def test_bad_spec_is_one_line_naming_the_key(suite, tmp_path, capsys, text, needle):
    spec = suite.parent / "bad.yaml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert main(["batch", str(spec), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("lsw batch: error: ") and "\n" not in err and needle in err, err
    assert not out.exists()          # nothing started


def test_bad_options(suite, tmp_path, capsys):
    assert main(["batch", str(suite), "--out", str(tmp_path / "o"), "--workers", "0"]) == 1
    assert main(["batch", str(suite), "--out", str(tmp_path / "o"), "--ray-address", "auto"]) == 1
    assert main(["batch", "--table", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "--workers must be >= 1" in err[0] and "need --executor ray" in err[1] and "no batch.json" in err[2]


def _wait_for(path, proc, timeout=180.0):
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, f"lsw batch ended early ({proc.returncode})"
        assert time.monotonic() - t0 < timeout, f"no {path} after {timeout} s"
        time.sleep(0.02)


def test_killed_and_interrupted_jobs_resume_from_their_checkpoints(suite, tmp_path):
    """One worker SIGKILLed mid-run (failed, the batch goes on), then Ctrl-C of the batch (the running job
    saves its state, exit 130); the next run resumes both jobs from their checkpoints and finishes them."""
    from lsw.batch.local import _pythonpath
    from lsw.io.synthetic import generate_sequence
    generate_sequence(tmp_path / "seq", size="tiny", seed=2, frames=8)
    spec = tmp_path / "spec.yaml"
    spec.write_text(f"datasets: [seq]\nconfigs: {{m3: {{set: {json.dumps(SET)}}}}}\nrepeats: 2\n"
                    "eval: {mesh: false, report: false, refine_iterations: 0, lpips: false}\n")
    out = tmp_path / "out"
    jobs = [out / "runs" / f"seq__m3__r{r}" for r in (0, 1)]
    env = {**os.environ, "PYTHONPATH": _pythonpath()}
    with open(tmp_path / "batch.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "lsw", "batch", str(spec), "--out", str(out),
                                 "--checkpoint-every", "1"], stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            _wait_for(jobs[0] / "checkpoint.pkl", proc)
            os.kill(read_record(jobs[0])["pid"], signal.SIGKILL)          # the worker dies mid-run
            _wait_for(jobs[1] / "checkpoint.pkl", proc)                  # ... and the batch goes on
            proc.send_signal(signal.SIGINT)                              # Ctrl-C
            assert proc.wait(timeout=120) == 130
        finally:
            if proc.poll() is None:
                proc.kill()
    first = [read_record(j) for j in jobs]
    assert first[0]["status"] == "failed" and "killed by SIGKILL" in first[0]["error"], first[0]
    assert first[1]["status"] == "interrupted", first[1]
    assert all((j / "checkpoint.pkl").is_file() for j in jobs)
    text = (tmp_path / "batch.log").read_text()
    assert "killed by SIGKILL" in text and "continue with the same command" in text
    res = run_batch(spec, out, workers=2, checkpoint_every=1, default_preset=default_preset)
    assert res.counts["ok"] == 2, res.records
    for j in jobs:
        rec = read_record(j)
        assert rec["status"] == "ok" and rec["resumed_at_frame"] >= 1 and rec["attempt"] == 2
        assert len(np.loadtxt(j / "trajectory.txt")) == 8 and not (j / "checkpoint.pkl").exists()


def test_worker_slots_pin_one_gpu_each(monkeypatch):
    from lsw.batch import local
    monkeypatch.setattr(local, "visible_gpus", lambda: ["3", "5"])      # e.g. CUDA_VISIBLE_DEVICES=3,5
    slots = local.worker_slots(["all"], workers=2)
    assert [(s.device, s.env["CUDA_VISIBLE_DEVICES"]) for s in slots] == [("cuda:0", "3")] * 2 + [("cuda:0", "5")] * 2
    assert [s.env["CUDA_VISIBLE_DEVICES"] for s in local.worker_slots(["cuda:1"])] == ["5"]
    with pytest.raises(ValueError, match="cuda:2: only 2 CUDA device"):
        local.worker_slots(["cuda:2"])
    cpu = local.worker_slots(["cpu"], workers=2)
    assert len(cpu) == 2 and all(s.device == "cpu" and "CUDA_VISIBLE_DEVICES" not in s.env for s in cpu)


def test_progress_line_and_eta():
    from lsw.batch.progress import Progress
    now = [0.0]
    p = Progress(total=5, skipped=1, slots=2, clock=lambda: now[0])
    assert p.line() == "batch: 1/5 done (1 skipped), 0 failed, 0 running | elapsed 0:00:00 | ETA ?"
    p.started("a"), p.started("b")
    now[0] = 10.0
    p.finished("a", "ok")
    p.finished("b", "failed")
    p.started("c")
    now[0] = 14.0
    # one job pending (10 s) + c has ~6 s left, over 2 slots
    assert p.eta() == pytest.approx(8.0)
    assert p.line() == "batch: 2/5 done (1 skipped), 1 failed, 1 running | elapsed 0:00:14 | ETA 0:00:08"


def test_ray_executor_without_ray_names_the_extra(suite, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)          # as if Ray were not installed
    assert main(["batch", str(suite), "--out", str(tmp_path / "o"), "--executor", "ray"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == 'lsw batch: error: --executor ray needs Ray: pip install "lsw[ray]"'
    assert not (tmp_path / "o").exists()


def test_one_batch_at_a_time_per_folder(suite, tmp_path, capsys):
    from lsw.batch.driver import _lock
    out = tmp_path / "out"
    out.mkdir()
    with _lock(out):
        assert main(["batch", str(suite), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert "in use by another lsw batch" in err and f"pid {os.getpid()}" in err
    assert not (out / "runs").exists() or not any((out / "runs").iterdir())
