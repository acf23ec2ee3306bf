"""Helpers of ``lsw.config`` (the one config module): the per-field value checks its dataclasses declare,
and reading YAML preset files with ``inherit_from`` (one parent or a list, merged in order)."""
from __future__ import annotations

from dataclasses import field
from pathlib import Path

import yaml

PRESET_DIR = Path(__file__).resolve().parent / "configs"


# ------------------------------------------------------------------------------------ value checks

class Check:
    """A range or choice check of one config field: ``test(value) -> bool``; ``text`` completes the
    error message "KEY must be <text>, got VALUE"."""

    __slots__ = ("test", "text")

    def __init__(self, test, text: str):
        self.test = test
        self.text = text

    def __call__(self, value) -> bool:
        return bool(self.test(value))

    def __repr__(self) -> str:
        return f"Check({self.text})"


def at_least(lo) -> Check:
    return Check(lambda v: v >= lo, f">= {lo}")


def greater(lo) -> Check:
    return Check(lambda v: v > lo, f"> {lo}")


def between(lo, hi, *, open_lo: bool = False, open_hi: bool = False) -> Check:
    """lo ≤ v ≤ hi (``open_lo`` / ``open_hi``: strict)."""
    def test(v):
        return (v > lo if open_lo else v >= lo) and (v < hi if open_hi else v <= hi)
    return Check(test, f"in {'(' if open_lo else '['}{lo}, {hi}{')' if open_hi else ']'}")


def one_of(*choices) -> Check:
    return Check(lambda v: v in choices, "one of " + ", ".join(repr(c) for c in choices))


POSITIVE = greater(0)                 # learning rates, distances that must not vanish
NON_NEGATIVE = at_least(0)            # factors, thresholds, weights, counts (0 often = off / all)
FRACTION = between(0, 1)


def checked(default, check: Check):
    """A dataclass field with ``default`` and the value check that :func:`validate` applies.
    Float fields must also be finite (checked for every float field)."""
    return field(default=default, metadata={"check": check})


# ----------------------------------------------------------------------------------- preset files

def resolve_preset(name_or_path, relative_to: Path | None = None) -> Path:
    p = Path(name_or_path)
    candidates = []
    if relative_to is not None and not p.is_absolute():
        candidates.append(relative_to / p)
    candidates.append(p)
    if p.suffix == "" and len(p.parts) == 1:
        candidates.append(PRESET_DIR / f"{p.name}.yaml")
    if len(p.parts) == 1:
        candidates.append(PRESET_DIR / p.name)
    for c in candidates:
        if c.is_file():
            return c.resolve()
    presets = ", ".join(sorted(q.stem for q in PRESET_DIR.glob("*.yaml")))
    raise FileNotFoundError(f"config {name_or_path!s}: no such file or preset (presets: {presets})")


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: invalid YAML ({str(exc).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def load_raw(path: Path, chain: tuple = ()) -> dict:
    if path in chain:
        raise ValueError(f"{path}: inherit_from cycle ({' -> '.join(str(c) for c in chain + (path,))})")
    data = _read_yaml(path)
    parent = data.pop("inherit_from", None)
    if parent is None:
        return data
    parents = [parent] if isinstance(parent, str) else parent
    if not isinstance(parents, list) or not parents or not all(isinstance(p, str) for p in parents):
        raise ValueError(f"{path}: inherit_from must be a file name or a list of file names, got {parent!r}")
    merged: dict = {}
    for p in parents:          # later parents override earlier ones, the file's own keys override all
        merged = _merge(merged, load_raw(resolve_preset(p, path.parent), chain + (path,)))
    return _merge(merged, data)
