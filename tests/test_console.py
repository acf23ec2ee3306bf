"""Console output (lsw.io.console, lsw.cli): log lines never inside a progress-bar line, on a terminal
and in a file; --quiet / --verbose before or after the sub-command; no Warp banner from library use."""
from __future__ import annotations

import io
import logging
import re
import subprocess
import sys

import pytest

from lsw.cli import build_parser, main
from lsw.io import console
from lsw.io.synthetic import generate_sequence

BAR = re.compile(r"\d+%\|")          # a tqdm bar line: "scene:  40%|████      | 4/10 ..."


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    return generate_sequence(tmp_path_factory.mktemp("console") / "scene", size="tiny", seed=0)


@pytest.fixture(autouse=True)
def restore_logging():
    root = logging.getLogger()
    saved = (list(root.handlers), root.level, logging.getLogger("lsw").level, console.verbosity())
    yield
    root.handlers[:] = saved[0]
    root.setLevel(saved[1])
    logging.getLogger("lsw").setLevel(saved[2])
    console.set_verbosity(saved[3])
    logging.captureWarnings(False)


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _segments(text: str) -> list:
    """What a reader sees as separate lines: split at newlines and carriage returns, blanks dropped."""
    return [s for s in re.split(r"[\r\n]", text) if s.strip()]


def _run(tmp_path, scene, *extra):
    return main(["run", str(scene), "--out", str(tmp_path / "run"), "--max-frames", "6",
                 "--set", "mapping.iterations=5", "--set", "mapping.new_submap_iterations=10", *extra])


def test_run_in_a_file_has_whole_lines_and_no_carriage_returns(tmp_path, tiny_scene, capsys):
    assert _run(tmp_path, tiny_scene) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = _segments(err)
    progress = [x for x in lines if x.startswith("scene: ")]
    logs = [x for x in lines if "loop closure:" in x]
    assert progress and progress[-1].startswith("scene: 6/6 frames (100 %)")
    assert logs and all(x.startswith("loop closure:") for x in logs)        # its own line, no bar in it
    assert not any("frames (" in x for x in logs)


def test_run_on_a_terminal_keeps_the_bar_whole(tmp_path, tiny_scene, capsys, monkeypatch):
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    assert _run(tmp_path, tiny_scene) == 0
    segs = _segments(term.getvalue())
    logs = [s for s in segs if "loop closure:" in s]
    bars = [s for s in segs if BAR.search(s)]
    assert bars and logs
    assert all(s.startswith("loop closure:") and not BAR.search(s) for s in logs)   # never inside a bar line
    assert all(s.startswith("scene:") for s in bars)                              # every bar line whole


@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_prints_no_progress_and_no_info(tmp_path, tiny_scene, capsys, where):
    argv = ["run", str(tiny_scene), "--out", str(tmp_path / "run"), "--max-frames", "4",
            "--set", "mapping.iterations=3", "--set", "mapping.new_submap_iterations=5"]
    argv = ["--quiet"] + argv if where == "before" else argv + ["-q"]
    assert main(argv) == 0
    out = capsys.readouterr()
    assert "frames (" not in out.err and "loop closure" not in out.err
    assert "ATE RMSE" in out.out            # the result is still printed


def test_verbosity_flags_parse_before_or_after_the_command():
    parser = build_parser()
    for argv, quiet, verbose in ((["config", "keys"], False, False), (["-v", "config", "keys"], False, True),
                                 (["config", "keys", "-v"], False, True), (["config", "-q", "keys"], True, False),
                                 (["--quiet", "synth", "x"], True, False), (["synth", "x", "--verbose"], False, True)):
        args = parser.parse_args(argv)
        assert (args.quiet, args.verbose) == (quiet, verbose), argv


def test_verbose_lines_name_their_logger(capsys):
    console.setup_logging(console.VERBOSE)
    logging.getLogger("lsw.test").debug("a detail")
    console.setup_logging(console.NORMAL)
    logging.getLogger("lsw.test").debug("hidden")
    logging.getLogger("lsw.test").warning("careful")
    logging.getLogger("other.library").info("not ours")
    err = capsys.readouterr().err
    assert err.splitlines() == ["DEBUG lsw.test: a detail", "WARNING: careful"]


def test_plain_progress_lines_are_rate_limited():
    stream = io.StringIO()
    p = console.Progress(100, desc="work", unit="item", stream=stream)
    for _ in range(100):
        p.update(1)
    p.close()
    lines = stream.getvalue().splitlines()
    assert lines[0] == "work: 0/100 items (0 %), 0 s" and lines[-1].startswith("work: 100/100 items (100 %)")
    assert len(lines) == 2                    # nothing in between within PLAIN_EVERY_S


def test_log_lines_print_above_a_live_status_line(capsys):
    term = _Terminal()
    console.setup_logging(console.NORMAL)
    live = console.LiveLine(term)
    live.show("batch: 1/4 done, 0 failed, 1 running")
    handler = console.ConsoleHandler(term)
    handler.setFormatter(logging.Formatter("%(message)s"))
    handler.emit(logging.LogRecord("lsw.batch", logging.INFO, __file__, 1, "job a started", None, None))
    live.show("batch: 2/4 done, 0 failed, 1 running")
    live.close()
    text = term.getvalue()
    assert "job a started\n" in text
    before, _, after = text.partition("job a started\n")
    assert before.endswith("\r\033[K") and after.startswith("batch: 1/4")   # cleared, written, redrawn
    assert text.endswith("batch: 2/4 done, 0 failed, 1 running\n")


def test_library_use_prints_no_warp_banner():
    code = ("import numpy as np\nfrom lsw.eval.lpips import lpips\n"
            "a = np.random.default_rng(0).random((40, 40, 3), dtype=np.float32)\nprint(lpips(a, a * 0.9))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "initialized" not in res.stdout + res.stderr and "Module " not in res.stdout + res.stderr


@pytest.mark.parametrize("tty", [False, True])
def test_batch_summary_and_job_lines(tty):
    from lsw.batch.progress import Progress as BatchProgress
    from lsw.cli.batch import _printer
    stream = _Terminal() if tty else io.StringIO()
    on_event = _printer(stream)
    prog = BatchProgress(total=2)
    on_event("plan", prog, None, None)
    prog.started("a")
    on_event("start", prog, {"id": "a"}, None)
    prog.finished("a", "failed", 1.0)
    on_event("done", prog, {"id": "a"}, {"status": "failed", "error": "bad input"})
    on_event("end", prog, None, None)
    segs = _segments(stream.getvalue().replace("\033[K", ""))
    assert "  failed      a: bad input" in segs                     # the job's line, whole
    assert all(s.startswith(("batch:", "  failed")) for s in segs)
    assert segs[-1].startswith("batch: 1/2 done") or segs[-1].startswith("batch: 0/2 done")
    assert ("\r" in stream.getvalue()) == tty


def test_cli_start_up_prints_nothing_of_warp_unless_verbose(tmp_path):
    """Warp's banner (Python) and its native start-up notes (C, straight to fd 2: "Warp CUDA warning: ...
    driver" on a machine without one) stay off a command's output; -v shows the banner."""
    def synth(*flags):
        res = subprocess.run([sys.executable, "-m", "lsw", *flags, "synth", str(tmp_path / "s"), "--size", "tiny",
                              "--frames", "2", "--overwrite"], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        return res.stdout, res.stderr
    out, err = synth()
    assert "Warp" not in out + err and err.splitlines()[-1].startswith("synth tiny: 2/2 frames")
    assert "initialized" in "".join(synth("-v"))
