"""Config presets: inheritance, overrides, validation errors."""
from __future__ import annotations

import pytest

from lsw.config import PRESET_DIR, apply_overrides, load_config


@pytest.mark.parametrize("name", ["base", "tum", "replica", "scannet", "scannetpp", "synthetic", "demo"])
def test_every_preset_loads(name):
    cfg = load_config(name)
    assert cfg.name == name
    assert cfg.mapping.min_distance == pytest.approx(0.01)
    assert cfg.mapping.alpha_threshold == pytest.approx(0.98)


def test_paper_values():
    rep, tum, spp, sn = (load_config(n) for n in ("replica", "tum", "scannetpp", "scannet"))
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
