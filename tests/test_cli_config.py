"""``lsw config show / keys / presets``: the resolved preset with each key's source, every key's type,
default and meaning (lsw.config.resolve_config / config_keys, the functions the docs page is built from)."""
from __future__ import annotations

import yaml

from lsw.cli import main
from lsw.config import PRESET_DIR, config_keys, load_config, resolve_config


def _run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def _source_of(text: str, key: str) -> str:
    """The source comment of dotted ``key`` in ``lsw config show`` output (indentation gives the nesting)."""
    stack = []
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        depth = (len(line) - len(line.lstrip())) // 2
        name = line.strip().split(":", 1)[0]
        stack[depth:] = [name]
        if ".".join(stack) == key:
            return line.split("#", 1)[1].strip()
    raise KeyError(key)


def test_show_prints_the_resolved_preset_with_sources(capsys):
    rc, out, _ = _run(capsys, "config", "show", "cpu")
    assert rc == 0
    assert yaml.safe_load(out) == load_config("cpu").to_dict()     # the comments aside, it is the config
    assert _source_of(out, "run.downscale") == "cpu.yaml"
    assert _source_of(out, "tracking.method") == "fast.yaml"           # the later parent of tum.yaml wins
    assert _source_of(out, "tracking.lambda_color") == "base.yaml"
    assert _source_of(out, "loop.registration.gn_levels") == "lsw/config.py default"   # no file sets it
    assert "reads cpu.yaml, tum.yaml, tum-paper.yaml, base.yaml, fast.yaml" in out


def test_show_names_user_files_and_overrides(capsys, tmp_path):
    mine = tmp_path / "mine.yaml"
    mine.write_text("inherit_from: tum\nmapping:\n  iterations: 7\n")
    rc, out, _ = _run(capsys, "config", "show", str(mine), "--set", "tracking.gn_levels=2")
    assert rc == 0
    data = yaml.safe_load(out)
    assert data["mapping"]["iterations"] == 7 and data["tracking"]["gn_levels"] == 2
    assert _source_of(out, "mapping.iterations") == str(mine)
    assert _source_of(out, "tracking.gn_levels") == "--set"
    assert _source_of(out, "tracking.cull") == "fast.yaml"


def test_show_reports_bad_input_in_one_line(capsys, tmp_path):
    rc, _, err = _run(capsys, "config", "show", "no-such-preset")
    assert rc == 1 and "no such file or preset" in err and len(err.strip().splitlines()) == 1
    rc, _, err = _run(capsys, "config", "show", "tum", "--set", "tracking.nope=1")
    assert rc == 1 and "unknown key 'tracking.nope'" in err


def test_resolve_config_sources_cover_every_key():
    cfg, sources = resolve_config("demo")
    keys = [k.key for k in config_keys()]
    assert set(sources) == set(keys)
    assert sources["name"].name == "demo.yaml"
    assert cfg == load_config("demo")


def test_keys_lists_every_key_with_type_default_and_meaning(capsys):
    rc, out, _ = _run(capsys, "config", "keys")
    assert rc == 0
    infos = config_keys()
    assert len(infos) > 100 and all(k.meaning for k in infos)    # every key says what it is
    for info in infos:
        assert f"\n{info.key} " in "\n" + out, info.key
    assert "tracking.method" in out and "one of 'gn', 'adam'" in out
    # the default is base.yaml's; where Python's dataclass default differs, both are shown
    line = next(x for x in out.splitlines() if x.startswith("tracking.cull "))
    assert "bool = false (Config(): true)" in line
    rc, out, _ = _run(capsys, "config", "keys", "--section", "submaps")
    assert rc == 0 and all(x.startswith(("submaps.", " ")) for x in out.splitlines())
    rc, _, err = _run(capsys, "config", "keys", "--section", "nosuch")
    assert rc == 1 and "no config key starts with 'nosuch'" in err


def test_presets_lists_every_preset_with_its_parents(capsys):
    rc, out, _ = _run(capsys, "config", "presets")
    assert rc == 0
    for path in PRESET_DIR.glob("*.yaml"):
        assert f"\n{path.stem} (" in "\n" + out
    assert "cpu (reads tum, tum-paper, base, fast)" in out
    rc, out, _ = _run(capsys, "config", "presets", "--markdown")
    assert rc == 0 and out.startswith("| preset |") and "| `tum-paper` | `base` |" in out
