"""``mitexture fit``: recover albedo, roughness and metallic maps from calibrated views.

Photometric multi-view optimisation: each step renders ``optim.batch`` training views with
the current maps (``Renderer.render``), compares them with the photos in sRGB space
(coverage-premultiplied, so silhouette pixels compare like with like), adds light TV priors
on roughness and metallic, and takes an Adam step on the texture pyramid.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import FitConfig, save_config, to_dict
from ..errors import MitextureError
from . import result as R


@dataclass
class Timings:
    """Seconds spent per phase, summed over steps."""

    texture: float = 0.0
    """Producing the maps from the parameters (the field's forward pass)."""
    render: float = 0.0
    """Rendering and the loss."""
    backward: float = 0.0
    """Backward through the renderer and the texture."""
    optimizer: float = 0.0
    steps: int = 0

    def as_dict(self) -> dict:
        n = max(self.steps, 1)
        return {
            "steps": self.steps,
            "texture_s": self.texture,
            "render_s": self.render,
            "backward_s": self.backward,
            "optimizer_s": self.optimizer,
            "ms_per_step": 1000 * (self.texture + self.render + self.backward + self.optimizer) / n,
        }


def srgb_slope(x, floor: float = 0.02):
    """d sRGB(x) / dx at ``max(x, floor)``: how much a linear error shows once encoded."""
    import torch

    x = torch.clamp(x, min=floor)
    return torch.where(
        x <= 0.0031308, torch.full_like(x, 12.92), (1.055 / 2.4) * torch.pow(x, 1.0 / 2.4 - 1.0)
    )


def photometric_loss(render, target, kind: str = "srgb_mse"):
    """Loss between premultiplied linear RGB images over the union of their masks.

    ``render``/``target``: (H, W, 4) linear, RGB premultiplied by A.

    * ``srgb_mse`` (default): squared linear error weighted by the sRGB slope at the target,
      i.e. the sRGB-space MSE to first order. Unlike a loss on sRGB-encoded renders, or an L1,
      its gradient is unbiased under Monte Carlo noise (the render enters linearly and
      Mitsuba decorrelates the primal and adjoint samples), so a few spp per step converge
      to the right maps instead of brighter, rougher ones.
    * ``l1``, ``l2``: on sRGB-encoded values (biased by render noise; for comparison).
    """
    import torch

    from ..assets.images import linear_to_srgb_torch

    mask = ((render[..., 3:4].detach() > 0) | (target[..., 3:4] > 0)).float()
    if kind == "srgb_mse":
        w = srgb_slope(target[..., :3])
        err = (w * (render[..., :3] - target[..., :3])).square()
    else:
        diff = linear_to_srgb_torch(render[..., :3]) - linear_to_srgb_torch(target[..., :3])
        err = diff.abs() if kind == "l1" else diff.square()
    return (err * mask).sum() / torch.clamp(mask.sum() * 3, min=1.0)


def lr_at(step: int, steps: int, lr: float, lr_final: float, warmup: int = 20) -> float:
    """Short linear warm-up, then cosine decay from ``lr`` to ``lr_final``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    t = (step - warmup) / max(1, steps - warmup)
    return lr_final + 0.5 * (lr - lr_final) * (1 + math.cos(math.pi * min(t, 1.0)))


def premultiplied_targets(images: np.ndarray):
    """(N, H, W, 4) straight-alpha linear images -> torch (N, H, W, 4) premultiplied."""
    import torch

    t = torch.from_numpy(np.ascontiguousarray(images, np.float32)).clone()
    t[..., :3] *= t[..., 3:4]
    return t


def resample_targets(targets, width: int):
    """Resize (N, H, W, 4) premultiplied images to ``width`` pixels wide (aspect kept).

    Area averaging when shrinking is exact for premultiplied colour and coverage, so the
    targets stay comparable to box-filtered renders.
    """
    import torch.nn.functional as F

    n, h, w, _ = targets.shape
    if w == width:
        return targets
    height = max(1, round(h * width / w))
    x = targets.permute(0, 3, 1, 2)
    if width < w:
        x = F.interpolate(x, size=(height, width), mode="area")
    else:
        x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
    return x.permute(0, 2, 3, 1).contiguous()


def make_texture(cfg: FitConfig, device: str = "cpu", mesh=None):
    """The texture parameterisation named by ``cfg.texture.kind`` (hashgrid needs ``mesh``)."""
    tc = cfg.texture
    if tc.kind == "hashgrid":
        from ..texture.hashgrid import HashGridTexture

        if mesh is None:
            raise MitextureError("a hash-grid texture needs the mesh")
        hc = cfg.hashgrid
        return HashGridTexture(
            mesh,
            tc.res,
            levels=hc.levels,
            features=hc.features,
            log2_table=hc.log2_table,
            base_res=hc.base_res,
            per_level_scale=hc.per_level_scale,
            hidden=hc.hidden,
            hidden_layers=hc.hidden_layers,
            init_albedo=tc.init_albedo,
            init_roughness=tc.init_roughness,
            init_metallic=tc.init_metallic,
            roughness_range=(tc.roughness_min, tc.roughness_max),
            seed=cfg.seed,
            device=device,
        )
    from ..texture.bitmap import BitmapTexture

    return BitmapTexture(
        tc.res,
        tc.levels,
        init_albedo=tc.init_albedo,
        init_roughness=tc.init_roughness,
        init_metallic=tc.init_metallic,
        roughness_range=(tc.roughness_min, tc.roughness_max),
        material_skip=tc.material_skip,
        device=device,
    )


def make_renderer(mesh, envmap, cfg):
    """The Renderer a run's ``render``, ``texture`` and ``envmap`` sections describe (fit
    and transfer alike)."""
    from ..render.bridge import Renderer

    rc = cfg.render
    return Renderer(
        mesh,
        envmap,
        texture_res=cfg.texture.res,
        envmap_scale=cfg.envmap.scale,
        envmap_rotation_deg=cfg.envmap.rotation_deg,
        max_depth=rc.max_depth,
        variant=rc.variant,
        threads=rc.threads,
        rfilter=rc.rfilter,
    )


def make_optimizer(texture, cfg: FitConfig):
    """Adam over the texture parameters; the fused kernel is ~5x faster on big maps.

    Every parameter group carries a ``base_lr`` (``optim.lr`` for bitmaps; the encoding's and
    the MLP's own rates for the hash-grid field) that the schedule scales.
    """
    import torch

    if hasattr(texture, "param_groups"):
        groups = texture.param_groups(cfg.hashgrid.lr_encoding, cfg.hashgrid.lr_mlp)
    elif hasattr(texture, "pyramid") and cfg.optim.level_lr != 1.0:
        n = len(texture.pyramid)  # level 0 is the finest; the coarsest gets optim.lr
        groups = []
        for lvl, p in enumerate(texture.pyramid):
            lr = cfg.optim.lr * cfg.optim.level_lr ** (n - 1 - lvl)
            groups.append({"params": [p], "lr": lr, "base_lr": lr})
    else:
        groups = [
            {"params": list(texture.parameters()), "lr": cfg.optim.lr, "base_lr": cfg.optim.lr}
        ]
    try:
        return torch.optim.Adam(groups, betas=(0.9, 0.99), fused=True)
    except (RuntimeError, TypeError):  # devices/builds without a fused Adam
        return torch.optim.Adam(groups, betas=(0.9, 0.99))


class ParamEMA:
    """Exponential moving average of a module's parameters (Polyak averaging).

    Monte Carlo gradients keep the texels jittering around their optimum even at a small
    learning rate; the average over the last ~1/(1-decay) steps removes most of that jitter.
    The decay ramps up as (1+t)/(10+t) so the early, far-off iterates fade out quickly.
    """

    def __init__(self, module, decay: float):
        import torch

        self.decay = float(decay)
        self.steps = 0
        self.shadow = [p.detach().clone() for p in module.parameters()]
        self._torch = torch

    def update(self, module) -> None:
        self.steps += 1
        d = min(self.decay, (1 + self.steps) / (10 + self.steps))
        with self._torch.no_grad():
            for s, p in zip(self.shadow, module.parameters(), strict=True):
                s.lerp_(p.detach(), 1.0 - d)

    def copy_to(self, module) -> None:
        with self._torch.no_grad():
            for s, p in zip(self.shadow, module.parameters(), strict=True):
                p.copy_(s)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "steps": self.steps, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        self.decay, self.steps = state["decay"], state["steps"]
        self.shadow = [t.clone() for t in state["shadow"]]


def fit_textures(
    renderer,
    cameras,
    targets,
    cfg: FitConfig,
    *,
    texture=None,
    optimizer=None,
    start_step: int = 0,
    on_checkpoint=None,
    ema: ParamEMA | None = None,
    progress: bool = True,
    timings: Timings | None = None,
):
    """Run the photometric optimisation; returns (texture, optimizer, last loss, timings).

    ``on_checkpoint(step, texture, optimizer, ema)`` is called every
    ``optim.checkpoint_every`` steps and at the end. With ``optim.ema`` > 0 the returned
    texture holds the averaged parameters (``ema`` keeps averaging if the run resumes).
    """
    from tqdm import tqdm

    from ..texture.bitmap import total_variation

    oc = cfg.optim
    if texture is None:
        texture = make_texture(cfg, renderer.device, mesh=getattr(renderer, "mesh", None))
    if optimizer is None:
        optimizer = make_optimizer(texture, cfg)
    timings = timings or Timings()
    n = len(cameras)
    # the view order is a function of (seed, step) so a resumed run continues identically
    order_rng = np.random.default_rng(cfg.seed)
    order = np.concatenate(
        [order_rng.permutation(n) for _ in range(math.ceil(oc.steps * oc.batch / n) + 1)]
    )
    loss_val = float("nan")
    bar = tqdm(
        range(start_step, oc.steps),
        initial=start_step,
        total=oc.steps,
        disable=not progress,
        desc="fit",
        unit="step",
        dynamic_ncols=True,
    )
    loss_ema = None
    for step in bar:
        # every group follows the same warm-up and cosine decay, relative to its own rate
        scale = lr_at(step, oc.steps, 1.0, oc.lr_final / oc.lr)
        for g in optimizer.param_groups:
            g["lr"] = g.get("base_lr", oc.lr) * scale
        optimizer.zero_grad(set_to_none=True)
        total = 0.0
        for b in range(oc.batch):
            i = int(order[step * oc.batch + b])
            t0 = time.perf_counter()
            maps = texture.maps()
            tm = time.perf_counter()
            img = renderer.render(
                maps,
                cameras[i],
                spp=cfg.render.spp,
                seed=(cfg.seed * 1_000_003 + step * oc.batch + b),
            )
            loss = photometric_loss(img, targets[i], oc.loss)
            if oc.tv_roughness > 0:
                loss = loss + oc.tv_roughness * total_variation(maps["roughness"])
            if oc.tv_metallic > 0:
                loss = loss + oc.tv_metallic * total_variation(maps["metallic"])
            if oc.metallic_prior > 0:
                loss = loss + oc.metallic_prior * maps["metallic"].mean()
            t1 = time.perf_counter()
            (loss / oc.batch).backward()
            t2 = time.perf_counter()
            timings.texture += tm - t0
            timings.render += t1 - tm
            timings.backward += t2 - t1
            total += float(loss.detach()) / oc.batch
        t3 = time.perf_counter()
        if not math.isfinite(total):
            raise MitextureError(f"fit diverged at step {step}: loss is {total}")
        optimizer.step()
        if ema is not None:
            ema.update(texture)
        timings.optimizer += time.perf_counter() - t3
        timings.steps += 1
        loss_val = total
        loss_ema = total if loss_ema is None else 0.95 * loss_ema + 0.05 * total
        bar.set_postfix(loss=f"{loss_ema:.4f}")
        done = step + 1
        if on_checkpoint and (done % oc.checkpoint_every == 0 or done == oc.steps):
            on_checkpoint(done, texture, optimizer, ema)
    bar.close()
    if ema is not None:
        ema.copy_to(texture)
    return texture, optimizer, loss_val, timings


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB) of two images in [0, 1], over ``mask`` when given."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        m = np.asarray(mask, bool)
        d = d[m]
    mse = float(d.mean()) if d.size else 0.0
    return float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)


def run_fit(
    views_dir: str | Path,
    mesh_path: str | Path,
    envmap_path: str | Path,
    out: str | Path,
    cfg: FitConfig,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """The whole ``mitexture fit`` command: load inputs, optimise, write the result folder."""
    import torch

    from ..assets.envmap import load_envmap
    from ..assets.mesh import load_mesh
    from ..assets.views import load_views
    from ..config import load_config
    from ..render.camera import Camera

    t_start = time.perf_counter()
    out = Path(out)
    ckpt_dir = out / R.CKPT
    if resume:
        R.prepare_out(out, resume=True, overwrite=False)
        saved = ckpt_dir / "config.yaml"
        if saved.is_file():  # a resumed run continues with its own configuration
            cfg = load_config(FitConfig, saved)
    # every input is read and checked before anything is written
    views = load_views(views_dir)
    mesh = load_mesh(mesh_path)
    envmap = load_envmap(envmap_path)
    if not resume:
        R.prepare_out(out, resume=False, overwrite=overwrite)
    t_load = time.perf_counter() - t_start

    created = not out.exists()
    try:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, ckpt_dir / "config.yaml")
        R.save_mesh(ckpt_dir / "mesh.npz", mesh)
        R.atomic_write_json(
            ckpt_dir / "run.json",
            {
                "command": "fit",
                "views": str(Path(views_dir).resolve()),
                "mesh": str(Path(mesh_path).resolve()),
                "envmap": str(Path(envmap_path).resolve()),
            },
        )
        renderer = make_renderer(mesh, envmap, cfg)
        targets = resample_targets(premultiplied_targets(views.images), cfg.render.res)
        h, w = targets.shape[1:3]
        cameras = [Camera(m, views.fov_x_deg, w, h) for m in views.to_world]
        texture = make_texture(cfg, renderer.device, mesh=mesh)
        optimizer = make_optimizer(texture, cfg)
        start, timings = 0, Timings()
        ema = ParamEMA(texture, cfg.optim.ema) if cfg.optim.ema > 0 else None
        if resume:
            state = torch.load(ckpt_dir / "state.pt", weights_only=False)
            texture.load_state_dict(state["texture"])
            optimizer.load_state_dict(state["optimizer"])
            if ema is not None and state.get("ema"):
                ema.load_state_dict(state["ema"])
            start = int(state["step"])
            timings = Timings(**state.get("timings", {}))

        def checkpoint(step, tex, opt, ema_):
            R.save_torch(
                ckpt_dir / "state.pt",
                {
                    "step": step,
                    "texture": tex.state_dict(),
                    "ema": ema_.state_dict() if ema_ is not None else None,
                    "optimizer": opt.state_dict(),
                    "timings": {
                        k: getattr(timings, k)
                        for k in ("texture", "render", "backward", "optimizer", "steps")
                    },
                    "config": to_dict(cfg),
                },
            )

        t_opt = time.perf_counter()
        texture, optimizer, loss, timings = fit_textures(
            renderer,
            cameras,
            targets,
            cfg,
            texture=texture,
            optimizer=optimizer,
            ema=ema,
            start_step=start,
            on_checkpoint=checkpoint,
            progress=progress,
            timings=timings,
        )
        t_opt = time.perf_counter() - t_opt

        maps = texture.bake()
        # how well the maps explain the training views (a few, at higher spp)
        train_psnr = []
        with torch.no_grad():
            for i in np.linspace(0, len(cameras) - 1, min(4, len(cameras))).astype(int):
                img = renderer.render(maps, cameras[i], spp=max(16, cfg.render.spp), seed=7 + i)
                train_psnr.append(psnr_foreground(img.numpy(), targets[i].numpy()))
        metrics = {
            "command": "fit",
            "final_loss": loss,
            "train_psnr_db": float(np.mean(train_psnr)),
            "timings": {"load_s": t_load, "optimize_s": t_opt, **timings.as_dict()},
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


def psnr_foreground(render: np.ndarray, target: np.ndarray) -> float:
    """sRGB PSNR over the target's foreground of two premultiplied RGBA images."""
    from ..assets.images import linear_to_srgb

    mask = target[..., 3] > 0.5
    a = linear_to_srgb(np.clip(render[..., :3], 0, 1))
    b = linear_to_srgb(np.clip(target[..., :3], 0, 1))
    return psnr(a, b, mask)


def finalize_result(
    out: Path, renderer, mesh, maps: dict, cfg, metrics: dict, *, envmap_path, t_start: float
) -> None:
    """Write textures, exports, standard renders, config and (last) metrics.json."""
    import shutil

    from ..export import export_all
    from ..render.camera import standard_views
    from ..texture.dilate import chart_mask
    from .render_io import save_render_png

    t0 = time.perf_counter()
    # the result carries its own envmap so scene.xml and relighting need nothing outside it
    env_copy = out / ("envmap" + Path(envmap_path).suffix.lower())
    shutil.copyfile(envmap_path, env_copy)
    export_all(
        out,
        mesh,
        maps,
        envmap_path=str(env_copy),
        envmap_scale=cfg.envmap.scale,
        dilate_coverage=chart_mask(mesh, cfg.texture.res),
    )
    (out / "renders").mkdir(exist_ok=True)
    rc = cfg.render
    for name, cam in standard_views(mesh.center, mesh.radius, res=rc.views_res).items():
        img = renderer.render(maps, cam, spp=rc.views_spp, seed=1).numpy()
        save_render_png(out / "renders" / f"{name}.png", img)
    save_config(cfg, out / "config.yaml")
    metrics.setdefault("timings", {})["export_s"] = time.perf_counter() - t0
    metrics["timings"]["total_s"] = time.perf_counter() - t_start
    R.atomic_write_json(out / "metrics.json", metrics)
