"""The documentation cannot go stale: the site builds with ``mkdocs build --strict`` (no broken link or
reference), the generated configuration page matches the code, README.md stays short and its links
resolve, and every command and code block of README.md, the quick start and the API page runs.

Runnable blocks are marked in the Markdown by a comment on the line before the fence, invisible in the
rendered page:

    <!-- test: run -->                                   run the block as written
    <!-- test: run; rgbd_dataset_freiburg1_desk={tiny} -->   ... with that path replaced by the tiny scene
    <!-- test: setup (...) -->                           a set-up command: checked against .ci/run, not run

A block is run as the reader sees it, parametrised only by paths: bash lines one command each, ``lsw`` as
``python -m lsw`` of this checkout, ``pip install -e ...`` checked to be a set-up command and not run
(the environment is already installed); Python blocks in a fresh interpreter. Every bash / Python block
of README.md and docs/getting-started.md must carry a marker, so a new one cannot escape the test.
"""
from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CHECKED = [REPO / "README.md", REPO / "docs" / "getting-started.md", REPO / "docs" / "api.md"]
MUST_MARK = [REPO / "README.md", REPO / "docs" / "getting-started.md"]
SETUP_INSTALLS = {"pip install -e .", 'pip install -e ".[test]"'}
_FENCE = re.compile(r"^```(\w*)\s*$")
_MARK = re.compile(r"^<!-- test: (run|setup)([^>]*)-->\s*$")


def fenced_blocks(path: Path) -> list:
    """(line number, marker or None, marker options, language, code) of every fenced block of ``path``."""
    lines = path.read_text(encoding="utf-8").splitlines()
    out, i = [], 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m or not m.group(1):
            i += 1
            continue
        end = next(k for k in range(i + 1, len(lines)) if lines[k].startswith("```"))
        mark = _MARK.match(lines[i - 1]) if i > 0 else None
        out.append((i + 1, mark.group(1) if mark else None, (mark.group(2) if mark else "").strip(" ;"),
                    m.group(1), "\n".join(lines[i + 1:end])))
        i = end + 1
    return out


def substitutions(options: str, tiny: Path) -> dict:
    """``a={tiny}; b={tiny}`` -> {a: tiny path, ...}: only whole paths are replaced."""
    subs = {}
    for item in filter(None, (x.strip() for x in options.split(";"))):
        old, new = item.split("=", 1)
        assert new == "{tiny}", f"substitution {item!r}: only a path -> {{tiny}} is allowed"
        subs[old.strip()] = str(tiny)
    return subs


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run(cmd: list, cwd: Path, timeout: int = 600) -> str:
    res = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res.stdout + res.stderr


def bash_commands(code: str) -> list:
    """The commands of a bash block: one a line, comments and blank lines skipped, ``&&`` split."""
    cmds = []
    for line in code.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            cmds += [c.strip() for c in line.split("&&")]
    return cmds


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A folder the blocks run in (relative paths land there) and the tiny synthetic scene."""
    from lsw.io.synthetic import generate_sequence
    root = tmp_path_factory.mktemp("docs")
    tiny = generate_sequence(root / "tiny_scene", size="tiny", seed=0)
    return root, tiny


def test_readme_is_short_and_its_links_resolve():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 150
    for target in re.findall(r"\]\(((?:docs/)[^)\s]+)\)", text) + re.findall(r'src="(docs/[^"]+)"', text):
        path, _, anchor = target.partition("#")
        assert (REPO / path).is_file(), target
        if anchor:
            headings = re.findall(r"^#+ (.+)$", (REPO / path).read_text(encoding="utf-8"), re.M)
            slugs = {re.sub(r"[^\w\- ]", "", h.lower()).strip().replace(" ", "-") for h in headings}
            assert anchor in slugs, f"{target}: no heading with that anchor ({sorted(slugs)})"
    assert (REPO / "docs" / "images" / "trajectory.png").stat().st_size < 200_000


def test_every_block_of_readme_and_quick_start_is_marked():
    for path in MUST_MARK:
        for line, mark, _, lang, _ in fenced_blocks(path):
            if lang in ("bash", "sh", "python", "console"):
                assert mark is not None, f"{path.name}:{line}: a {lang} block without <!-- test: run --> marker"


def test_setup_commands_are_those_ci_runs():
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    for path in MUST_MARK:
        for line, mark, _, lang, code in fenced_blocks(path):
            for cmd in bash_commands(code) if lang == "bash" else []:
                if cmd.startswith("pip install"):
                    assert cmd in SETUP_INSTALLS, f"{path.name}:{line}: {cmd!r} is not a set-up command"
                if mark == "setup" and not cmd.startswith("pip install"):
                    assert cmd in ci, f"{path.name}:{line}: {cmd!r} is not what .ci/run runs"
    assert 'pip install -q -e ".[test]" && python -m pytest -q tests' in ci


def test_documented_commands_and_code_run(workspace):
    root, tiny = workspace
    done = set()
    seconds = {}          # printed at the end (pytest -s): what the documentation's commands cost
    for path in CHECKED:
        for line, mark, options, lang, code in fenced_blocks(path):
            if mark != "run":
                continue
            for old, new in substitutions(options, tiny).items():
                code = code.replace(old, new)
            if lang == "python":
                t0 = time.perf_counter()
                _run([sys.executable, "-c", code], root)
                seconds[f"{path.name}:{line} (python)"] = time.perf_counter() - t0
                continue
            assert lang == "bash", f"{path.name}:{line}: cannot run a {lang} block"
            for cmd in bash_commands(code):
                if cmd.startswith("pip install"):
                    assert cmd in SETUP_INSTALLS, f"{path.name}:{line}: {cmd!r}"
                    continue
                if cmd in done:          # the same command in an earlier page: its outputs are there
                    continue
                argv = shlex.split(cmd)
                assert argv[0] == "lsw", f"{path.name}:{line}: only lsw commands run here, got {cmd!r}"
                t0 = time.perf_counter()
                out = _run([sys.executable, "-m", "lsw"] + argv[1:], root)
                seconds[f"{path.name}:{line} {cmd}"] = time.perf_counter() - t0
                assert "Traceback" not in out, out[-2000:]
                done.add(cmd)
    print("".join(f"\n{v:7.1f} s  {k}" for k, v in seconds.items()))
    assert (root / "runs" / "desk" / "eval.md").is_file() and (root / "runs" / "room" / "trajectory.txt").is_file()


def test_configuration_page_is_generated_from_the_code():
    sys.path.insert(0, str(REPO))
    from scripts.gen_docs import PAGE, render
    text = PAGE.read_text(encoding="utf-8")
    assert render(text) == text, "docs/configuration.md is stale: run python scripts/gen_docs.py"
    for name in ("tracking.method", "loop.closure.pgo_robust", "run.deterministic"):
        assert f"`{name}`" in text


def test_mkdocs_build_strict(tmp_path):
    missing = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
               if importlib.util.find_spec(m.split(".")[0]) is None]
    if missing:
        pytest.skip(f"mkdocs not installed ({', '.join(missing)}): pip install -e \".[docs]\"")
    env = _env()
    env["NO_MKDOCS_2_WARNING"] = "1"
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(REPO / "mkdocs.yml"),
                          "-d", str(tmp_path / "site")], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    assert (tmp_path / "site" / "api" / "index.html").is_file()
    api = (tmp_path / "site" / "api" / "index.html").read_text(encoding="utf-8")
    assert "open_dataset" in api and "Renderer" in api and "resolve_config" in api   # docstrings rendered
