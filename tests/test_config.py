"""Typed configs: defaults, YAML presets, dotted overrides, errors, attribute docstrings."""

from __future__ import annotations

import pytest

from mitexture.config import FitConfig, field_docs, load_config, save_config
from mitexture.errors import MitextureError


def test_overrides_are_typed_and_applied():
    cfg = load_config(FitConfig, overrides=["optim.steps=7", "optim.lr=1e-2", "render.spp=2"])
    assert cfg.optim.steps == 7 and isinstance(cfg.optim.steps, int)
    assert cfg.optim.lr == pytest.approx(0.01) and isinstance(cfg.optim.lr, float)
    assert cfg.render.spp == 2


def test_yaml_then_overrides(tmp_path):
    p = tmp_path / "preset.yaml"
    p.write_text("optim:\n  steps: 11\ntexture:\n  res: 256\n")
    cfg = load_config(FitConfig, p, ["texture.res=128"])
    assert cfg.optim.steps == 11 and cfg.texture.res == 128


@pytest.mark.parametrize(
    "override, words",
    [
        ("optim.stepz=3", "unknown config key 'optim.stepz'"),
        ("nosuch.key=1", "unknown config key"),
        ("optim.steps=abc", "must be an integer"),
        ("optim.steps=0", "optim.steps must be > 0"),
        ("render.res=-4", "render.res must be > 0"),
        ("optim.loss=huber", "optim.loss"),
        ("noequals", "key=value"),
    ],
)
def test_bad_overrides(override, words):
    with pytest.raises(MitextureError, match=words.replace("(", r"\(")):
        load_config(FitConfig, overrides=[override])


def test_unknown_yaml_key_is_named(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("optim:\n  steps: 3\n  momentum: 0.9\n")
    with pytest.raises(MitextureError, match="optim.momentum"):
        load_config(FitConfig, p)


def test_invalid_yaml(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("optim: [unclosed\n")
    with pytest.raises(MitextureError, match="not valid YAML"):
        load_config(FitConfig, p)


def test_round_trip(tmp_path):
    cfg = load_config(FitConfig, overrides=["optim.steps=5", "envmap.rotation_deg=30"])
    save_config(cfg, tmp_path / "c.yaml")
    assert load_config(FitConfig, tmp_path / "c.yaml") == cfg


def test_every_field_has_a_docstring():
    docs = field_docs(FitConfig)
    assert len(docs) > 15
    missing = [k for k, _, d in docs if not d]
    assert not missing, f"fields without docstrings: {missing}"
