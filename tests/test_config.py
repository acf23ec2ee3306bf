"""Config presets: inheritance, overrides, validation errors."""
from __future__ import annotations

import dataclasses
import typing

import pytest

from lsw.config import (PRESET_DIR, Check, Config, LoopClosureConfig, MappingConfig, RegistrationConfig, RunConfig,
                        SubmapConfig, TrackingConfig, apply_overrides, load_config, validate)


@pytest.mark.parametrize("name", ["base", "tum", "replica", "scannet", "scannetpp", "synthetic", "demo", "cpu",
                                  "tum-paper", "replica-paper", "scannet-paper", "scannetpp-paper",
                                  "synthetic-paper"])
def test_every_preset_loads(name):
    cfg = load_config(name)
    assert cfg.name == name
    assert cfg.mapping.min_distance == pytest.approx(0.01)
    assert cfg.mapping.alpha_threshold == pytest.approx(0.98)


def test_paper_values():
    """The *-paper presets carry the supplementary's values (Adam tracking, every-N keyframes, no culling)."""
    rep, tum, spp, sn = (load_config(n) for n in ("replica-paper", "tum-paper", "scannetpp-paper", "scannet-paper"))
    for c in (rep, tum, spp, sn):
        assert c.tracking.method == "adam" and not c.tracking.cull and not c.tracking.recovery
        assert c.mapping.keyframe_selection == "every" and c.mapping.early_stop_window == 0
    assert (rep.tracking.lambda_color, rep.tracking.lr_rotation, rep.tracking.lr_translation,
            rep.tracking.iterations, rep.mapping.iterations) == (0.95, 0.0002, 0.002, 60, 100)
    assert (tum.tracking.lambda_color, tum.tracking.lr_rotation, tum.tracking.lr_translation,
            tum.tracking.iterations) == (0.6, 0.002, 0.01, 200)
    assert (spp.tracking.lambda_color, spp.tracking.iterations, spp.mapping.iterations,
            spp.mapping.samples_per_keyframe) == (0.5, 300, 500, 100000)
    assert rep.mapping.samples_per_keyframe == -1 and rep.mapping.prune_opacity == 0.1
    assert tum.mapping.prune_opacity == 0.5 and tum.mapping.samples_per_keyframe == 30000
    assert sn.submaps.trigger == "interval" and sn.submaps.interval == 50
    assert spp.submaps.interval == 100
    assert tum.submaps.translation_threshold == 0.5 and tum.submaps.rotation_threshold_deg == 50.0


@pytest.mark.parametrize("name", ["tum", "replica", "scannet", "scannetpp", "synthetic"])
def test_fast_presets_are_the_paper_preset_plus_fast_overlay(name):
    """``tum`` = ``tum-paper`` + fast.yaml: only the fast.yaml keys differ from the paper preset."""
    import yaml
    from lsw.config import PRESET_DIR
    fast, paper = load_config(name).to_dict(), load_config(f"{name}-paper").to_dict()
    overlay = yaml.safe_load((PRESET_DIR / "fast.yaml").read_text())
    assert fast["tracking"]["method"] == "gn" and fast["tracking"]["cull"]
    for section in ("tracking", "mapping", "submaps", "loop", "run"):
        for key, value in fast[section].items():
            if key in (overlay.get(section) or {}):
                assert value == overlay[section][key], (section, key)
            else:
                assert value == paper[section][key], (section, key)


def test_inheritance_chain_and_override_order(tmp_path):
    parent = tmp_path / "parent.yaml"
    parent.write_text("inherit_from: tum\ntracking:\n  iterations: 7\nmapping:\n  iterations: 9\n")
    child = tmp_path / "child.yaml"
    child.write_text("inherit_from: parent.yaml\nmapping:\n  iterations: 11\n")
    cfg = load_config(child)
    assert cfg.tracking.iterations == 7          # from parent
    assert cfg.mapping.iterations == 11          # child wins
    assert cfg.tracking.lambda_color == 0.6      # from tum via base
    assert cfg.name == "child"
    cfg2 = load_config(child, overrides=["mapping.iterations=50", "tracking.lr_rotation=1e-3",
                                         "loop.enabled=false"])
    assert cfg2.mapping.iterations == 50 and cfg2.tracking.lr_rotation == pytest.approx(1e-3)
    assert cfg2.loop.enabled is False


def test_int_accepted_for_float_but_not_reverse():
    cfg = apply_overrides(load_config("base"), ["mapping.min_distance=1"])
    assert isinstance(cfg.mapping.min_distance, float)
    with pytest.raises(ValueError, match="mapping.iterations"):
        apply_overrides(load_config("base"), ["mapping.iterations=2.5"])


@pytest.mark.parametrize("text,key", [
    ("mapping:\n  iteratons: 5\n", "mapping.iteratons"),
    ("tracking:\n  iterations: many\n", "tracking.iterations"),
    ("tracking:\n  soft_alpha: 1\n", "tracking.soft_alpha"),
    ("bogus: 1\n", "bogus"),
    ("mapping: 3\n", "mapping"),
])
def test_errors_name_key_and_file(tmp_path, text, key):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ValueError) as e:
        load_config(p)
    assert key in str(e.value) and "bad.yaml" in str(e.value)


def test_override_errors():
    base = load_config("base")
    for bad in ["mapping.nope=1", "nosection.x=1", "mapping=3", "mapping.iterations"]:
        with pytest.raises(ValueError):
            apply_overrides(base, [bad])


def test_missing_and_cyclic(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "none.yaml")
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("inherit_from: b.yaml\n")
    b.write_text("inherit_from: a.yaml\n")
    with pytest.raises(ValueError, match="cycle"):
        load_config(a)
    c = tmp_path / "c.yaml"
    c.write_text("tracking: [1, 2\n")
    with pytest.raises(ValueError, match="invalid YAML"):
        load_config(c)


def test_range_checks(tmp_path):
    with pytest.raises(ValueError, match="trigger"):
        apply_overrides(load_config("base"), ["submaps.trigger=sometimes"])
    with pytest.raises(ValueError, match="keyframe_every"):
        apply_overrides(load_config("base"), ["mapping.keyframe_every=0"])


def test_presets_ship_with_package():
    assert {p.stem for p in PRESET_DIR.glob("*.yaml")} >= {"base", "tum", "replica", "scannet", "scannetpp",
                                                          "synthetic", "demo"}


# ------------------------------------------------------------------------------ complete validation

BAD_VALUES = [   # (dotted key, bad YAML value): a few representative fields of each section
    ("tracking.iterations", "-1"),
    ("tracking.lambda_color", "1.5"),
    ("tracking.lr_rotation", "0.0"),
    ("tracking.lr_translation", ".nan"),
    ("tracking.lr_final_factor", ".inf"),
    ("tracking.inlier_factor", "-2.0"),
    ("tracking.method", "newton"),
    ("tracking.gn_min_width", "4"),
    ("tracking.gn_iterations", "0"),
    ("tracking.gn_tol", "0.0"),
    ("tracking.cull_margin", "-0.1"),
    ("mapping.keyframe_every", "0"),
    ("mapping.newest_fraction", "2.0"),
    ("mapping.opacity_init", "1.0"),
    ("mapping.samples_per_keyframe", "-2"),
    ("mapping.lr_means", "0.0"),
    ("mapping.lambda_ssim", "1.5"),
    ("mapping.keyframe_selection", "sometimes"),
    ("mapping.early_stop_window", "-1"),
    ("submaps.trigger", "sometimes"),
    ("submaps.interval", "0"),
    ("submaps.translation_threshold", "-0.5"),
    ("loop.closure.overlap_tau", "0.0"),
    ("loop.closure.overlap_min", "1.5"),
    ("loop.closure.cross_statistic", "mean"),
    ("loop.closure.self_similarity_percentile", "101.0"),
    ("loop.closure.pgo_init", "random"),
    ("loop.registration.method", "newton"),
    ("loop.registration.mode", "fast"),
    ("loop.registration.gn_iterations", "0"),
    ("loop.registration.lr_exposure", "-0.1"),
    ("loop.registration.plateau_lr_factor", "0.0"),
    ("run.downscale", "0"),
    ("run.max_depth", "-1.0"),
    ("run.seed", "-1"),
]


def _nested_yaml(key: str, value: str) -> str:
    parts = key.split(".")
    lines = [f"{'  ' * i}{p}:" for i, p in enumerate(parts[:-1])]
    lines.append(f"{'  ' * (len(parts) - 1)}{parts[-1]}: {value}")
    return "inherit_from: tum\n" + "\n".join(lines) + "\n"


@pytest.mark.parametrize("key,value", BAD_VALUES)
def test_bad_value_in_file_names_key_and_file(tmp_path, key, value):
    p = tmp_path / "bad.yaml"
    p.write_text(_nested_yaml(key, value))
    with pytest.raises(ValueError) as e:
        load_config(p)
    msg = str(e.value)
    assert key in msg and "bad.yaml" in msg and "must be" in msg, msg


@pytest.mark.parametrize("key,value", BAD_VALUES)
def test_bad_value_in_override_names_key(key, value):
    with pytest.raises(ValueError) as e:
        load_config("tum", overrides=[f"{key}={value}"])
    assert key in str(e.value) and "--set" in str(e.value), str(e.value)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        apply_overrides(load_config("base"), [f"{key}={value}"])


def test_relation_min_scale_le_max_scale(tmp_path):
    with pytest.raises(ValueError, match=r"mapping\.min_scale must be <= mapping\.max_scale"):
        apply_overrides(load_config("base"), ["mapping.min_scale=0.5", "mapping.max_scale=0.1"])
    cfg = apply_overrides(load_config("base"), ["mapping.min_scale=0.1", "mapping.max_scale=0.1"])
    assert cfg.mapping.min_scale == cfg.mapping.max_scale == 0.1


def test_good_edge_values_pass():
    cfg = apply_overrides(load_config("base"), [
        "tracking.iterations=0", "tracking.jump_residual_ratio=0", "tracking.method=gn", "tracking.gn_min_width=8",
        "mapping.samples_per_keyframe=-1", "mapping.keyframe_selection=motion", "mapping.newest_fraction=1",
        "submaps.trigger=interval", "loop.closure.overlap_min=0.0", "loop.closure.self_similarity_percentile=0",
        "loop.registration.method=adam", "loop.registration.mode=graph", "loop.registration.plateau_lr_factor=1",
        "run.max_depth=0"])
    assert cfg.tracking.method == "gn" and cfg.mapping.keyframe_selection == "motion"
    assert isinstance(cfg.loop.registration.plateau_lr_factor, float)


@pytest.mark.parametrize("text,key", [
    ("loop:\n  closure:\n    overlap_tua: 0.1\n", "loop.closure.overlap_tua"),
    ("loop:\n  registration:\n    gn_levles: 2\n", "loop.registration.gn_levles"),
    ("tracking:\n  gn_level: 2\n", "tracking.gn_level"),
])
def test_unknown_nested_key_in_file(tmp_path, text, key):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ValueError, match="unknown key") as e:
        load_config(p)
    assert key in str(e.value) and "bad.yaml" in str(e.value)


def test_unknown_key_in_override():
    for bad in ["tracking.gn_level=2", "loop.closure.nope=1", "loop.registration.x.y=1"]:
        with pytest.raises(ValueError, match="unknown key"):
            apply_overrides(load_config("base"), [bad])


@pytest.mark.parametrize("path", sorted(PRESET_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_preset_loads_and_validates(path):
    cfg = load_config(path)
    assert cfg.validate() is cfg
    assert validate(cfg, "again") is cfg
    assert load_config(path.stem) == cfg


def test_validate_method_on_python_configs():
    cfg = Config()
    assert cfg.validate() is cfg
    cfg.tracking.iterations = -3
    with pytest.raises(ValueError, match=r"tracking\.iterations must be >= 0"):
        cfg.validate()
    cfg = Config()
    cfg.mapping.iterations = "5"
    with pytest.raises(ValueError, match=r"mapping\.iterations must be an integer"):
        cfg.validate()
    cfg = Config()
    cfg.loop.registration.mode = "fast"
    with pytest.raises(ValueError, match=r"mine: loop\.registration\.mode must be one of"):
        cfg.validate("mine")
    cfg = Config()
    cfg.loop.closure = None
    with pytest.raises(ValueError, match=r"loop\.closure must be a LoopClosureConfig"):
        cfg.validate()
    with pytest.raises(ValueError, match=r"^rc: overlap_tau must be > 0"):
        validate(LoopClosureConfig(overlap_tau=0.0), "rc")


def _sections(cls=Config, prefix=""):
    """(dotted key, dataclass, field) of every leaf field below ``cls``."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            yield from _sections(hints[f.name], prefix + f.name + ".")
        else:
            yield prefix + f.name, cls, f


def test_every_field_has_a_check():
    """Every non-bool field of every section declares its range or choices (``checked``)."""
    missing = []
    for key, cls, f in _sections():
        if key == "name":
            continue
        default = getattr(cls(), f.name)
        if isinstance(default, bool):
            assert "check" not in f.metadata, key
            continue
        if not isinstance(f.metadata.get("check"), Check):
            missing.append(key)
    assert not missing, f"fields without a value check: {missing}"


def test_base_yaml_lists_every_front_end_key():
    import yaml
    data = yaml.safe_load((PRESET_DIR / "base.yaml").read_text())
    for section, cls in (("tracking", TrackingConfig), ("mapping", MappingConfig), ("submaps", SubmapConfig),
                         ("run", RunConfig)):
        assert set(data[section]) == {f.name for f in dataclasses.fields(cls)}, section


def test_new_fields_defaults_keep_todays_behaviour():
    t, m = TrackingConfig(), MappingConfig()
    assert (t.method, t.gn_levels, t.gn_min_width, t.gn_iterations, t.gn_tol, t.gn_damping) == \
        ("adam", 3, 40, 10, 1e-4, 1e-4)
    assert (t.gn_huber_color, t.gn_huber_depth, t.gn_max_depth_step, t.gn_exposure, t.cull, t.cull_margin,
            t.recovery) == (0.05, 0.02, 0.05, False, True, 0.1, True)
    assert (m.keyframe_selection, m.keyframe_translation, m.keyframe_rotation_deg, m.early_stop_window,
            m.early_stop_rel, m.overlap) == ("every", 0.05, 5.0, 0, 0.01, False)


def test_section_presets_read_the_yaml_presets():
    assert LoopClosureConfig.preset("replica") == load_config("replica").loop.closure
    assert LoopClosureConfig.preset("generic") == load_config("replica").loop.closure
    assert LoopClosureConfig.preset("7scenes") == load_config("scannet").loop.closure
    assert LoopClosureConfig.preset("tum") == LoopClosureConfig()
    assert LoopClosureConfig.preset("scannetpp", seed=3).seed == 3
    assert RegistrationConfig.preset("synthetic") == load_config("synthetic").loop.registration
    assert RegistrationConfig.preset("real") == RegistrationConfig()
    with pytest.raises(ValueError, match="unknown preset"):
        RegistrationConfig.preset("nope")


def test_config_module_imports_no_upper_layer():
    import subprocess
    import sys
    code = ("import sys, lsw.config; bad = [m for m in sys.modules if m.startswith(('lsw.slam', 'lsw.kernels', "
            "'lsw.eval', 'lsw.cli'))]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
