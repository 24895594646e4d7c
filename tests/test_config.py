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
        ("render.spp_grad=-1", "render.spp_grad must be >= 0"),
        ("render.spp_start=-2", "render.spp_start must be >= 0"),
        ("render.res_start=0", r"render.res_start must be in (0, 1]"),
        ("render.res_start=2", r"render.res_start must be in (0, 1]"),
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


def test_transfer_fields_have_docstrings_too():
    from mitexture.config import TransferConfig

    missing = [k for k, _, d in field_docs(TransferConfig) if not d]
    assert not missing, f"fields without docstrings: {missing}"


def test_eps_phi_has_its_own_guidance_scale():
    """cfg_phi is eps_phi's scale (1: one conditional pass, as ProlificDreamer's VSD), not
    "the same as cfg"; 0 is refused instead of meaning something else."""
    from mitexture.config import TransferConfig, load_transfer_config

    cfg = load_transfer_config(None, ["model.backend=diffusers", "guidance.cfg=7.5"])
    assert (cfg.guidance.cfg, cfg.guidance.cfg_phi) == (7.5, 1.0)
    with pytest.raises(MitextureError, match="guidance.cfg_phi must be > 0"):
        load_config(TransferConfig, overrides=["guidance.cfg_phi=0"])


@pytest.mark.parametrize(
    "sets, words",
    [
        (["guidance.phi=base"], "guidance.phi base"),
        (["guidance.phi=personalized"], "guidance.phi personalized"),
        (["guidance.lora=true"], "guidance.lora"),
        (["guidance.cfg=7.5"], "classifier-free guidance"),
        (["guidance.cfg_phi=2"], "classifier-free guidance"),
        (["model.condition=depth"], "model.condition depth"),
    ],
)
def test_the_tiny_backend_refuses_what_only_stable_diffusion_computes(sets, words):
    """The tiny backend has one model (no original one for eps_phi, no ControlNet, no prompt,
    no attention): such a setting stops in one line that names --model."""
    from mitexture.config import load_transfer_config

    assert load_transfer_config(None, []).model.resolved_backend == "tiny"  # fine as it is
    with pytest.raises(MitextureError, match=words) as err:
        load_transfer_config(None, sets)
    assert "--model" in str(err.value) and "\n" not in str(err.value)
    load_transfer_config(None, [*sets, "model.backend=diffusers"])  # there it means what it says


def test_a_saved_run_resumes_as_it_started(tmp_path):
    """A transfer saved before cfg_phi became eps_phi's own scale (0 = "as cfg"), before
    render.forward_spp existed and before texture.grey_detail existed reads back with the
    meaning it ran with; one saved with grey_detail keeps its own."""
    import yaml

    from mitexture.config import TransferConfig, load_saved_config, to_dict

    data = to_dict(TransferConfig())
    assert data["texture"]["grey_detail"] == "srgb"
    data["guidance"].update(cfg=7.5, cfg_phi=0.0)
    del data["render"]["forward_spp"]
    del data["texture"]["grey_detail"]
    p = tmp_path / "config.yaml"
    p.write_text(yaml.safe_dump(data))
    cfg = load_saved_config(TransferConfig, p)
    assert (cfg.guidance.cfg, cfg.guidance.cfg_phi) == (7.5, 7.5)
    assert cfg.render.forward_spp == 0
    assert cfg.texture.grey_detail == "additive"
    data["texture"]["grey_detail"] = "relative"
    p.write_text(yaml.safe_dump(data))
    assert load_saved_config(TransferConfig, p).texture.grey_detail == "relative"
    save_config(cfg, p)
    assert load_saved_config(TransferConfig, p) == cfg


def test_the_denoisers_render_defaults_per_backend():
    """Stable Diffusion sees a 32-spp render (benchmarks/README.md, render_noise.py) while the
    gradient's stays at 2 spp; the tiny backend keeps its one 16-spp render; a negative
    forward_spp is one line."""
    from mitexture.config import FORWARD_SPP, TransferConfig, load_transfer_config

    sd = load_transfer_config(None, ["model.backend=diffusers"]).render
    assert (sd.spp, sd.forward_spp, sd.res) == (2, FORWARD_SPP, 512) and FORWARD_SPP == 32
    tiny = load_transfer_config(None, []).render
    assert (tiny.spp, tiny.forward_spp) == (16, 0)
    with pytest.raises(MitextureError, match="render.forward_spp must be >= 0") as err:
        load_config(TransferConfig, overrides=["render.forward_spp=-1"])
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("value", ["0.01", "1.5"])
def test_t_max_final_out_of_range_is_one_line(value):
    from mitexture.config import TransferConfig

    with pytest.raises(MitextureError, match="guidance.t_max_final must be in"):
        load_config(TransferConfig, overrides=[f"guidance.t_max_final={value}"])


def test_the_committed_transfer_defaults_are_stable_diffusions():
    """configs/transfer.yaml spells out the diffusers defaults: loading it changes nothing."""
    from pathlib import Path

    from mitexture.config import load_transfer_config, to_dict

    path = Path(__file__).resolve().parents[1] / "configs" / "transfer.yaml"
    spelled = load_transfer_config(path)
    assert spelled.model.resolved_backend == "diffusers"
    defaults = load_transfer_config(
        None, ["model.backend=diffusers", f"model.model={spelled.model.model}"]
    )
    assert to_dict(spelled) == to_dict(defaults)


def test_the_committed_fit_defaults_are_the_fits():
    """configs/fit.yaml spells out fit's defaults: loading it changes nothing (it had kept
    max_depth 2 after the default became 3)."""
    from pathlib import Path

    from mitexture.config import to_dict

    path = Path(__file__).resolve().parents[1] / "configs" / "fit.yaml"
    assert to_dict(load_config(FitConfig, path)) == to_dict(load_config(FitConfig))


def test_set_reads_each_value_as_its_fields_type():
    """--set's text becomes the field's type: a string field takes it as typed (a name that
    looks like a number stays a name), lists, bools and unions are read as YAML."""
    from mitexture.config import load_transfer_config

    cfg = load_transfer_config(
        None,
        ["personalize.token=123", "model.channels_last=yes", "tiny.channels=[8, 16]"]
        + ["texture.detail_skip=2", "guidance.mode=sds"],
    )
    assert cfg.personalize.token == "123" and cfg.model.channels_last is True
    assert cfg.tiny.channels == [8, 16] and cfg.texture.detail_skip == 2
    with pytest.raises(MitextureError, match="'tiny.channels' must be a list of integers, got 16"):
        load_transfer_config(None, ["tiny.channels=16"])
    with pytest.raises(MitextureError, match=r"did you mean guidance.mode\? --help-config"):
        load_transfer_config(None, ["guidance.mdoe=sds"])


def test_fit_stages_double_the_samples_and_the_image_size_up_to_the_last():
    cfg = load_config(
        FitConfig,
        overrides=[
            "render.spp=16",
            "render.spp_grad=8",
            "render.spp_start=4",
            "render.res_start=1",
        ],
    )
    rc = cfg.render
    assert rc.stages() == [(1.0, 4, 2), (1.0, 8, 4), (1.0, 16, 8)]
    seen = [rc.stage_at(step, 600) for step in range(600)]
    assert seen[0] == (1.0, 4, 2) and seen[199] == (1.0, 4, 2) and seen[200] == (1.0, 8, 4)
    assert seen[399] == (1.0, 8, 4) and seen[400:] == [(1.0, 16, 8)] * 200
    # not a power-of-two ratio: the last stage is spp itself; past the end stays there
    rc.spp, rc.spp_grad, rc.spp_start = 12, 6, 4
    assert rc.stages() == [(1.0, 4, 2), (1.0, 8, 4), (1.0, 12, 6)]
    assert rc.stage_at(900, 600) == (1.0, 12, 6)
    # off (0) or at / above spp: one stage, the render's own samples
    for start in (0, 12, 40):
        rc.spp_start = start
        assert rc.stages() == [(1.0, 12, 6)] and rc.stage_at(0, 600) == (1.0, 12, 6)
    rc.spp, rc.spp_grad, rc.spp_start = 8, 1, 2  # the adjoint's share never rounds to 0
    assert rc.stages() == [(1.0, 2, 1), (1.0, 4, 1), (1.0, 8, 1)]
    # the default: one stage; the image size at half the width, and with both the
    # shorter doubling waits at its start and both end in the last stage
    assert FitConfig().render.stages() == [(1.0, 8, 4)]
    rc.res_start, rc.spp, rc.spp_grad, rc.spp_start = 0.5, 16, 8, 4
    assert rc.stages() == [(0.5, 4, 2), (0.5, 8, 4), (1.0, 16, 8)]
    rc.res_start, rc.spp_start = 0.25, 0
    assert rc.stages() == [(0.25, 16, 8), (0.5, 16, 8), (1.0, 16, 8)]
