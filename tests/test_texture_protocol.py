"""A new texture parameterisation is one class and one registration: a constant-colour
texture defined here runs through fit's loop and a tiny-backend transfer unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import constant_maps, write_photos

from mitexture.texture import make_texture, register_texture, texture_kinds
from mitexture.texture.protocol import TorchTexture


# the README's example (Layout): the whole of a new parameterisation
class ConstantTexture(torch.nn.Module, TorchTexture):
    """One learnable RGB albedo over the whole mesh; roughness and metallic fixed."""

    def __init__(self, res: int, albedo: float = 0.5, roughness: float = 0.5):
        super().__init__()
        self.res, self.roughness = res, roughness
        self.rgb = torch.nn.Parameter(torch.full((3,), float(albedo)))

    def maps(self, res: int | None = None) -> dict:
        n = res or self.res
        return {
            "albedo": self.rgb.clamp(0, 1).expand(n, n, 3).contiguous(),
            "roughness": torch.full((n, n, 1), self.roughness),
            "metallic": torch.zeros(n, n, 1),
        }

    @torch.no_grad()
    def bake(self, res: int | None = None) -> dict:
        return {k: v.numpy() for k, v in self.maps(res).items()}

    @torch.no_grad()
    def init_albedo(self, rgb_linear) -> None:
        self.rgb.copy_(torch.as_tensor(np.asarray(rgb_linear, np.float32)))


register_texture(
    "constant",
    lambda cfg, **_: ConstantTexture(
        cfg.texture.res, cfg.texture.init_albedo, cfg.texture.init_roughness
    ),
)


def test_the_registry_builds_every_kind():
    from mitexture.config import FitConfig, load_config
    from mitexture.errors import MitextureError
    from mitexture.texture.bitmap import BitmapTexture

    assert {"bitmap", "hashgrid", "constant"} <= set(texture_kinds())
    cfg = load_config(FitConfig, None, ["texture.res=16", "texture.levels=2"])
    assert isinstance(make_texture(cfg), BitmapTexture)
    # the registered kind is a configuration value like the built-in ones (--set, YAML)
    cfg = load_config(
        FitConfig, None, ["texture.res=16", "texture.levels=2", "texture.kind=constant"]
    )
    tex = make_texture(cfg)
    assert isinstance(tex, ConstantTexture) and tex.backend == "torch"
    with pytest.raises(MitextureError, match="texture.kind must be one of .*constant"):
        load_config(FitConfig, None, ["texture.kind=nothing"])
    cfg.texture.kind = "nothing"  # past the configuration's check: the registry still says
    try:
        make_texture(cfg)
    except MitextureError as exc:
        assert "nothing" in str(exc) and "bitmap" in str(exc)
    else:
        raise AssertionError("an unknown kind was built")


def test_a_registered_texture_fits_towards_the_target_colour(sphere, grad_env):
    from mitexture.config import FitConfig, load_config
    from mitexture.pipeline.fit import fit_textures
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import orbit_camera

    target = np.array([0.8, 0.3, 0.1], np.float32)
    gt = constant_maps(8)
    gt["albedo"][:] = target
    r = Renderer(sphere, grad_env, texture_res=8)
    cams = [orbit_camera(az, 20, 3.0, width=24) for az in (0, 120, 240)]
    targets = torch.stack(
        [torch.from_numpy(r.render_image(gt, c, spp=16, seed=i)) for i, c in enumerate(cams)]
    )
    cfg = load_config(
        FitConfig,
        None,
        [
            "texture.res=8",
            "texture.levels=1",
            "optim.steps=40",
            "optim.lr=0.05",
            "render.spp=2",
            "optim.batch=1",
            "texture.kind=constant",
        ],
    )
    trainer = fit_textures(r, cams, targets, cfg, progress=False)
    rgb = trainer.final_texture().bake()["albedo"][0, 0]
    assert np.abs(rgb - target).max() < 0.5 * np.abs(0.5 - target).max(), rgb


def test_a_registered_texture_runs_a_transfer(tmp_path, monkeypatch):
    from mitexture.config import load_transfer_config
    from mitexture.export.textures import read_textures
    from mitexture.pipeline.transfer import run_transfer
    from mitexture.testing.procedural import procedural_mesh, save_obj

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    photos = write_photos(tmp_path / "photos", size=(72, 80))
    mesh = save_obj(tmp_path / "vase.obj", procedural_mesh())
    cfg = load_transfer_config(
        None,
        [
            "optim.steps=3", "optim.lr=0.05", "render.res=48", "texture.res=8", "texture.levels=1",
            "tiny.size=16", "tiny.channels=[8, 16]", "tiny.steps=3", "tiny.photo_res=40",
            "render.views_res=32", "render.views_spp=2", "texture.init_from_photos=false",
            "texture.kind=constant",
        ],
    )  # fmt: skip
    metrics = run_transfer(photos, mesh, None, tmp_path / "r", cfg, progress=False)
    assert metrics["timings"]["steps"] == 3
    assert (tmp_path / "r" / "metrics.json").is_file()
    albedo = read_textures(tmp_path / "r" / "textures")["albedo"]
    assert albedo.shape[:2] == (8, 8)
    assert np.abs(albedo - 0.5).max() > 1e-4  # the colour moved from its grey start


def test_both_bitmaps_start_at_the_same_albedo():
    """``init_albedo`` on the torch pyramid and on its Dr.Jit twin gives the same maps."""
    from mitexture.render import init

    init("llvm_ad_rgb")
    from mitexture.texture.bitmap import BitmapTexture
    from mitexture.texture.drjit_bitmap import DrJitBitmapTexture

    rgb = [0.7, 0.2, 0.4]
    t, d = BitmapTexture(16, 3, material_skip=1), DrJitBitmapTexture(16, 3, material_skip=1)
    t.init_albedo(rgb)
    d.init_albedo(rgb)
    for k, v in t.bake().items():
        np.testing.assert_allclose(d.bake()[k], v, atol=1e-6)
    assert np.allclose(t.bake()["albedo"], rgb)
