"""The batch SPEC file (``lsw batch SPEC.yaml``): parsing, validation and expansion into jobs.

    spec = load_spec("suite.yaml")                    # BatchSpec; ValueError naming the bad key
    jobs = plan_jobs(spec, default_preset=...)        # [Job], every config validated before any job runs

SPEC (YAML, read with a SafeLoader that also rejects duplicate keys; every key checked, unknown keys
are errors)::

    datasets:                     # required: folders or globs (relative to the SPEC file's folder)
      - data/scene_a
      - {path: data/tum/*, preset: tum, name: null, stride: 1, max_frames: null}
    configs:                      # name -> {preset, set, grid}; default: {default: {}}
      default: {}
      fast: {preset: cpu, set: {tracking.iterations: 30}}
      sweep: {grid: {tracking.iterations: [20, 40]}}     # one config per combination
    repeats: 1                    # runs of every (dataset, config); repeat k adds k to run.seed and
                                  # loop.closure.seed
    device: cpu                   # cpu, cuda:N, all (every visible GPU) or a list of cuda:N
    stride: 1                     # defaults of the per-dataset stride / max_frames
    max_frames: null
    eval: {refine_iterations: 0, mesh: false, report: false}
                                  # options of lsw eval (lsw.eval.run_eval.evaluate_run keywords, same
                                  # defaults: refine_iterations / mesh_views / mesh_points null = the
                                  # paper's on CUDA, scaled down on the CPU; lpips, mesh, ...) and report

Preset of a job: the config's ``preset`` if it names one, else the dataset's, else the one ``lsw run``
picks for the dataset kind (``default_preset``). A glob matching no folder is an error; a listed folder
that does not exist (or is not a dataset) becomes a failed job, so the rest of the suite still runs.
"""
from __future__ import annotations

import glob
import hashlib
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import yaml

from lsw.io.recordings import is_recording

MAX_JOBS = 100000
_TOP_KEYS = ("datasets", "configs", "repeats", "device", "stride", "max_frames", "eval")
_DATASET_KEYS = ("path", "preset", "name", "stride", "max_frames")
_CONFIG_KEYS = ("preset", "set", "grid")
# evaluate_run parameters a SPEC may not set (per job, or not options of the evaluation)
_EVAL_FIXED = ("run_dir", "dataset", "device", "gt_mesh", "refine_config", "progress", "refine_callback")
# value checks of evaluate_run options beyond their type (others: integers >= 0, numbers > 0)
_EVAL_CHECKS = {
    "refine_downscale": ("an integer >= 1", lambda v: v >= 1),
    "mesh_points": ("an integer >= 1", lambda v: v >= 1),
    "holdout_every": ("0 or an integer >= 2", lambda v: v == 0 or v >= 2),
}


# evaluate_run options whose default None means "chosen per device" (lsw.eval.eval_defaults): integers or null
_EVAL_DEVICE_DEFAULTS = ("refine_iterations", "mesh_views", "mesh_points")


def eval_options() -> dict:
    """{option: default} of the evaluation a job runs: the keyword options of
    lsw.eval.run_eval.evaluate_run (what ``lsw eval`` passes, same defaults; None = chosen per device)
    and ``report`` (write report.html, as ``lsw eval`` without --no-report)."""
    import inspect
    from lsw.eval.run_eval import evaluate_run
    opts = {name: p.default for name, p in inspect.signature(evaluate_run).parameters.items()
            if name not in _EVAL_FIXED and p.default is not inspect.Parameter.empty
            and (isinstance(p.default, (bool, int, float)) or name in _EVAL_DEVICE_DEFAULTS)}
    opts["report"] = True
    return opts


def _parse_eval(source, ev) -> dict:
    ev = {} if ev is None else ev
    if not isinstance(ev, dict):
        _fail(source, "eval", f"must be a mapping of lsw eval options, got {ev!r}")
    defaults = eval_options()
    _unknown(source, "eval.", ev, tuple(defaults))
    out = dict(defaults)
    for k, v in ev.items():
        d = 0 if k in _EVAL_DEVICE_DEFAULTS else defaults[k]
        if v is None and k in _EVAL_DEVICE_DEFAULTS:
            out[k] = None
            continue
        if isinstance(d, bool):
            ok, text = isinstance(v, bool), "true or false"
        elif isinstance(d, int):
            text, test = _EVAL_CHECKS.get(k, ("an integer >= 0", lambda x: x >= 0))
            ok = isinstance(v, int) and not isinstance(v, bool) and test(v)
        else:
            text, test = _EVAL_CHECKS.get(k, ("a number > 0", lambda x: x > 0))
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and test(v)
            v = float(v) if ok else v
        if not ok:
            _fail(source, f"eval.{k}", f"must be {text}, got {v!r}")
        out[k] = v
    return out


class _StrictSafeLoader(yaml.SafeLoader):
    """yaml.SafeLoader (no Python objects) that refuses a key given twice in one mapping."""


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, (str, int, float, bool)):
            continue        # an unhashable / odd key: construct_mapping reports it
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_StrictSafeLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


@dataclass
class DatasetEntry:
    path: Path            # absolute folder (may not exist: the job then fails)
    name: str             # unique short name (table rows, job folders)
    preset: str | None
    stride: int
    max_frames: int | None


@dataclass
class ConfigEntry:
    name: str                         # e.g. "fast" or "sweep[tracking.iterations=20]"
    preset: str | None
    overrides: list = field(default_factory=list)   # ["key=<json value>", ...] as ``--set`` takes them


@dataclass
class BatchSpec:
    source: str                       # the SPEC file (error messages)
    datasets: list
    configs: list
    repeats: int
    devices: list                     # ["cpu"] | ["cuda:0", ...] | ["all"]
    eval: dict


@dataclass
class Job:
    """One (dataset, config, repeat): everything a worker needs, as plain JSON-able fields."""
    id: str                           # folder name under OUT/runs
    dataset: str                      # absolute dataset folder
    dataset_name: str
    config_name: str
    repeat: int
    config: dict | None               # the resolved, validated Config as a dict (None: dataset unusable)
    stride: int
    max_frames: int | None
    eval: dict
    error: str | None = None          # set when the job cannot run (missing / unreadable dataset)

    def fingerprint(self) -> str:
        """sha256 of what determines the job's results (dataset, frames, config, eval options)."""
        key = {"dataset": self.dataset, "stride": self.stride, "max_frames": self.max_frames,
               "config": self.config, "eval": self.eval}
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        return {"id": self.id, "dataset": self.dataset, "dataset_name": self.dataset_name,
                "config_name": self.config_name, "repeat": self.repeat, "config": self.config,
                "stride": self.stride, "max_frames": self.max_frames, "eval": self.eval, "error": self.error,
                "fingerprint": self.fingerprint()}


def _fail(source, key, what):
    raise ValueError(f"{source}: {key}: {what}")


def _int(source, key, v, lo, allow_none=False):
    if v is None and allow_none:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        _fail(source, key, f"must be an integer >= {lo}{' or null' if allow_none else ''}, got {v!r}")
    return v


def _str(source, key, v, allow_none=True):
    if v is None and allow_none:
        return None
    if not isinstance(v, str) or not v.strip():
        _fail(source, key, f"must be a non-empty string, got {v!r}")
    return v


def _unknown(source, where, d, known):
    for k in d:
        if k not in known:
            _fail(source, f"{where}{k}" if where else str(k),
                  f"unknown key (known: {', '.join(known)})")


def load_spec(path) -> BatchSpec:
    """Read and validate SPEC (see the module doc); raises FileNotFoundError / ValueError (one line,
    naming the file and the key)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SPEC {path}: no such file")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_StrictSafeLoader)
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file") from None
    except yaml.YAMLError as exc:
        first = " ".join(str(exc).split())
        raise ValueError(f"{path}: invalid YAML ({first})") from None
    return parse_spec(data, source=str(path), base=path.resolve().parent)


def parse_spec(data, source: str = "<spec>", base: Path | None = None) -> BatchSpec:
    """Validate the SPEC mapping ``data``; relative dataset paths are taken from ``base`` (the SPEC
    file's folder; default the current folder)."""
    base = Path.cwd() if base is None else Path(base)
    if not isinstance(data, dict):
        raise ValueError(f"{source}: the top level must be a mapping with 'datasets' and 'configs', got "
                         f"{type(data).__name__}")
    _unknown(source, "", data, _TOP_KEYS)
    stride = _int(source, "stride", data.get("stride", 1), 1)
    max_frames = _int(source, "max_frames", data.get("max_frames"), 1, allow_none=True)
    datasets = _parse_datasets(source, data.get("datasets"), base, stride, max_frames)
    configs = _parse_configs(source, data.get("configs", {"default": {}}))
    repeats = _int(source, "repeats", data.get("repeats", 1), 1)
    devices = parse_device(data.get("device", "cpu"), source)
    eval_opts = _parse_eval(source, data.get("eval"))
    n = len(datasets) * len(configs) * repeats
    if n > MAX_JOBS:
        _fail(source, "configs", f"{n} jobs (datasets x configs x repeats) is more than {MAX_JOBS}")
    return BatchSpec(source, datasets, configs, repeats, devices, eval_opts)


def parse_device(v, source: str = "device") -> list:
    """["cpu"], ["all"] or a list of distinct "cuda:N" from ``cpu | cuda | cuda:N | all | [cuda:N, ...]``."""
    items = v if isinstance(v, list) else [v]
    out = []
    for i, d in enumerate(items):
        key = "device" if not isinstance(v, list) else f"device[{i}]"
        if not isinstance(d, str):
            _fail(source, key, f"must be cpu, cuda:N or all, got {d!r}")
        d = "cuda:0" if d == "cuda" else d
        if d in ("cpu", "all") and not isinstance(v, list):
            return [d]
        if not re.fullmatch(r"cuda:\d+", d):
            _fail(source, key, f"must be cpu, cuda:N or all{' (a list holds cuda:N only)' if isinstance(v, list) else ''}, got {d!r}")
        if d in out:
            _fail(source, key, f"{d} listed twice")
        out.append(d)
    if not out:
        _fail(source, "device", "an empty list")
    return out


def _parse_datasets(source, items, base, stride, max_frames) -> list:
    if items is None:
        _fail(source, "datasets", "missing (a list of dataset folders or globs)")
    if isinstance(items, str):
        items = [items]
    if not isinstance(items, list) or not items:
        _fail(source, "datasets", f"must be a non-empty list of folders, globs or {{path, preset}} mappings, got {items!r}")
    found = []   # (path, entry dict, key)
    for i, item in enumerate(items):
        key = f"datasets[{i}]"
        if isinstance(item, str):
            item = {"path": item}
        if not isinstance(item, dict):
            _fail(source, key, f"must be a path, a glob or a mapping with 'path', got {item!r}")
        _unknown(source, f"{key}.", item, _DATASET_KEYS)
        if "path" not in item:
            _fail(source, f"{key}.path", "missing")
        pattern = _str(source, f"{key}.path", item["path"], allow_none=False)
        opts = {"preset": _str(source, f"{key}.preset", item.get("preset")),
                "name": _str(source, f"{key}.name", item.get("name")),
                "stride": _int(source, f"{key}.stride", item.get("stride", stride), 1),
                "max_frames": _int(source, f"{key}.max_frames", item.get("max_frames", max_frames), 1, True)}
        p = Path(pattern).expanduser()
        full = p if p.is_absolute() else base / p
        if glob.has_magic(pattern):
            paths = sorted(Path(m) for m in glob.glob(str(full)) if Path(m).is_dir() or is_recording(m))
            if not paths:
                _fail(source, f"{key}.path", f"glob {pattern!r} matches no folder or recording (from {base})")
            if opts["name"] is not None and len(paths) > 1:
                _fail(source, f"{key}.name", f"one name for the {len(paths)} folders of a glob")
        else:
            paths = [full]
        for q in paths:
            found.append((Path(q).resolve() if Path(q).exists() else Path(q).absolute(), opts, key))
    seen = {}
    for q, _, key in found:
        if q in seen:
            _fail(source, key, f"dataset {q} is listed twice (also in {seen[q]})")
        seen[q] = key
    names = _unique_names([q for q, _, _ in found], [o["name"] for _, o, _ in found])
    for (q, _, key), n in zip(found, names):
        if names.count(n) > 1:
            _fail(source, f"{key}.name", f"name {n!r} is used by more than one dataset")
    return [DatasetEntry(q, n, o["preset"], o["stride"], o["max_frames"]) for (q, o, _), n in zip(found, names)]


def _unique_names(paths: list, given: list) -> list:
    """Folder base names, lengthened by parent folders ("tum-fr1_desk") until they are unique."""
    depth = [1] * len(paths)
    for _ in range(64):
        names = [g if g is not None else "-".join(p.parts[-d:]) for p, d, g in zip(paths, depth, given)]
        clash = [i for i, n in enumerate(names) if given[i] is None and names.count(n) > 1
                 and depth[i] < len(paths[i].parts)]
        if not clash:
            return names
        for i in clash:
            depth[i] += 1
    return names


def _override(source, key, k, v) -> str:
    if not isinstance(k, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", k):
        _fail(source, key, f"override key {k!r} is not a dotted config key like tracking.iterations")
    try:
        text = json.dumps(v)
    except (TypeError, ValueError):
        _fail(source, f"{key}.{k}", f"unsupported value {v!r} (numbers, strings, booleans, lists)")
    return f"{k}={text}"


def _parse_configs(source, configs) -> list:
    if not isinstance(configs, dict) or not configs:
        _fail(source, "configs", f"must be a non-empty mapping of name -> {{preset, set, grid}}, got {configs!r}")
    out = []
    for name, body in configs.items():
        key = f"configs.{name}"
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.+-]*", name):
            _fail(source, key, "a config name must be letters, digits and _ . + - (starting with a letter or digit)")
        body = {} if body is None else body
        if not isinstance(body, dict):
            _fail(source, key, f"must be a mapping with preset / set / grid, got {body!r}")
        _unknown(source, f"{key}.", body, _CONFIG_KEYS)
        preset = _str(source, f"{key}.preset", body.get("preset"))
        sets = body.get("set") or {}
        if not isinstance(sets, dict):
            _fail(source, f"{key}.set", f"must be a mapping of config key -> value, got {sets!r}")
        base_ov = [_override(source, f"{key}.set", k, v) for k, v in sets.items()]
        grid = body.get("grid")
        if grid is None:
            out.append(ConfigEntry(name, preset, base_ov))
            continue
        if not isinstance(grid, dict) or not grid:
            _fail(source, f"{key}.grid", f"must be a mapping of config key -> list of values, got {grid!r}")
        axes = []
        for k, values in grid.items():
            if not isinstance(values, list) or not values:
                _fail(source, f"{key}.grid.{k}", f"must be a non-empty list of values, got {values!r}")
            if k in sets:
                _fail(source, f"{key}.grid.{k}", "also given in 'set'")
            axes.append([(k, v, _override(source, f"{key}.grid", k, v)) for v in values])
        total = 1
        for a in axes:
            total *= len(a)
        if total > MAX_JOBS:
            _fail(source, f"{key}.grid", f"{total} combinations is more than {MAX_JOBS}")
        for combo in itertools.product(*axes):
            label = ",".join(f"{k}={json.dumps(v) if isinstance(v, str) else v}" for k, v, _ in combo)
            out.append(ConfigEntry(f"{name}[{label}]", preset, base_ov + [o for _, _, o in combo]))
    return out


def safe_name(text: str) -> str:
    """A folder-safe form of a dataset / config name."""
    s = re.sub(r"[^A-Za-z0-9_.+=-]+", "-", text).strip("-.")
    return s[:120] or "x"


def plan_jobs(spec: BatchSpec, default_preset=None) -> list:
    """Every (dataset, config, repeat) of ``spec`` as a :class:`Job` with its resolved Config.

    Each config is loaded (preset + overrides, ``lsw.config`` validation) for every dataset before any
    job runs: a bad override is a ValueError naming the SPEC key. ``default_preset(dataset)`` picks the
    preset when neither the config nor the dataset names one (``lsw run``'s rule); without it, "base".
    A dataset that is missing or unreadable gives jobs with ``error`` set (they fail, the rest run)."""
    from lsw.config import load_config
    from lsw.config_support import resolve_preset
    base = Path(spec.source).resolve().parent if Path(spec.source).is_file() else Path.cwd()

    def preset_path(name, key):
        try:
            return str(resolve_preset(name, relative_to=base))
        except FileNotFoundError as exc:
            _fail(spec.source, key, str(exc))

    jobs, cache = [], {}
    for di, ds in enumerate(spec.datasets):
        ds_error, ds_obj = None, None
        try:
            from lsw.io.datasets import open_dataset
            if is_recording(ds.path):   # opened by each job with its config's input.* keys (topics, ...)
                ds_obj = SimpleNamespace(kind="rosbag", root=ds.path)
            else:   # kind and length only: each job opens it again with its config's colour camera (lsw.batch.job)
                ds_obj = open_dataset(ds.path, stride=ds.stride, max_frames=ds.max_frames, color_camera="registered")
                if len(ds_obj) < 1:
                    ds_error = f"dataset {ds.path}: no frames"
        except (FileNotFoundError, ValueError, OSError) as exc:
            ds_error = (f"dataset folder {ds.path}: no such folder" if not ds.path.exists()
                        else " ".join(str(exc).split()))
        for ci, c in enumerate(spec.configs):
            cname = c.name.split("[", 1)[0]
            if c.preset is not None:
                preset = preset_path(c.preset, f"configs.{cname}.preset")
            elif ds.preset is not None:
                preset = preset_path(ds.preset, f"datasets[{di}].preset")
            elif ds_obj is not None and default_preset is not None:
                preset = default_preset(ds_obj)
            else:
                preset = "base"
            ck = (preset, tuple(c.overrides))
            if ck not in cache:
                try:
                    cache[ck] = load_config(preset, overrides=c.overrides)
                except (ValueError, FileNotFoundError) as exc:
                    _fail(spec.source, f"configs.{cname}", " ".join(str(exc).split()))
            cfg = cache[ck]
            for r in range(spec.repeats):
                d = cfg.to_dict()
                d["run"]["seed"] += r
                d["loop"]["closure"]["seed"] += r
                rep = f"__r{r}" if spec.repeats > 1 else ""
                jid = f"{safe_name(ds.name)}__{safe_name(c.name)}{rep}"
                jobs.append(Job(jid, str(ds.path), ds.name, c.name, r, d if ds_error is None else None,
                                ds.stride, ds.max_frames, dict(spec.eval), ds_error))
    ids = [j.id for j in jobs]
    for j in jobs:
        if ids.count(j.id) > 1:
            raise ValueError(f"{spec.source}: two jobs share the folder name {j.id!r} (rename a dataset or config)")
    return jobs
