"""Seeing a run (lsw.viz, issue 15): the rerun recording of ``lsw run --rrd``, ``lsw view`` (viser) over HTTP,
and both pages in a real headless Chromium (screenshots kept under a printed folder, pixel statistics, no
JavaScript error). Tests that need the viz extra skip without it; the browser tests skip only without
Chromium (the report page needs no extra)."""
from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
N_FRAMES, EVERY = 8, 3
TINY = ["--config", "demo", "--max-frames", str(N_FRAMES), "--no-progress", "--set", "tracking.iterations=10",
        "--set", "mapping.iterations=8", "--set", "mapping.new_submap_iterations=15", "--set",
        "mapping.keyframe_every=2", "--set", "submaps.trigger=interval", "--set", "submaps.interval=4",
        "--set", "run.downscale=1"]


def _has(module: str) -> bool:
    import importlib.util
    return importlib.util.find_spec(module) is not None


@pytest.fixture(scope="module")
def viz_run(tmp_path_factory, device):
    """A tiny synthetic run (8 frames, 2 submaps, loop closer on) written by ``lsw run``, with ``--rrd`` when
    rerun is installed: SimpleNamespace(scene, out, rrd or None)."""
    from lsw.cli import main
    from lsw.io import synthetic
    root = tmp_path_factory.mktemp("viz_run")
    scene = synthetic.generate_sequence(root / "scene", size="tiny", seed=0)
    out, rrd = root / "run", (root / "run.rrd" if _has("rerun") else None)
    args = ["run", str(scene), "--out", str(out), "--device", device, *TINY]
    if rrd is not None:
        args += ["--rrd", str(rrd), "--viz-every", str(EVERY)]
    assert main(args) == 0
    return SimpleNamespace(scene=scene, out=out, rrd=rrd)


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    """Folder for the screenshots (LSW_TEST_ARTIFACTS, else pytest's kept base temp), printed once."""
    d = Path(os.environ.get("LSW_TEST_ARTIFACTS") or tmp_path_factory.getbasetemp() / "viz_artifacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


# ------------------------------------------------------------------------------------ rerun recording
def _read_rrd(path) -> dict:
    """{entity path: {"frames": sorted frame values, "batches": [pyarrow RecordBatch]}} of a .rrd file."""
    import rerun.chunk as rrc
    out = {}
    for chunk in rrc.RrdReader(str(path)).stream().to_chunks():
        rb = chunk.to_record_batch()
        e = out.setdefault(str(chunk.entity_path), {"frames": [], "batches": []})
        e["batches"].append(rb)
        if "frame" in rb.schema.names:
            e["frames"] += [int(v) for v in rb.column("frame").to_pylist()]
    for e in out.values():
        e["frames"].sort()
    return out


def _column(entity: dict, suffix: str) -> list:
    vals = []
    for rb in entity["batches"]:
        for name in rb.schema.names:
            if name.endswith(suffix):
                vals += rb.column(name).to_pylist()
    return vals


def test_rrd_recording_has_the_run(viz_run):
    pytest.importorskip("rerun")
    rec = _read_rrd(viz_run.rrd)
    frames = list(range(N_FRAMES))
    assert rec["/world/camera"]["frames"] == frames                       # a pose on every frame
    thinned = [f for f in frames if f % EVERY == 0]                      # --viz-every 3
    for e in ("/world/camera/image/rgb", "/world/camera/image/depth", "/render/rgb", "/render/depth"):
        assert rec[e]["frames"] == thinned, e
    assert rec["/metrics/tracking_loss"]["frames"] == frames[1:]          # frame 0 is not tracked (nan)
    for e in ("/metrics/tracking_iterations", "/metrics/time_s", "/metrics/gaussians"):
        assert rec[e]["frames"] == frames, e
    assert all(len(v) == 3 for v in _column(rec["/metrics/time_s"], "scalars"))   # tracking, mapping, loop
    assert rec["/metrics/ate_cm"]["frames"] == [f for f in thinned if f >= 2]
    assert all(0 <= v[0] < 5.0 for v in _column(rec["/metrics/ate_cm"], "scalars"))    # cm, a sane run
    assert rec["/world/camera/image"]["frames"] == []                     # static intrinsics
    res = _column(rec["/world/camera/image"], "resolution")
    assert [round(x) for x in res[0][0]] == [64, 48]
    assert rec["/world/map/active"]["frames"] and rec["/world/map/submap_000"]["frames"] == [4]
    assert "/world/map/submap_001" in rec                                  # logged at the end
    strips = _column(rec["/world/trajectory/estimated/000"], "strips")
    assert len(strips[-1][0]) == N_FRAMES                                  # the whole path, one piece
    assert "/world/trajectory/ground_truth/000" in rec
    assert rec["/events"]["frames"] == [4, N_FRAMES - 1]                  # the loop closer ran (no loop here)
    # the render at the tracked pose looks like the input frame
    rgb = [np.asarray(b[0], np.uint8) for b in _column(rec["/world/camera/image/rgb"], "buffer")]
    ren = [np.asarray(b[0], np.uint8) for b in _column(rec["/render/rgb"], "buffer")]
    assert len(rgb) == len(ren) == len(thinned)
    for a, b in zip(rgb, ren):
        assert a.size == b.size == 64 * 48 * 3
        assert np.mean(np.abs(a.astype(float) - b.astype(float))) < 25.0
    depth = [np.asarray(b[0], np.uint8).view(np.uint16) for b in _column(rec["/world/camera/image/depth"], "buffer")]
    rdepth = [np.asarray(b[0], np.uint8).view(np.uint16) for b in _column(rec["/render/depth"], "buffer")]
    for a, b in zip(depth, rdepth):                                        # millimetres
        ok = (a > 0) & (b > 0)
        assert ok.mean() > 0.5 and 300 < np.median(a[ok]) < 10000 and np.median(np.abs(a[ok] - b[ok].astype(float))) < 50


def test_loop_edges_and_corrected_trajectory_are_logged(tmp_path):
    pytest.importorskip("rerun")
    from lsw.slam.loop.closer import LoopCandidate, LoopClosureReport, LoopEdgeRecord
    from lsw.slam.submap import Submap
    from lsw.viz.rerun_log import RerunLogger
    rng = np.random.default_rng(0)

    def submap(sid, x):
        g = {"means": rng.normal(size=(50, 3)).astype(np.float32), "log_scales": np.full((50, 3), -4, np.float32),
             "quats": np.tile(np.float32([1, 0, 0, 0]), (50, 1)), "opacity_logits": np.ones(50, np.float32),
             "colors": rng.uniform(size=(50, 3)).astype(np.float32)}
        sm = Submap(id=sid, gaussians=g, first_frame=0)
        sm.keyframe_c2w = [np.eye(4)]
        sm.keyframe_c2w[0][:3, 3] = (x, 0, 0)
        return sm

    c2w = np.tile(np.eye(4), (5, 1, 1))
    c2w[:, 0, 3] = np.arange(5)
    fake = SimpleNamespace(submaps=[submap(0, 0.0), submap(1, 2.0)], trajectory=lambda: (np.arange(5.0), c2w),
                           loop_closer=SimpleNamespace(loop_edges=[
                               LoopEdgeRecord(1, 0, np.eye(4), np.eye(6), 0.0, kept=True)]))
    logger = RerunLogger.to_file(tmp_path / "loop.rrd")
    report = LoopClosureReport(submap_id=1, candidates=[LoopCandidate(1, 0, 0.9, 0.5, registered=True)],
                               pgo_ran=True)
    logger.on_loop_closure(fake, report)
    logger.on_finish(fake)
    logger.close()
    rec = _read_rrd(tmp_path / "loop.rrd")
    edges = _column(rec["/world/loop_edges"], "strips")[-1]
    np.testing.assert_allclose(edges, [[[2, 0, 0], [0, 0, 0]]], atol=1e-6)
    corrected = _column(rec["/world/trajectory/corrected"], "strips")[-1][0]
    np.testing.assert_allclose(np.asarray(corrected)[:, 0], np.arange(5))
    assert "1 new loop edges" in _column(rec["/events"], "text")[0][0]
    assert "/world/map/submap_000" in rec and "/world/map/submap_001" in rec   # re-logged after the PGO


def test_observer_hook_on_the_library_api(viz_run, device, tmp_path):
    """SLAM(..., observers=[...]) calls on_frame per frame (plain callables too) and on_finish once."""
    from lsw.config import load_config
    from lsw.io.datasets import open_dataset
    from lsw.slam.system import SLAM, SLAMObserver
    ds = open_dataset(viz_run.scene, max_frames=3)
    cfg = load_config("demo", overrides=TINY[6::2])
    seen = []

    class Obs(SLAMObserver):
        def on_frame(self, slam, frame, result):
            assert slam.last_input[0].shape == (48, 64, 3) and result.index == frame.index
            seen.append(("frame", result.index))

        def on_finish(self, slam):
            seen.append(("finish", len(slam.results)))

    calls = []
    slam = SLAM(cfg, ds.intrinsics, device=device, observers=[Obs(), lambda s, f, r: calls.append(r.index)])
    slam.run(ds)
    assert seen == [("frame", 0), ("frame", 1), ("frame", 2), ("finish", 3)] and calls == [0, 1, 2]
    from lsw.slam.checkpoint import load_checkpoint, save_checkpoint
    save_checkpoint(slam, tmp_path / "ck.pkl")                            # observers are not part of the state
    assert load_checkpoint(tmp_path / "ck.pkl").observers == [] and len(slam.observers) == 2


def test_missing_extra_gives_one_line(viz_run, monkeypatch, capsys):
    from lsw.cli import main
    monkeypatch.setitem(sys.modules, "rerun", None)       # as if rerun-sdk were not installed
    monkeypatch.setitem(sys.modules, "viser", None)
    for args in (["run", str(viz_run.scene), "--out", "/nonexistent/x", "--rrd", "x.rrd"],
                 ["run", str(viz_run.scene), "--out", "/nonexistent/x", "--viz"],
                 ["view", str(viz_run.out)]):
        assert main(args) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and 'pip install "lsw[viz]"' in err[0], err
    assert not Path("/nonexistent/x").exists()


# ------------------------------------------------------------------------------------------ lsw view
def _start_view(run_dir, *extra):
    p = subprocess.Popen([sys.executable, "-m", "lsw", "view", str(run_dir), "--port", "0", *extra], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 60:
        line = p.stdout.readline()
        m = re.search(r"open (http://\S+?)/?\s", line)
        if m:
            return p, m.group(1)
        if not line and p.poll() is not None:
            break
    p.kill()
    raise AssertionError(f"lsw view did not start: {p.stderr.read()}")


def test_lsw_view_serves_and_stops(viz_run):
    pytest.importorskip("viser")
    p, url = _start_view(viz_run.out)
    try:
        with urllib.request.urlopen(url + "/", timeout=20) as r:
            body = r.read().decode("utf-8", "replace")
        assert r.status == 200 and "<title>Viser</title>" in body and len(body) > 10000
    finally:
        p.send_signal(signal.SIGINT)
        try:        # read both pipes while waiting: a full stderr pipe must not block the exit
            _, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
            raise AssertionError(f"lsw view did not stop within 60 s of SIGINT; stderr: {err[-2000:]}") from None
    assert p.returncode == 0 and "stopped" in err


def test_load_run_scene_reads_the_run(viz_run):
    from lsw.io.ply import read_gaussians_ply
    from lsw.viz.map_view import load_run_scene, splat_arrays
    sc = load_run_scene(viz_run.out)
    n = sum(len(read_gaussians_ply(p)["means"]) for p in (viz_run.out / "submaps").glob("*.ply"))
    assert len(sc.gaussians["means"]) == n and sc.source.startswith("submaps/")
    assert sc.c2w.shape == (N_FRAMES, 4, 4) and sc.gt_c2w.shape == (N_FRAMES, 4, 4)
    assert np.abs(sc.gt_c2w[:, :3, 3] - sc.c2w[:, :3, 3]).max() < 0.05        # aligned onto the estimate
    assert [k[1] for k in sc.keyframes] == [0, 2, 4, 6] and {k[2] for k in sc.keyframes} == {0, 1}
    c, cov, rgb, op = splat_arrays(sc.gaussians)
    assert np.all(np.linalg.eigvalsh(cov) > 0) and op.min() > 0 and op.max() < 1 and 0 <= rgb.min() <= rgb.max() <= 1
    s = np.exp(sc.gaussians["log_scales"][0].astype(np.float64))
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(cov[0])), np.sort(s ** 2), rtol=1e-3)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        load_run_scene(viz_run.out / "missing")
    assert len(load_run_scene(viz_run.out, max_gaussians=100).gaussians["means"]) == 100


def test_load_run_scene_prefers_the_global_map(viz_run, tmp_path):
    """global_map.ply of lsw eval (refined when metrics.json says so) is shown instead of the submaps."""
    from lsw.eval.global_map import write_global_map
    from lsw.viz.map_view import load_run_scene
    run = tmp_path / "run"
    shutil.copytree(viz_run.out, run)
    sc = load_run_scene(run)
    g = {k: v[:123] for k, v in sc.gaussians.items()}
    write_global_map(run / "global_map.ply", g)
    m = json.loads((run / "metrics.json").read_text())
    m["eval"] = {"refine_iterations": 500, "global_map": {"path": "global_map.ply", "refined": True}}
    (run / "metrics.json").write_text(json.dumps(m))
    sc2 = load_run_scene(run)
    assert len(sc2.gaussians["means"]) == 123 and sc2.source == "global_map.ply (refined, 500 iterations)"
    np.testing.assert_allclose(sc2.gaussians["means"], g["means"], atol=1e-6)
    (run / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="metrics.json"):
        load_run_scene(run)


# --------------------------------------------------------------------------------- headless Chromium
def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    pytest.skip("Chromium is not installed (Debian package chromium; .ci/run installs it)")


class _Browser:
    """Headless Chromium driven over the DevTools protocol (websocket): one page, its console and errors."""

    def __init__(self, exe, tmp):
        from websockets.sync.client import connect
        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--no-first-run", "--no-default-browser-check",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
             "--window-size=1024,768", "--remote-debugging-port=0", f"--user-data-dir={tmp}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        url, seen = None, []
        while url is None:
            line = self.proc.stderr.readline()
            if not line:
                raise AssertionError(f"chromium did not start: {''.join(seen)}")
            seen.append(line)
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            url = m.group(1) if m else None
        self.ws = connect(url, max_size=None, open_timeout=30)
        self.n, self.events = 0, []
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for m in ("Page.enable", "Runtime.enable", "Log.enable"):
            self.call(m, page=True)

    def call(self, method, page=False, **params):
        self.n += 1
        msg = {"id": self.n, "method": method, "params": params, **({"sessionId": self.session} if page else {})}
        self.ws.send(json.dumps(msg))
        while True:
            r = json.loads(self.ws.recv(timeout=120))
            if r.get("id") == self.n:
                if "error" in r:
                    raise AssertionError(f"{method}: {r['error']}")
                return r.get("result", {})
            self.events.append(r)

    def pump(self, seconds):
        end = time.time() + seconds
        while time.time() < end:
            try:
                self.events.append(json.loads(self.ws.recv(timeout=max(end - time.time(), 0.01))))
            except TimeoutError:
                return

    def goto(self, url):
        self.call("Page.navigate", page=True, url=url)
        t0 = time.time()
        while not any(e.get("method") == "Page.loadEventFired" for e in self.events) and time.time() - t0 < 60:
            self.pump(0.5)

    def eval(self, js):
        return self.call("Runtime.evaluate", page=True, expression=js, returnByValue=True)["result"].get("value")

    def screenshot(self, full_page=False) -> bytes:
        kw = {}
        if full_page:
            size = self.call("Page.getLayoutMetrics", page=True)["cssContentSize"]
            kw = {"captureBeyondViewport": True,
                  "clip": {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}}
        return base64.b64decode(self.call("Page.captureScreenshot", page=True, format="png", **kw)["data"])

    def errors(self, allowed=()) -> list:
        """Uncaught exceptions, console.error / assert and error log entries (network failures too)."""
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.exceptionThrown":
                out.append(json.dumps(p["exceptionDetails"])[:500])
            elif m == "Runtime.consoleAPICalled" and p["type"] in ("error", "assert"):
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p["args"]))
            elif m == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(p["entry"]["text"] + " " + p["entry"].get("url", ""))
        return [t for t in out if not any(a in t for a in allowed)]

    def close(self):
        self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture
def browser(tmp_path):
    b = _Browser(_chromium(), tmp_path / "chromium-profile")
    yield b
    b.close()


def _pixel_stats(png: bytes, box=None) -> tuple[float, int]:
    """(fraction of pixels away from the dominant colour, number of distinct colours at 5 bits/channel)."""
    from PIL import Image
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.int32)
    if box is not None:
        x0, y0, x1, y1 = box
        img = img[y0:y1, x0:x1]
    q = (img >> 3).reshape(-1, 3)
    keys = q[:, 0] * 1024 + q[:, 1] * 32 + q[:, 2]
    vals, counts = np.unique(keys, return_counts=True)
    bg = np.array([vals[np.argmax(counts)] // 1024, vals[np.argmax(counts)] // 32 % 32, vals[np.argmax(counts)] % 32])
    away = np.abs(q - bg).max(axis=1) > 4
    return float(away.mean()), int(len(vals))


def _keep(artifacts, name, png, capsys):
    (artifacts / name).write_bytes(png)
    with capsys.disabled():
        print(f"\n[test_viz] screenshot {artifacts / name}")


def test_report_page_in_chromium(viz_run, browser, artifacts, capsys):
    browser.goto((viz_run.out / "report.html").resolve().as_uri())
    browser.pump(1.0)
    imgs = browser.eval("Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth, i.naturalHeight])")
    assert len(imgs) >= 3 and all(ok and w > 100 and h > 100 for _, ok, w, h in imgs), imgs
    assert "lsw run report" in browser.eval("document.title + ' ' + document.body.innerText")
    png = browser.screenshot(full_page=True)
    _keep(artifacts, "report.png", png, capsys)
    away, colours = _pixel_stats(png)
    assert away > 0.05 and colours > 100, (away, colours)
    assert browser.errors() == []


# three.js logs this for viser's Gaussian-splat mesh (an InstancedBufferGeometry frustum-tested before its
# buffers are filled); it happens with any splat data, also viser's own, and does not affect rendering
_VISER_KNOWN = ("THREE.BufferGeometry.computeBoundingSphere(): Computed radius is NaN",)


def test_view_page_in_chromium_shows_the_map(viz_run, browser, artifacts, capsys):
    pytest.importorskip("viser")
    from lsw.viz.map_view import load_run_scene, serve_scene
    scene = load_run_scene(viz_run.out)
    server = serve_scene(scene, port=0)
    try:
        browser.goto(f"http://127.0.0.1:{server.get_port()}/")
        box = (320, 160, 680, 660)                  # the 3D view between the toast and the GUI panel
        png, stats, t0 = None, (0.0, 0), time.time()
        while time.time() - t0 < 150:               # software WebGL on a busy 2-core machine: poll
            browser.pump(0.5)
            png = browser.screenshot()              # slow until WebGL has compiled and drawn the first frames
            stats = _pixel_stats(png, box)
            if stats[0] > 0.08 and stats[1] > 300:
                break
        _keep(artifacts, "view.png", png, capsys)
        assert stats[0] > 0.08 and stats[1] > 300, stats            # the splats, not an empty scene
        assert browser.errors(allowed=_VISER_KNOWN) == []
        # the GUI button moves this browser's camera to the keyframe (the same jump as a frustum click)
        rect = browser.eval("(() => { const b = Array.from(document.querySelectorAll('button')).find("
                            "e => e.innerText.includes('view from keyframe')); const r = b.getBoundingClientRect();"
                            " return [r.x + r.width / 2, r.y + r.height / 2]; })()")
        for kind in ("mousePressed", "mouseReleased"):
            browser.call("Input.dispatchMouseEvent", page=True, type=kind, x=rect[0], y=rect[1], button="left",
                         clickCount=1)
        target = scene.c2w[scene.keyframes[0][0]][:3, 3]
        t0 = time.time()
        while time.time() - t0 < 30:
            browser.pump(1.0)
            clients = list(server.get_clients().values())
            if clients and np.allclose(clients[0].camera.position, target, atol=1e-3):
                break
        assert clients and np.allclose(clients[0].camera.position, target, atol=1e-3)
        _keep(artifacts, "view_keyframe.png", browser.screenshot(), capsys)
    finally:
        server.stop()
