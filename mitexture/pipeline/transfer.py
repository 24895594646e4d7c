"""``mitexture transfer``: TextureDreamer's two stages on one mesh.

1. Personalise the diffusion model on the photos (DreamBooth, cached on disk).
2. PGSD: each step samples a camera around the mesh, renders it with the current maps under
   the run's envmap, exposed to the photos (``render.exposure``: one multiplier fixed at the
   start, :mod:`mitexture.render.exposure`) and composited over white, renders its geometry
   condition (normal or depth map for the ControlNet), encodes the render with the VAE, and
   back-propagates the PGSD gradient through the encoder and ``dr.wrap`` into the texture;
   then it trains the camera encoder rho on the same render.

Everything a step draws (camera, timestep, noise, Monte Carlo seed) is a function of
(seed, step), so a resumed run continues exactly as an uninterrupted one would.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import TransferConfig
from ..errors import MitextureError
from .run_template import RunTemplate

PHASES = (
    "render",
    "condition",
    "encode",
    "controlnet",
    "eps_psi",
    "eps_phi",
    "backward",
    "rho",
)
"""Where a distillation step's time goes besides Adam (seconds summed over steps in
metrics.json, with ``optimizer``)."""


def sample_camera(cfg: TransferConfig, mesh, step: int, res: int):
    """The training camera of ``step``: (Camera, azimuth, elevation), uniform in the
    configured ranges (elevation uniform in sin, i.e. uniform over the sphere's band)."""
    from ..render.camera import orbit_camera

    c = cfg.cameras
    rng = np.random.default_rng([cfg.seed, step, 0xCA])
    az = rng.uniform(*c.azimuth_deg)
    s0, s1 = np.sin(np.radians(c.elevation_deg))
    el = float(np.degrees(np.arcsin(rng.uniform(s0, s1))))
    dist = rng.uniform(*c.distance) * mesh.radius
    fov = rng.uniform(*c.fov_deg)
    return orbit_camera(az, el, dist, mesh.center, fov, res), az, el


def light_azimuth(cfg: TransferConfig, step: int) -> float:
    """The envmap's rotation about +Y at ``step`` under ``render.light_rotation: random``:
    envmap.rotation_deg plus an azimuth uniform in [0, 360), a function of (seed, step)."""
    rng = np.random.default_rng([cfg.seed, step, 0x11])
    return float(cfg.envmap.rotation_deg + rng.uniform(0.0, 360.0))


def render_for_prior(renderer, maps: dict, camera, *, spp: int, forward_spp: int, seed: int):
    """The render a distillation step hands the denoisers: linear RGBA (H, W, 4) with the
    value of a ``forward_spp`` render and the gradient of an ``spp`` one.

    The value is what the prior judges, and Monte Carlo noise in it reads as texture; the
    gradient only has to be right on average, so its render can be cheap. With
    ``forward_spp`` <= ``spp`` (or 0) it is simply the ``spp`` render.

    The clean render comes first: Mitsuba's backward pass re-renders with the scene's
    parameters as they are when it runs, so the differentiable render must be the last one
    to set the maps before the backward."""
    if forward_spp <= spp:
        return renderer.render(maps, camera, spp=spp, seed=seed)
    import torch

    with torch.no_grad():  # samples of their own, not the gradient render's
        clean = renderer.render(maps, camera, spp=forward_spp, seed=seed + (1 << 30))
    rgba = renderer.render(maps, camera, spp=spp, seed=seed)
    return clean + (rgba - rgba.detach())


def condition_map(renderer, camera, kind: str) -> np.ndarray:
    """(H, W, 3) ControlNet input for ``camera``: the normal map (docs/conventions.md's convention) or
    normalised inverse depth."""
    from ..guidance.pgsd import depth_condition

    aov = renderer.render_aov(camera, spp=4, seed=0)
    if kind == "depth":
        return depth_condition(aov["depth"], aov["mask"])
    return aov["normal"]


class Distiller:
    """The PGSD objective: what a distillation step computes for the
    :class:`~mitexture.pipeline.trainer.Trainer` (render, condition, encode, the guidance
    loss with the colour anchor and material priors, backward), then the update of eps_phi's
    camera encoder (and LoRA, or copy) on the same render. ``texture`` is the one it renders
    (a torch :class:`~mitexture.texture.protocol.Texture`); the Trainer that steps it is the
    caller's (:func:`make_distillation` builds both; by hand: ``trainer.run_step(dist)``)."""

    phases = PHASES
    watch = ("loss", "grad_norm")

    def __init__(self, cfg: TransferConfig, renderer, mesh, texture, models, unet_psi, prompt: str):
        from ..guidance.pgsd import PGSD

        self.cfg, self.renderer, self.mesh, self.texture = cfg, renderer, mesh, texture
        self.guidance = PGSD(
            models,
            unet_psi,
            cfg.guidance,
            prompt,
            controlnet_scale=cfg.model.controlnet_scale,
            seed=cfg.seed,
        )
        self.use_condition = models.controlnet is not None
        self.colour_target = None  # (3,) sRGB, for optim.colour_anchor
        self.exposure = 1.0  # the camera's: on every linear render before the sRGB encode

    def state_dict(self) -> dict:
        """What a checkpoint holds of the objective besides the Trainer's state: eps_phi's
        extras (rho, LoRA, the copy) and their optimiser, and the run's exposure."""
        return {"guidance": self.guidance.state_dict(), "exposure": self.exposure}

    def load_state_dict(self, state: dict) -> None:
        self.guidance.load_state_dict(state["guidance"])
        if "exposure" in state:  # the run's own, not one measured again on resuming
            self.exposure = float(state["exposure"])

    # -- the objective ----------------------------------------------------------------------
    def _generator(self, step: int):
        import torch

        return torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + step)

    def compute(self, step: int, timings) -> dict:
        """Forward and backward of the texture's loss at ``step``, under the envmap turned to
        the step's azimuth (``render.light_rotation``: random) and turned back after the
        backward pass (which re-renders with the scene as it is then)."""
        cfg = self.cfg
        turned = cfg.render.light_rotation == "random"
        if turned:
            self.renderer.set_envmap(rotation_deg=light_azimuth(cfg, step))
        try:
            return self._compute(step, timings)
        finally:  # every other render (exposure, views, exports) sees the run's own light
            if turned:
                self.renderer.set_envmap(rotation_deg=cfg.envmap.rotation_deg)

    def _compute(self, step: int, timings) -> dict:
        import torch

        from ..guidance.camera_encoder import camera_features
        from ..guidance.pgsd import srgb_over_white
        from ..guidance.prompts import view_name
        from ..render.exposure import expose
        from ..texture.bitmap import total_variation

        cfg, oc = self.cfg, self.cfg.optim
        gen = self._generator(step)
        with timings.phase("render"):
            camera, az, el = sample_camera(cfg, self.mesh, step, cfg.render.res)
            maps = self.texture.maps()
            rgba = render_for_prior(
                self.renderer,
                maps,
                camera,
                spp=cfg.render.spp,
                forward_spp=cfg.render.forward_spp,
                seed=cfg.seed * 7_919 + step,
            )
            # exposed as the photos are: what the denoisers and the colour anchor judge
            rgba = expose(rgba, self.exposure)
            image = srgb_over_white(rgba)
        cond = None
        with timings.phase("condition"):
            if self.use_condition:
                k = condition_map(self.renderer, camera, cfg.model.condition)
                cond = self.guidance.condition_image(
                    torch.from_numpy(np.ascontiguousarray(k.transpose(2, 0, 1)))[None]
                )
        with timings.phase("encode"):
            anchor, colour_err = None, float("nan")
            if self.colour_target is not None:
                with torch.set_grad_enabled(oc.colour_anchor > 0):  # else only logged
                    a, colour_err = colour_anchor_loss(image, rgba[..., 3], self.colour_target)
                if oc.colour_anchor > 0:
                    anchor = oc.colour_anchor * a
            gc = cfg.guidance
            if gc.patches > 0:  # the tiny prior models patches of the object, not whole views
                from ..guidance.tiny import foreground_crops

                image = foreground_crops(
                    image, rgba[..., 3], self.guidance.encode_res, gc.patches, gen
                )
            latents = self.guidance.encode(image)
        cam = torch.from_numpy(camera_features(camera.to_world, self.mesh.center, self.mesh.radius))
        cam = cam[None].expand(latents.shape[0], -1).to(self.guidance.device)
        view = view_name(az, el)
        inner: dict = {}
        loss, info = self.guidance.loss(
            latents, cond, cam, view, step, oc.steps, gen, timings=inner
        )
        for phase in ("controlnet", "eps_psi", "eps_phi"):
            timings.add(phase, inner.get(phase, 0.0))
        with timings.phase("backward"):
            total = loss
            if anchor is not None:
                total = total + anchor
            if oc.tv_roughness > 0:
                total = total + oc.tv_roughness * total_variation(maps["roughness"])
            if oc.tv_metallic > 0:
                total = total + oc.tv_metallic * total_variation(maps["metallic"])
            total.backward()
        return {
            "step": step,
            "t": info.t,
            "grad_norm": info.grad_norm,
            "loss": float(total.detach()),
            "colour_err": colour_err,
            "view": view,
            # what update_phi trains on: the same render's latents and condition
            "_phi_inputs": (latents, cond, cam, view, gen),
        }

    def after_step(self, step: int, timings, record: dict) -> None:
        """Train eps_phi's extras (rho, LoRA, the copy) on this step's render."""
        with timings.phase("rho"):
            record["loss_phi"] = self.guidance.update_phi(*record.pop("_phi_inputs"))

    def curve_entry(self, record: dict) -> dict:
        return {k: record.get(k) for k in ("step", "t", "grad_norm", "loss_phi", "colour_err")}

    def postfix(self, record: dict) -> dict:
        return {"t": record["t"], "g": f"{record['grad_norm']:.3g}"}

    # -- set-up -----------------------------------------------------------------------------
    def set_colour_target(self, rgb_srgb) -> None:
        """The mean foreground sRGB colour ``optim.colour_anchor`` ties the renders to."""
        import torch

        self.colour_target = torch.as_tensor(np.asarray(rgb_srgb, np.float32))

    def set_exposure(self, k: float) -> None:
        """The multiplier on every linear render before it is encoded (the camera's
        exposure: :func:`run_exposure`)."""
        if not (np.isfinite(k) and k > 0):
            raise MitextureError(f"the exposure must be a positive number, got {k}")
        self.exposure = float(k)


def make_trainer(cfg: TransferConfig, texture):
    """The Trainer of a distillation (its phases, the optim and hashgrid sections)."""
    from .trainer import Trainer

    return Trainer(texture, cfg.optim, hashgrid=cfg.hashgrid, phases=PHASES, name="distillation")


def make_distillation(
    cfg: TransferConfig, renderer, mesh, models, unet_psi, prompt: str, *, init_rgb=None
):
    """(Trainer, Distiller): a fresh texture for ``mesh`` (its albedo started at the linear
    colour ``init_rgb`` where the texture can), its Trainer, and the PGSD objective that
    the Trainer steps (``trainer.run_step(dist)``, ``trainer.run(dist)``)."""
    from ..texture import make_texture

    texture = make_texture(cfg, renderer.device, mesh=mesh)
    if init_rgb is not None:  # before the Trainer: its average starts from the same point
        texture.init_albedo(init_rgb)
    trainer = make_trainer(cfg, texture)
    return trainer, Distiller(cfg, renderer, mesh, texture, models, unet_psi, prompt)


def mean_photo_colour(photos) -> np.ndarray:
    """sRGB of the photos' mean foreground colour (each photo weighted equally)."""
    means = []
    for img, m in zip(photos.images, photos.masks, strict=True):
        w = (m > 0.5).astype(np.float64)
        means.append((img * w[..., None]).reshape(-1, 3).sum(0) / max(w.sum(), 1.0))
    return np.clip(np.mean(means, 0), 0, 1).astype(np.float32)


def run_exposure(cfg: TransferConfig, renderer, mesh, photos, albedo_linear) -> float:
    """The run's exposure: ``render.exposure`` when it is a number, else (auto) the one at
    which a flat texture of linear colour ``albedo_linear`` (the photos' mean colour), with
    the configured initial roughness and metallic, renders at the 4 standard views with
    the photos' median foreground luminance under ``renderer``'s envmap. Measured once, at
    the start: a run's exposure never moves (a running one would let the albedo's brightness
    drift with it), so a resume needs only the checkpoint's value."""
    from ..material import CHANNELS
    from ..render.camera import standard_views
    from ..render.exposure import EXPOSURE_RES, auto_exposure, photo_luminance

    if cfg.render.exposure != "auto":
        return float(cfg.render.exposure)
    t = cfg.texture
    res = (t.res, t.res)  # the renderer's maps (make_renderer's texture_res)
    metallic = min(max(t.init_metallic - t.metallic_margin, 0.0), 1.0)  # the map's start
    value = {"albedo": albedo_linear, "roughness": t.init_roughness, "metallic": metallic}
    maps = {
        k: np.broadcast_to(np.asarray(v, np.float32), (*res, CHANNELS[k])).copy()
        for k, v in value.items()
    }
    cams = standard_views(mesh.center, mesh.radius, res=min(cfg.render.res, EXPOSURE_RES))
    return auto_exposure(renderer, maps, cams.values(), photo_luminance(photos), seed=cfg.seed)


def colour_anchor_loss(image, alpha, target):
    """(n * |mean - target|^2, |mean - target|) over the n foreground pixels of ``image``
    ((1, 3, H, W) sRGB; ``alpha`` (H, W) coverage). The loss's gradient pulls every
    foreground pixel by 2 (mean - target), whatever the object's size in the view, and
    leaves the pattern around the mean free. NaN error when nothing is covered."""
    w = (alpha.detach() > 0.99).to(image.dtype)
    n = w.sum()
    if float(n) < 1:
        return image.sum() * 0.0, float("nan")
    diff = (image[0] * w).sum((1, 2)) / n - target.to(image.device, image.dtype)
    return n * (diff**2).sum(), float(diff.detach().norm())


def load_models(cfg: TransferConfig, *, controlnet: bool = True):
    """The diffusion models named by ``cfg.model`` (one-line errors when missing);
    ``controlnet=False`` skips the ControlNet (personalisation does not use it)."""
    from ..guidance.models import load_diffusion_models

    m = cfg.model
    if m.resolved_backend != "diffusers":
        raise MitextureError("the tiny backend has no pretrained models to load")
    return load_diffusion_models(
        m.model_id,
        m.controlnet if (controlnet and m.use_controlnet) else None,
        device=m.device,
        dtype=m.dtype,
        tiny_vae=m.tiny_vae or None,
        channels_last=m.channels_last,
    )


def run_personalize(
    images_dir, cfg: TransferConfig, *, masks_dir=None, progress: bool = True, models=None
) -> dict:
    """``mitexture personalize``: the DreamBooth stage alone (fills the cache)."""
    from ..assets.photos import load_photos

    photos = load_photos(images_dir, masks_dir)
    if cfg.model.resolved_backend == "diffusers":
        models = models or load_models(cfg, controlnet=False)
    res, _ = personalize_stage(cfg, photos, models, progress=progress)
    return res.info()


def personalize_stage(cfg: TransferConfig, photos, models, *, progress: bool = True):
    """(PersonalizeResult, models): DreamBooth on ``models`` (diffusers), or the tiny prior
    trained from scratch, whose models are then built around it."""
    from ..guidance import dreambooth, tiny
    from ..guidance.cache import cache_root

    if cfg.model.resolved_backend == "diffusers":
        psi = dreambooth.personalize(
            models, photos, cfg.personalize, seed=cfg.seed, progress=progress
        )
        return psi, models
    psi = tiny.personalize_tiny(
        photos,
        cfg.tiny,
        seed=cfg.seed,
        progress=progress,
        cache=cache_root(cfg.personalize),
    )
    return psi, tiny.tiny_models(psi.unet, cfg.model.device)


def run_transfer(
    images_dir: str | Path,
    mesh_path: str | Path,
    envmap_path: str | Path | None,
    out: str | Path,
    cfg: TransferConfig | None = None,
    *,
    masks_dir: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    models=None,
) -> dict:
    """The whole ``mitexture transfer`` command; returns the metrics written to metrics.json.

    ``cfg`` None: the defaults, or with ``resume`` the run's own configuration (a resumed run
    may change only ``optim.steps``; see :class:`~mitexture.pipeline.run_folder.RunFolder`).
    """
    inputs = {"images": images_dir, "masks": masks_dir, "mesh": mesh_path, "envmap": envmap_path}
    run = TransferRun(
        out, cfg, inputs, models=models, resume=resume, overwrite=overwrite, progress=progress
    )
    return run.execute()


class TransferRun(RunTemplate):
    """``transfer`` in the run template: photos and masks (their report in ``OUT/inputs/``),
    the diffusion models found before anything is written, the envmap (the default studio
    one saved in ``checkpoints/``), the personalisation stage (``personalize_s``), then the
    :class:`Distiller` tied to the photos' mean colour."""

    command, desc = "transfer", "distil"
    config_type = TransferConfig

    def __init__(self, out, cfg, inputs: dict, *, models=None, **flags):
        super().__init__(out, cfg, inputs, **flags)
        self.models = models

    def default_config(self):
        from ..config import load_transfer_config

        return load_transfer_config()

    def load_inputs(self):
        from ..assets.envmap import load_envmap, studio_envmap
        from ..assets.mesh import load_mesh
        from ..assets.photos import load_photos
        from ..render import init as render_init
        from .run_folder import digest

        cfg, paths = self.cfg, self.inputs
        cfg.check_backend()  # e.g. a diffusers preset forced onto the tiny backend: one line
        # the variant and the thread cap now, not when the renderer is built: the prior's
        # training comes first and must keep to render.threads too (a sweep's runs share cores)
        render_init(cfg.render.variant, cfg.render.threads)
        # the models are found, too, before anything is written
        self.photos = load_photos(paths["images"], paths["masks"])
        mesh = load_mesh(paths["mesh"])
        envmap = load_envmap(paths["envmap"]) if paths["envmap"] else studio_envmap()
        if self.models is None and cfg.model.resolved_backend == "diffusers":
            self.models = load_models(cfg)
        digests = {"images": self.photos.digest(), "mesh": mesh.key, "envmap": digest(envmap)}
        return mesh, envmap, digests

    def prepare_folder(self, run, envmap) -> None:
        from ..assets.envmap import save_envmap_exr

        if self.inputs["envmap"] is None:  # the default light, kept with the run
            self.inputs["envmap"] = run.ckpt / "envmap.exr"
            if not self.inputs["envmap"].is_file():
                save_envmap_exr(self.inputs["envmap"], envmap)

    def build(self, renderer, mesh):
        from ..assets.images import srgb_to_linear
        from ..assets.masks import write_mask_report

        cfg, photos = self.cfg, self.photos
        # the masks as used, for the user to check (automatic ones above all)
        write_mask_report(self.folder.path / "inputs", photos)
        with self.timed("personalize_s"):
            self.psi, models = personalize_stage(cfg, photos, self.models, progress=self.progress)
        self.prompt = cfg.guidance.prompt or self.psi.prompt
        photo_srgb = mean_photo_colour(photos)
        photo_rgb = srgb_to_linear(photo_srgb)
        init_rgb = photo_rgb if cfg.texture.init_from_photos else None
        trainer, dist = make_distillation(
            cfg, renderer, mesh, models, self.psi.unet, self.prompt, init_rgb=init_rgb
        )
        dist.set_colour_target(photo_srgb)
        with self.timed("exposure_s"):  # a resume's state then restores the run's own
            dist.set_exposure(run_exposure(cfg, renderer, mesh, photos, photo_rgb))
        self.dist = dist
        return trainer, dist

    def view_exposure(self) -> float:
        return self.dist.exposure

    def checkpoint_extras(self) -> dict:
        return {"personalize": self.psi.key}

    def metrics(self, renderer, trainer, maps) -> dict:
        m = self.cfg.model
        return {
            "backend": m.resolved_backend,
            "model": m.model_id if m.resolved_backend == "diffusers" else "tiny",
            "controlnet": m.controlnet if m.use_controlnet else None,
            "prompt": self.prompt,
            "personalize": self.psi.info(),
            "exposure": self.dist.exposure,
        }
