"""SLAM configuration: nested dataclasses built from YAML presets (``lsw/configs/*.yaml``).

A preset may name a parent with ``inherit_from: base.yaml`` (resolved relative to the preset's folder,
or a bare preset name such as ``tum``); the child's keys override the parent's recursively.
Every key is validated against the dataclasses below: an unknown key or a value of the wrong type
raises one ``ValueError`` naming the key and the file. Command-line overrides use dotted keys,
``apply_overrides(cfg, ["mapping.iterations=50"])`` (values parsed with ``yaml.safe_load``).

    cfg = load_config("tum")                      # preset name, or a path to a YAML file
    cfg = load_config("my.yaml", overrides=["tracking.iterations=100"])
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

PRESET_DIR = Path(__file__).resolve().parent / "configs"


@dataclass
class TrackingConfig:
    """Frame-to-model tracking (paper §3.1, supplementary Tab. "Per-dataset Hyperparameters")."""
    iterations: int = 200              # iter_t
    lambda_color: float = 0.6          # λ_c: colour vs depth weight in the tracking loss
    lr_rotation: float = 0.002         # l_r (Adam, rotation part of the se(3) delta)
    lr_translation: float = 0.01       # l_t (Adam, translation part)
    lr_final_factor: float = 1.0       # exponential lr decay to this fraction at the last iteration (1: constant, as the paper)
    inlier_factor: float = 50.0        # drop pixels whose depth error > factor × median error
    inlier_refresh_every: int = 0      # recompute the inlier mask every N iterations (0: only at init)
    reinit_loss_ratio: float = 50.0    # init loss > ratio × running average → RGB-D odometry re-init
    reinit_with_odometry: bool = True
    first_pose_from_gt: bool = True    # first frame takes its ground-truth pose when it has one
    cuda_graph: bool = True            # CUDA: capture one iteration as a CUDA graph, replay it (lsw.slam.frontend.tracking)
    jump_residual_ratio: float = 4.0   # lsw: failure if the median depth residual > ratio × its running level (0: off)


@dataclass
class MappingConfig:
    """Keyframe mapping: submap expansion and optimisation (paper §3.1 + supplementary)."""
    keyframe_every: int = 1            # a keyframe every N frames
    iterations: int = 100              # iter_m per keyframe
    new_submap_iterations: int = 100   # iterations for the first keyframe of a submap
    newest_fraction: float = 0.4       # ≥ this share of iterations on the newest keyframe
    alpha_threshold: float = 0.98      # α_thre: expand where rendered alpha < this
    depth_error_factor: float = 40.0   # … or where depth error > factor × median
    samples_per_keyframe: int = 30000  # M_k (-1 = all candidate pixels)
    new_submap_samples: int = 100000   # points seeded into a fresh submap (-1 = all)
    min_distance: float = 0.01         # ρ [m]: no new mean within this radius of an existing one
    min_scale: float = 0.0005          # clamp of the nearest-neighbour initial scale [m]
    max_scale: float = 0.1
    opacity_init: float = 0.5
    prune_opacity: float = 0.5         # o_thre
    lambda_color: float = 1.0
    lambda_depth: float = 1.0
    lambda_reg: float = 1.0
    lambda_ssim: float = 0.2
    # Gaussian-SLAM learning rates (VladimirYugay/Gaussian-SLAM src/entities/arguments.py)
    lr_means: float = 0.0001
    lr_log_scales: float = 0.005
    lr_quats: float = 0.001
    lr_opacity: float = 0.05
    lr_colors: float = 0.0025
    cuda_graph: bool = True            # CUDA: capture one iteration per update as a CUDA graph (lsw.slam.frontend.mapping)


@dataclass
class SubmapConfig:
    """New-submap trigger: motion from the submap's first keyframe, or a fixed frame interval."""
    trigger: str = "motion"            # "motion" | "interval"
    translation_threshold: float = 0.5  # d_thre [m]
    rotation_threshold_deg: float = 50.0  # θ_thre [deg]
    interval: int = 50                 # frames per submap when trigger == "interval"
    max_keyframe_side: int = 640       # finished submaps keep keyframe images downsampled to this


# The loop-closure and registration settings are defined next to the code that uses them.
from lsw.slam.loop.closer import LoopClosureConfig  # noqa: E402
from lsw.slam.loop.registration.register import RegistrationConfig  # noqa: E402


@dataclass
class LoopConfig:
    enabled: bool = False
    closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)


@dataclass
class RunConfig:
    """Input handling and outputs."""
    downscale: int = 1                 # integer image downscale before SLAM (rgb box filter, depth nearest)
    max_depth: float = 0.0             # depth beyond this [m] is treated as invalid (0 = keep all)
    seed: int = 0
    save_ply: bool = True
    plot: bool = True


@dataclass
class Config:
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    submaps: SubmapConfig = field(default_factory=SubmapConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    run: RunConfig = field(default_factory=RunConfig)
    name: str = "base"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------------- loading

def _resolve_preset(name_or_path, relative_to: Path | None = None) -> Path:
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


def _load_raw(path: Path, chain: tuple = ()) -> dict:
    if path in chain:
        raise ValueError(f"{path}: inherit_from cycle ({' -> '.join(str(c) for c in chain + (path,))})")
    data = _read_yaml(path)
    parent = data.pop("inherit_from", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ValueError(f"{path}: inherit_from must be a file name, got {type(parent).__name__}")
    return _merge(_load_raw(_resolve_preset(parent, path.parent), chain + (path,)), data)


def _check_value(value, typ, key: str, source: str):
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
                return _check_value(value, a, key, source)
            except ValueError as exc:
                errors.append(exc)
        raise errors[0] if errors else ValueError(f"{source}: {key} has an invalid value {value!r}")
    if origin in (list, tuple):
        (elem,) = typing.get_args(typ)[:1] or (object,)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{source}: {key} must be a list, got {value!r}")
        return [_check_value(v, elem, f"{key}[{i}]", source) for i, v in enumerate(value)]
    if typ is object or typ is typing.Any:
        return value
    raise ValueError(f"{source}: {key} has an unsupported type {typ}")


def _build(cls, data: dict, source: str, prefix: str = ""):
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
            kwargs[k] = _build(typ, v, source, key + ".")
        else:
            kwargs[k] = _check_value(v, typ, key, source)
    return cls(**kwargs)


def _validate(cfg: Config, source: str) -> Config:
    """Range checks that types alone cannot express."""
    checks = [
        (cfg.tracking.iterations >= 0, "tracking.iterations must be >= 0"),
        (cfg.tracking.jump_residual_ratio >= 0, "tracking.jump_residual_ratio must be >= 0 (0: off)"),
        (0.0 <= cfg.tracking.lambda_color <= 1.0, "tracking.lambda_color must be in [0, 1]"),
        (cfg.mapping.keyframe_every >= 1, "mapping.keyframe_every must be >= 1"),
        (cfg.mapping.iterations >= 0, "mapping.iterations must be >= 0"),
        (0.0 <= cfg.mapping.newest_fraction <= 1.0, "mapping.newest_fraction must be in [0, 1]"),
        (0.0 < cfg.mapping.min_scale <= cfg.mapping.max_scale, "mapping.min_scale must be in (0, max_scale]"),
        (0.0 < cfg.mapping.opacity_init < 1.0, "mapping.opacity_init must be in (0, 1)"),
        (cfg.submaps.trigger in ("motion", "interval"), "submaps.trigger must be 'motion' or 'interval'"),
        (cfg.submaps.interval >= 1, "submaps.interval must be >= 1"),
        (cfg.run.downscale >= 1, "run.downscale must be >= 1"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(f"{source}: {msg}")
    return cfg


def config_from_dict(data: dict, source: str = "<dict>") -> Config:
    return _validate(_build(Config, data, source), source)


def load_config(name_or_path="base", overrides=None) -> Config:
    """Load a preset by name (``tum``) or path, resolve ``inherit_from``, apply ``overrides``
    (a list of ``"section.key=value"`` strings). Raises ValueError/FileNotFoundError."""
    path = _resolve_preset(name_or_path)
    data = _load_raw(path)
    data.setdefault("name", path.stem)
    cfg = config_from_dict(data, str(path))
    return apply_overrides(cfg, overrides or [])


def apply_overrides(cfg: Config, overrides) -> Config:
    """Return a new Config with dotted ``key=value`` overrides applied (values via yaml.safe_load)."""
    data = cfg.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. mapping.iterations=50")
        key, raw = item.split("=", 1)
        key = key.strip()
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise ValueError(f"--set {item!r}: value is not valid YAML") from None
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" as a string
            try:
                value = float(value) if any(ch in value for ch in ".eE") else int(value)
            except ValueError:
                pass
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"--set {key}: unknown key {key!r}")
            node = node[p]
        if parts[-1] not in node or isinstance(node[parts[-1]], dict):
            raise ValueError(f"--set {key}: unknown key {key!r}")
        node[parts[-1]] = value
    return config_from_dict(data, "--set") if overrides else cfg


def dump_config(cfg: Config) -> str:
    """YAML text of the resolved config (written next to run outputs)."""
    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)
