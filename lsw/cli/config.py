"""``lsw config``: what a preset resolves to and what every key means.

    lsw config show PRESET [--set KEY=VALUE ...]   every key after inherit_from, with the file that set it
    lsw config keys [--section PREFIX] [--markdown] every key: type, default, allowed values, meaning
    lsw config presets [--markdown]                 every preset: its parents and what it is for

The key list comes from lsw/config.py (``lsw.config.config_keys``: the dataclasses, their checks and the
comments beside each field), the defaults from lsw/configs/base.yaml and the sources from
``lsw.config.resolve_config`` — the same functions the documentation's configuration page is generated from.
"""
from __future__ import annotations

from pathlib import Path

import yaml

from lsw.config import PRESET_DIR, config_keys, load_config, resolve_config
from lsw.config_support import load_raw_sourced, preset_summary, resolve_preset


def add_parser(subparsers):
    p = subparsers.add_parser("config", help="show a preset fully resolved, or every config key and its meaning",
                              description="Inspect lsw's configuration: presets (lsw/configs/*.yaml) with "
                                          "inherit_from resolved, and every key's type, default and meaning.")
    sub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = sub.add_parser("show", help="every key of PRESET (inheritance applied) with the file that set it")
    show.add_argument("preset", metavar="PRESET", help="preset name (tum, cpu, ...) or a YAML file")
    show.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                      help="apply an override as lsw run does (repeatable)")
    keys = sub.add_parser("keys", help="every key with its type, default (base.yaml), allowed values and meaning")
    keys.add_argument("--section", default="", metavar="PREFIX", help="only keys starting with PREFIX (e.g. tracking)")
    keys.add_argument("--markdown", action="store_true", help="a Markdown table (the documentation's page)")
    presets = sub.add_parser("presets", help="every preset with its parents and what it is for")
    presets.add_argument("--markdown", action="store_true", help="a Markdown table (the documentation's page)")
    p.set_defaults(func=run, uses_warp=False)
    return p


def format_value(value) -> str:
    """A value as YAML writes it inline (true, 0.0001, fast, [1, 2])."""
    return yaml.safe_dump([value], default_flow_style=True, width=10_000).strip()[1:-1]


def source_label(source) -> str:
    """A preset file as its name when it is one of lsw's presets, else its path; "--set" and "default" as is."""
    if isinstance(source, Path):
        return source.name if source.parent == PRESET_DIR else str(source)
    return "lsw/config.py default" if source == "default" else str(source)


def show_text(preset: str, overrides=()) -> str:
    """The resolved configuration of ``preset`` as YAML, each key's source as a comment beside it."""
    cfg, sources = resolve_config(preset, list(overrides))
    path = resolve_preset(preset)
    files = ", ".join(source_label(p) for p in inherit_files(path))
    lines = [f"# {preset} ({path}) with inherit_from resolved: reads {files}",
             "# (a file's own keys win over its parents', a later parent's over an earlier one's); each value's "
             "source on its right"]
    section = None
    data = cfg.to_dict()
    rows = []
    for info in config_keys():
        parts = info.key.split(".")
        node = data
        for part in parts:
            node = node[part]
        rows.append((parts, format_value(node), source_label(sources[info.key])))
    width = max(2 * (len(parts) - 1) + len(parts[-1]) + 2 + len(v) for parts, v, _ in rows)
    for parts, value, source in rows:
        for depth in range(len(parts) - 1):
            head = tuple(parts[:depth + 1])
            if section is None or section[:depth + 1] != head:
                lines.append("  " * depth + f"{parts[depth]}:")
        section = tuple(parts[:-1])
        text = "  " * (len(parts) - 1) + f"{parts[-1]}: {value}"
        lines.append(f"{text:<{width}}  # {source}")
    return "\n".join(lines) + "\n"


def inherit_files(path: Path) -> list:
    """The preset files ``path`` reads: itself, then its inherit_from parents depth first (each once)."""
    return load_raw_sourced(path)[2]


def _key_rows(section: str = "") -> list:
    """(key, type, default, allowed values, meaning) of every key starting with ``section``: the default is
    base.yaml's value (what every preset starts from), with the Python dataclass default where it differs."""
    base = load_config("base").to_dict()
    rows = []
    for info in config_keys():
        if not info.key.startswith(section):
            continue
        node = base
        for part in info.key.split("."):
            node = node[part]
        default = format_value(node)
        if node != info.default:
            default += f" (Config(): {format_value(info.default)})"
        rows.append((info.key, info.type, default, info.check, info.meaning))
    return rows


def keys_text(section: str = "") -> str:
    rows = _key_rows(section)
    if not rows:
        raise ValueError(f"no config key starts with {section!r} (sections: tracking, mapping, submaps, loop, run)")
    width = max(len(r[0]) for r in rows)
    out = []
    for key, typ, default, check, meaning in rows:
        allowed = f", {check}" if check else ""
        out.append(f"{key:<{width}}  {typ} = {default}{allowed}\n{'':<{width}}  {meaning}")
    return "\n".join(out) + "\n"


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def keys_markdown() -> str:
    """Every key as Markdown: one table per section, headed by the section dataclass's docstring."""
    out = []
    section = None
    docs = {info.key: info.section_doc for info in config_keys()}
    for key, typ, default, check, meaning in _key_rows():
        head = key.rsplit(".", 1)[0] if "." in key else "(top level)"
        if head != section:
            section = head
            doc = docs[key] if "." in key else "The preset's name."
            out += ["", f"### `{head}`", "", _md(doc), "",
                    "| key | type | default | allowed | meaning |", "|---|---|---|---|---|"]
        out.append(f"| `{key}` | {typ} | `{_md(default)}` | {_md(check)} | {_md(meaning)} |")
    return "\n".join(out).lstrip("\n") + "\n"


def _presets() -> list:
    return sorted(PRESET_DIR.glob("*.yaml"))


def presets_text() -> str:
    out = []
    for path in _presets():
        parents = ", ".join(p.stem for p in inherit_files(path)[1:])
        out.append(f"{path.stem} ({'reads ' + parents if parents else 'the root'})\n    {preset_summary(path)}")
    return "\n".join(out) + "\n"


def presets_markdown() -> str:
    lines = ["| preset | reads (after itself, in order) | what it is |", "|---|---|---|"]
    for path in _presets():
        parents = ", ".join(f"`{p.stem}`" for p in inherit_files(path)[1:]) or "—"
        lines.append(f"| `{path.stem}` | {parents} | {_md(preset_summary(path))} |")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    if args.config_command == "show":
        print(show_text(args.preset, args.overrides), end="")
    elif args.config_command == "keys":
        print(keys_markdown() if args.markdown else keys_text(args.section), end="")
    else:
        print(presets_markdown() if args.markdown else presets_text(), end="")
    return 0
