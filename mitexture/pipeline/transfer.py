"""``mitexture transfer``: TextureDreamer's two stages on one mesh.

1. Personalise the diffusion model on the photos (DreamBooth, cached on disk).
2. PGSD: each step samples a camera around the mesh, renders it with the current maps under
   the run's envmap (white background), renders its geometry condition (normal or depth map
   for the ControlNet), encodes the render with the VAE, and back-propagates the PGSD
   gradient through the encoder and ``dr.wrap`` into the texture; then it trains the camera
   encoder rho on the same render.

Everything a step draws (camera, timestep, noise, Monte Carlo seed) is a function of
(seed, step), so a resumed run continues exactly as an uninterrupted one would.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import TransferConfig, save_config, to_dict
from ..errors import MitextureError
from . import result as R

PHASES = (
    "render",
    "condition",
    "encode",
    "controlnet",
    "eps_psi",
    "eps_phi",
    "backward",
    "optimizer",
    "rho",
)
"""Where a step's time goes (seconds summed over steps in metrics.json)."""


@dataclass
class StepTimings:
    """Per-phase seconds summed over the run's steps."""

    seconds: dict = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    steps: int = 0

    def add(self, phase: str, dt: float) -> None:
        self.seconds[phase] = self.seconds.get(phase, 0.0) + dt

    def as_dict(self) -> dict:
        n = max(self.steps, 1)
        total = sum(self.seconds.values())
        return {
            "steps": self.steps,
            **{f"{k}_s": v for k, v in self.seconds.items()},
            "ms_per_step": 1000 * total / n,
            "share": {k: (v / total if total else 0.0) for k, v in self.seconds.items()},
        }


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


def condition_map(renderer, camera, kind: str) -> np.ndarray:
    """(H, W, 3) ControlNet input for ``camera``: the normal map (DESIGN.md's convention) or
    normalised inverse depth."""
    from ..guidance.pgsd import depth_condition

    aov = renderer.render_aov(camera, spp=4, seed=0)
    if kind == "depth":
        return depth_condition(aov["depth"], aov["mask"])
    return aov["normal"]


class Distiller:
    """The PGSD loop's state: texture, optimisers, guidance, timings (one object so that
    tests and notebooks can step it by hand)."""

    def __init__(self, cfg: TransferConfig, renderer, mesh, models, unet_psi, prompt: str):
        import torch

        from ..guidance.pgsd import PGSD
        from .fit import ParamEMA, make_optimizer, make_texture

        self.cfg, self.renderer, self.mesh = cfg, renderer, mesh
        self.texture = make_texture(cfg, renderer.device, mesh=mesh)
        self.optimizer = make_optimizer(self.texture, cfg)
        self.ema = ParamEMA(self.texture, cfg.optim.ema) if cfg.optim.ema > 0 else None
        self.guidance = PGSD(
            models,
            unet_psi,
            cfg.guidance,
            prompt,
            controlnet_scale=cfg.model.controlnet_scale,
            seed=cfg.seed,
        )
        self.use_condition = models.controlnet is not None
        self.timings = StepTimings()
        self.step = 0
        self.curve: list[dict] = []
        self.colour_target = None  # (3,) sRGB, for optim.colour_anchor
        self._torch = torch

    def state_dict(self) -> dict:
        return {
            "command": "transfer",
            "step": self.step,
            "texture": self.texture.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "guidance": self.guidance.state_dict(),
            "timings": {"seconds": self.timings.seconds, "steps": self.timings.steps},
            "curve": self.curve,
            "config": to_dict(self.cfg),
        }

    def load_state_dict(self, state: dict) -> None:
        self.texture.load_state_dict(state["texture"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.ema is not None and state.get("ema"):
            self.ema.load_state_dict(state["ema"])
        self.guidance.load_state_dict(state["guidance"])
        self.timings = StepTimings(dict(state["timings"]["seconds"]), state["timings"]["steps"])
        self.curve = list(state.get("curve", []))
        self.step = int(state["step"])

    def run_step(self) -> dict:
        """One PGSD step (texture update + rho update); returns its numbers."""
        import torch

        from ..guidance.camera_encoder import camera_features
        from ..guidance.pgsd import srgb_over_white
        from ..guidance.prompts import view_name
        from ..texture.bitmap import total_variation
        from .fit import lr_at

        cfg, oc, tm = self.cfg, self.cfg.optim, self.timings
        step = self.step
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        scale = lr_at(step, oc.steps, 1.0, oc.lr_final / oc.lr)
        for g in self.optimizer.param_groups:
            g["lr"] = g.get("base_lr", oc.lr) * scale

        t0 = time.perf_counter()
        camera, az, el = sample_camera(cfg, self.mesh, step, cfg.render.res)
        maps = self.texture.maps()
        rgba = self.renderer.render(maps, camera, spp=cfg.render.spp, seed=cfg.seed * 7_919 + step)
        image = srgb_over_white(rgba)
        t1 = time.perf_counter()
        tm.add("render", t1 - t0)
        cond = None
        if self.use_condition:
            k = condition_map(self.renderer, camera, cfg.model.condition)
            cond = self.guidance.condition_image(
                torch.from_numpy(np.ascontiguousarray(k.transpose(2, 0, 1)))[None]
            )
        t2 = time.perf_counter()
        tm.add("condition", t2 - t1)
        anchor, colour_err = None, float("nan")
        if self.colour_target is not None:
            with torch.set_grad_enabled(oc.colour_anchor > 0):  # else only the error is logged
                a, colour_err = colour_anchor_loss(image, rgba[..., 3], self.colour_target)
            if oc.colour_anchor > 0:
                anchor = oc.colour_anchor * a
        gc = cfg.guidance
        if gc.patches > 0:  # the tiny prior models patches of the object, not whole views
            from ..guidance.tiny import foreground_crops

            image = foreground_crops(image, rgba[..., 3], self.guidance.encode_res, gc.patches, gen)
        latents = self.guidance.encode(image)
        t3 = time.perf_counter()
        tm.add("encode", t3 - t2)
        cam = torch.from_numpy(camera_features(camera.to_world, self.mesh.center, self.mesh.radius))
        cam = cam[None].expand(latents.shape[0], -1).to(self.guidance.device)
        view = view_name(az, el)
        inner: dict = {}
        loss, info = self.guidance.loss(
            latents, cond, cam, view, step, oc.steps, gen, timings=inner
        )
        tm.add("controlnet", inner.get("controlnet", 0.0))
        tm.add("eps_psi", inner.get("eps_psi", 0.0))
        tm.add("eps_phi", inner.get("eps_phi", 0.0))
        t4 = time.perf_counter()
        total = loss
        if anchor is not None:
            total = total + anchor
        if oc.tv_roughness > 0:
            total = total + oc.tv_roughness * total_variation(maps["roughness"])
        if oc.tv_metallic > 0:
            total = total + oc.tv_metallic * total_variation(maps["metallic"])
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        t5 = time.perf_counter()
        tm.add("backward", t5 - t4)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.texture)
        t6 = time.perf_counter()
        tm.add("optimizer", t6 - t5)
        loss_phi = self.guidance.update_phi(latents, cond, cam, view, gen)
        tm.add("rho", time.perf_counter() - t6)
        tm.steps += 1
        self.step += 1
        rec = {
            "step": step,
            "t": info.t,
            "grad_norm": info.grad_norm,
            "loss_phi": loss_phi,
            "colour_err": colour_err,
            "view": view,
        }
        if not math.isfinite(info.grad_norm):
            raise MitextureError(f"distillation diverged at step {step}")
        self.curve.append({k: rec[k] for k in ("step", "t", "grad_norm", "loss_phi", "colour_err")})
        return rec

    def set_colour_target(self, rgb_srgb) -> None:
        """The mean foreground sRGB colour ``optim.colour_anchor`` ties the renders to."""
        self.colour_target = self._torch.as_tensor(np.asarray(rgb_srgb, np.float32))

    def init_albedo(self, rgb_linear) -> None:
        """Start a bitmap texture's albedo at one colour (its coarsest level holds it)."""
        import torch

        if not hasattr(self.texture, "pyramid"):
            return  # the hash-grid field starts at texture.init_albedo
        with torch.no_grad():
            level = self.texture.pyramid[-1]
            level[:3] = torch.as_tensor(np.asarray(rgb_linear, np.float32), device=level.device)[
                :, None, None
            ]
        if self.ema is not None:  # the average starts from the same point
            self.ema.shadow = [p.detach().clone() for p in self.texture.parameters()]

    def final_texture(self):
        """The texture that becomes the result (the averaged parameters with optim.ema)."""
        if self.ema is not None:
            self.ema.copy_to(self.texture)
        return self.texture


def mean_photo_colour(photos) -> np.ndarray:
    """sRGB of the photos' mean foreground colour (each photo weighted equally)."""
    means = []
    for img, m in zip(photos.images, photos.masks, strict=True):
        w = (m > 0.5).astype(np.float64)
        means.append((img * w[..., None]).reshape(-1, 3).sum(0) / max(w.sum(), 1.0))
    return np.clip(np.mean(means, 0), 0, 1).astype(np.float32)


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

    if cfg.model.resolved_backend == "diffusers":
        psi = dreambooth.personalize(
            models, photos, cfg.personalize, seed=cfg.seed, progress=progress
        )
        return psi, models
    psi = dreambooth.personalize_tiny(
        photos,
        cfg.tiny,
        seed=cfg.seed,
        progress=progress,
        cache=dreambooth.cache_root(cfg.personalize),
    )
    return psi, tiny.tiny_models(psi.unet, cfg.model.device)


def run_transfer(
    images_dir: str | Path,
    mesh_path: str | Path,
    envmap_path: str | Path | None,
    out: str | Path,
    cfg: TransferConfig,
    *,
    masks_dir: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    models=None,
) -> dict:
    """The whole ``mitexture transfer`` command; returns the metrics written to metrics.json."""
    import torch
    from tqdm import tqdm

    from ..assets.envmap import load_envmap, save_envmap_exr, studio_envmap
    from ..assets.mesh import load_mesh
    from ..assets.photos import load_photos
    from ..config import load_config
    from .fit import finalize_result, make_renderer

    t_start = time.perf_counter()
    out = Path(out)
    ckpt_dir = out / R.CKPT
    if resume:
        R.prepare_out(out, resume=True, overwrite=False)
        saved = ckpt_dir / "config.yaml"
        if saved.is_file():  # a resumed run continues with its own configuration
            cfg = load_config(TransferConfig, saved)
    from ..render import init as render_init

    # the variant and the thread cap now, not when the renderer is built: the prior's
    # training comes first and must keep to render.threads too (a sweep's runs share cores)
    render_init(cfg.render.variant, cfg.render.threads)
    # every input is read and checked, and the models found, before anything is written
    photos = load_photos(images_dir, masks_dir)
    mesh = load_mesh(mesh_path)
    envmap = load_envmap(envmap_path) if envmap_path else studio_envmap()
    if models is None and cfg.model.resolved_backend == "diffusers":
        models = load_models(cfg)
    if not resume:
        R.prepare_out(out, resume=False, overwrite=overwrite)
    t_load = time.perf_counter() - t_start

    created = not out.exists()
    try:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, ckpt_dir / "config.yaml")
        R.save_mesh(ckpt_dir / "mesh.npz", mesh)
        # the masks as used, for the user to check (automatic ones above all)
        from ..assets.masks import write_mask_report

        write_mask_report(out / "inputs", photos)
        if envmap_path is None:
            envmap_path = ckpt_dir / "envmap.exr"
            save_envmap_exr(envmap_path, envmap)
        R.atomic_write_json(
            ckpt_dir / "run.json",
            {
                "command": "transfer",
                "images": str(Path(images_dir).resolve()),
                "masks": str(Path(masks_dir).resolve()) if masks_dir else None,
                "mesh": str(Path(mesh_path).resolve()),
                "envmap": str(Path(envmap_path).resolve()),
            },
        )
        t0 = time.perf_counter()
        psi, models = personalize_stage(cfg, photos, models, progress=progress)
        t_personalize = time.perf_counter() - t0
        renderer = make_renderer(mesh, envmap, cfg)
        prompt = cfg.guidance.prompt or psi.prompt
        dist = Distiller(cfg, renderer, mesh, models, psi.unet, prompt)
        photo_srgb = mean_photo_colour(photos)
        if cfg.texture.init_from_photos:
            from ..assets.images import srgb_to_linear

            dist.init_albedo(srgb_to_linear(photo_srgb))
        dist.set_colour_target(photo_srgb)
        if resume:
            dist.load_state_dict(torch.load(ckpt_dir / "state.pt", weights_only=False))

        def checkpoint():
            R.save_torch(ckpt_dir / "state.pt", {**dist.state_dict(), "personalize": psi.key})

        t_opt = time.perf_counter()
        steps = cfg.optim.steps
        bar = tqdm(
            total=steps,
            initial=dist.step,
            disable=not progress,
            desc="distil",
            unit="step",
            dynamic_ncols=True,
        )
        while dist.step < steps:
            rec = dist.run_step()
            bar.update(1)
            bar.set_postfix(t=rec["t"], g=f"{rec['grad_norm']:.3g}")
            if dist.step % cfg.optim.checkpoint_every == 0 or dist.step == steps:
                checkpoint()
        bar.close()
        t_opt = time.perf_counter() - t_opt

        texture = dist.final_texture()
        maps = texture.bake()
        metrics = {
            "command": "transfer",
            "backend": cfg.model.resolved_backend,
            "model": cfg.model.model_id if cfg.model.resolved_backend == "diffusers" else "tiny",
            "controlnet": cfg.model.controlnet if cfg.model.use_controlnet else None,
            "prompt": prompt,
            "personalize": psi.info(),
            "curve": dist.curve,
            "timings": {
                "load_s": t_load,
                "personalize_s": t_personalize,
                "optimize_s": t_opt,
                **dist.timings.as_dict(),
            },
        }
        finalize_result(
            out, renderer, mesh, maps, cfg, metrics, envmap_path=envmap_path, t_start=t_start
        )
        return metrics
    except BaseException:
        # keep resumable state; remove a folder that holds nothing of value
        if created and not (ckpt_dir / "state.pt").exists():
            import shutil

            shutil.rmtree(out, ignore_errors=True)
        raise
