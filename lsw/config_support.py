"""Helpers of ``lsw.config`` (the one config module): the per-field value checks its dataclasses declare,
reading YAML preset files with ``inherit_from`` (one parent or a list, merged in order) and remembering
which file gave each key (:func:`load_raw_sourced`), and the description of every key — type, default,
check and the comment next to it in lsw/config.py (:func:`describe_fields`), which ``lsw config`` and the
documentation's configuration page print.

YAML files are untrusted (:func:`read_yaml_file`, also used for a dataset's intrinsics.yaml): safe_load only,
size, nesting and alias expansion bounded before anything walks or prints the loaded values."""
from __future__ import annotations

import dataclasses
import inspect
import io
import tokenize
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from lsw.io.text_file import read_text_file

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


# ------------------------------------------------------------------------------ typed dataclass building

def check_value(value, typ, key: str, source: str):
    """``value`` checked against the annotation ``typ`` (float, int, bool, str, Optional / Union, list, Any) of
    config key ``key``: returned as that type (an int for a float field becomes a float); ValueError
    "<source>: <key> must be ..." otherwise."""
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{source}: {key} must be a number, got {value!r}")
        return float(value)
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{source}: {key} must be an integer, got {value!r}")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{source}: {key} must be true or false, got {value!r}")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ValueError(f"{source}: {key} must be a string, got {value!r}")
        return value
    origin = typing.get_origin(typ)
    if origin is typing.Union:
        args = typing.get_args(typ)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return check_value(value, a, key, source)
            except ValueError as exc:
                errors.append(exc)
        raise errors[0] if errors else ValueError(f"{source}: {key} has an invalid value {value!r}")
    if origin in (list, tuple):
        (elem,) = typing.get_args(typ)[:1] or (object,)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{source}: {key} must be a list, got {value!r}")
        return [check_value(v, elem, f"{key}[{i}]", source) for i, v in enumerate(value)]
    if typ is object or typ is typing.Any:
        return value
    raise ValueError(f"{source}: {key} has an unsupported type {typ}")


def build_dataclass(cls, data: dict, source: str, prefix: str = ""):
    """Instantiate dataclass ``cls`` from ``data``, validating every key and type."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: {prefix.rstrip('.') or 'config'} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if k not in names:
            raise ValueError(f"{source}: unknown key {key!r} (known: {', '.join(sorted(names))})")
        typ = hints[k]
        if dataclasses.is_dataclass(typ):
            kwargs[k] = build_dataclass(typ, v, source, key + ".")
        else:
            kwargs[k] = check_value(v, typ, key, source)
    return cls(**kwargs)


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


def _leaves(data: dict, prefix: str = ""):
    """Dotted keys of the non-mapping values of ``data``."""
    for k, v in data.items():
        if isinstance(v, dict) and v:
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}"


def load_raw(path: Path, chain: tuple = ()) -> dict:
    """The merged mapping of preset file ``path`` with its ``inherit_from`` parents (no validation)."""
    return load_raw_sourced(path, chain)[0]


def load_raw_sourced(path: Path, chain: tuple = ()) -> tuple:
    """(merged mapping, {dotted key: the file whose value it holds}, [the files read: ``path``, then its
    parents depth first in inherit_from order, each once]) of preset file ``path``: parents merged in
    order, later ones overriding earlier ones, the file's own keys overriding all."""
    if path in chain:
        raise ValueError(f"{path}: inherit_from cycle ({' -> '.join(str(c) for c in chain + (path,))})")
    data = _read_yaml(path)
    parent = data.pop("inherit_from", None)
    own = {key: path for key in _leaves(data)}
    if parent is None:
        return data, own, [path]
    parents = [parent] if isinstance(parent, str) else parent
    if not isinstance(parents, list) or not parents or not all(isinstance(p, str) for p in parents):
        raise ValueError(f"{path}: inherit_from must be a file name or a list of file names, got {parent!r}")
    merged: dict = {}
    sources: dict = {}
    files = [path]
    for p in parents:          # later parents override earlier ones, the file's own keys override all
        try:
            parent_path = resolve_preset(p, path.parent)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"{path}: inherit_from: {exc}") from None
        try:
            parent_data, parent_sources, parent_files = load_raw_sourced(parent_path, chain + (path,))
        except ValueError as exc:
            text = str(exc)
            raise ValueError(text if str(path) in text else f"{path}: inherit_from {p}: {text}") from None
        merged = _merge(merged, parent_data)
        sources.update(parent_sources)
        files += [f for f in parent_files if f not in files]
    merged = _merge(merged, data)
    sources.update(own)
    return merged, {key: sources[key] for key in _leaves(merged) if key in sources}, files


# -------------------------------------------------------------------------------- key descriptions

@dataclass(frozen=True)
class KeyInfo:
    """One config key: dotted ``key``, ``type`` (int, float, bool, str), ``default`` (the dataclass
    default), ``check`` (the range / choices text of its :class:`Check`, "" if none), ``meaning`` (the
    comment beside the field in its dataclass), ``section_doc`` (the docstring of the dataclass it is in)."""
    key: str
    type: str
    default: object
    check: str
    meaning: str
    section_doc: str


def field_comments(cls) -> dict:
    """{field name: its comment} from the source of dataclass ``cls``: the comment on the field's line and
    the comment-only lines below it indented further than the field (a comment-only line at the fields'
    indentation heads the next fields and belongs to none)."""
    lines = inspect.getsource(cls)
    comments: dict = {}
    fields = {f.name for f in dataclasses.fields(cls)}
    current, field_col, line_of = None, None, {}
    tokens = list(tokenize.generate_tokens(io.StringIO(lines).readline))
    for i, tok in enumerate(tokens):
        if tok.type == tokenize.NAME and tok.string in fields and i + 1 < len(tokens) \
                and tokens[i + 1].string == ":" and tok.start[0] not in line_of \
                and (i == 0 or tokens[i - 1].type in (tokenize.INDENT, tokenize.NEWLINE, tokenize.DEDENT,
                                                      tokenize.NL, tokenize.COMMENT)):
            current, field_col = tok.string, tok.start[1]
            line_of[tok.start[0]] = current
        elif tok.type == tokenize.COMMENT and current is not None:
            text = tok.string.lstrip("#").strip()
            own_line = tok.line[:tok.start[1]].strip() == ""
            if own_line and tok.start[1] <= field_col:
                current = None            # a heading of the next fields
                continue
            comments[current] = f"{comments[current]} {text}" if current in comments else text
    return comments


def describe_fields(cls, prefix: str = "", section_doc: str = "") -> list:
    """:class:`KeyInfo` of every leaf field of dataclass ``cls`` (nested dataclasses walked in order)."""
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    doc = inspect.cleandoc(cls.__doc__ or "") if cls.__doc__ and not cls.__doc__.startswith(cls.__name__ + "(") \
        else section_doc
    out = []
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        if dataclasses.is_dataclass(typ):
            out.extend(describe_fields(typ, f"{prefix}{f.name}.", doc))
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        check = f.metadata.get("check")
        out.append(KeyInfo(f"{prefix}{f.name}", getattr(typ, "__name__", str(typ)), default,
                           check.text if check is not None else "", comments.get(f.name, ""), doc))
    return out


def preset_summary(path: Path) -> str:
    """The leading comment block of a preset file, as one paragraph."""
    lines = []
    for line in read_text_file(path, MAX_YAML_BYTES, "a YAML config").splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(x for x in lines if x)
