"""Helpers of ``lsw.config`` (the one config module): the per-field value checks its dataclasses declare,
and reading YAML preset files with ``inherit_from`` (one parent or a list, merged in order).

YAML files are untrusted (:func:`read_yaml_file`, also used for a dataset's intrinsics.yaml): safe_load only,
size, nesting and alias expansion bounded before anything walks or prints the loaded values."""
from __future__ import annotations

from dataclasses import field
from pathlib import Path

import yaml

from lsw.io.text_file import checked_file_size, read_text_file  # noqa: F401 (checked_file_size: re-exported)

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


_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # libyaml's (same safe constructors, ~20x faster)
MAX_YAML_BYTES = 1 << 20        # a config / intrinsics file is a few kB
MAX_YAML_DEPTH = 64             # nesting of flow collections ([ / {) and of the loaded structure
MAX_YAML_NODES = 100_000        # values after alias expansion (a "billion laughs" file expands to 10^9)


def _flow_depth(text: str) -> int:
    """Deepest nesting of [ / { outside quotes and comments (a quick scan before PyYAML, whose parser is
    recursive and slow on deep nesting)."""
    depth = best = 0
    quote = None
    comment = False
    for ch in text:
        if comment:
            comment = ch != "\n"
        elif quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            comment = True
        elif ch in "[{":
            depth += 1
            best = max(best, depth)
        elif ch in "]}":
            depth = max(0, depth - 1)
    return best


def _check_size(data, path) -> None:
    """Refuse structures deeper than MAX_YAML_DEPTH or with more than MAX_YAML_NODES values counting
    each alias use (what printing or validating it would walk). Linear in the distinct nodes: the
    (expanded size, height) of a shared node is computed once."""
    memo: dict = {}

    def measure(node, depth):
        if depth > MAX_YAML_DEPTH:
            raise ValueError(f"{path}: nested deeper than {MAX_YAML_DEPTH} levels")
        if isinstance(node, dict):
            children = [x for kv in node.items() for x in kv]
        elif isinstance(node, (list, tuple, set)):
            children = list(node)
        else:
            return 1, 0
        key = id(node)
        if key not in memo:
            size, height = 1, 0
            for child in children:
                s, h = measure(child, depth + 1)
                size, height = size + s, max(height, h + 1)
                if size > MAX_YAML_NODES:
                    raise ValueError(f"{path}: more than {MAX_YAML_NODES} values (after expanding aliases); "
                                     f"not a config")
            memo[key] = (size, height)
        size, height = memo[key]
        if depth + height > MAX_YAML_DEPTH:
            raise ValueError(f"{path}: nested deeper than {MAX_YAML_DEPTH} levels")
        return size, height

    measure(data, 0)


def read_yaml_file(path) -> object:
    """``yaml.safe_load`` (libyaml's CSafeLoader where PyYAML has it) of a file from a stranger: at most MAX_YAML_BYTES of UTF-8, flow nesting at most
    MAX_YAML_DEPTH, at most MAX_YAML_NODES values after alias expansion; every problem is a one-line
    ValueError naming the file (FileNotFoundError if missing)."""
    path = Path(path)
    text = read_text_file(path, MAX_YAML_BYTES, "a YAML config", reject_nul=True)
    if _flow_depth(text) > MAX_YAML_DEPTH:
        raise ValueError(f"{path}: nested deeper than {MAX_YAML_DEPTH} levels")
    try:
        data = yaml.load(text, Loader=_SAFE_LOADER)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: invalid YAML ({str(exc).splitlines()[0]})") from None
    except (ValueError, RecursionError, OverflowError) as exc:   # e.g. an integer of > 4300 digits
        raise ValueError(f"{path}: invalid YAML value ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    _check_size(data, path)
    return data


def _read_yaml(path: Path) -> dict:
    data = read_yaml_file(path)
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
        try:
            parent_path = resolve_preset(p, path.parent)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"{path}: inherit_from: {exc}") from None
        try:
            parent_data = load_raw(parent_path, chain + (path,))
        except ValueError as exc:
            text = str(exc)
            raise ValueError(text if str(path) in text else f"{path}: inherit_from {p}: {text}") from None
        merged = _merge(merged, parent_data)
    return _merge(merged, data)
