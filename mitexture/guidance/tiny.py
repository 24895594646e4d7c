"""The embedded ``tiny`` backend: TextureDreamer's structure with no pretrained weights.

* eps_psi is a small pixel-space denoiser (a diffusers ``UNet2DModel``) trained from scratch
  on the user's photos in a few minutes on a CPU — the DreamBooth step at small scale. It
  learns the distribution of foreground patches: every photo is cropped to its foreground and
  scaled so the object's longest side is ``tiny.photo_res`` pixels, and training patches of
  ``tiny.size`` pixels are drawn (with random rescales and flips) only where they lie almost
  entirely on the object. A whole-image model would mostly learn the white background.
* eps_phi is either absent (SDS) or a copy of eps_psi, conditioned on the camera through rho
  and fine-tuned online on patches of the renders (VSD): the difference eps_psi - eps_phi then
  measures how photo patches differ from render patches, without the noise of SDS.
* Renders go through the same :class:`~mitexture.guidance.pgsd.PGSD` code as Stable
  Diffusion; there is no VAE (pixel space) and no text encoder (an empty prompt embedding).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler, UNet2DModel

from .seed import seeded

TINY_VERSION = 1
"""Bumped whenever the tiny training changes what a cache key's weights would be."""


class PixelUNet(UNet2DModel):
    """``UNet2DModel`` with the call signature PGSD uses for SD's UNet (text embeddings and
    ControlNet residuals are accepted and ignored: the tiny prior has neither)."""

    def forward(
        self,
        sample,
        timestep,
        encoder_hidden_states=None,
        class_labels=None,
        return_dict: bool = True,
        down_block_additional_residuals=None,
        mid_block_additional_residual=None,
        **kwargs,
    ):
        return super().forward(sample, timestep, class_labels=class_labels, return_dict=return_dict)


def build_unet(size: int, channels, layers_per_block: int = 1, seed: int = 0) -> PixelUNet:
    """A randomly initialised pixel-space denoiser for ``size`` x ``size`` RGB patches."""
    channels = tuple(int(c) for c in channels)
    groups = min(8, min(channels))
    with seeded(seed):
        return PixelUNet(
            sample_size=size,
            in_channels=3,
            out_channels=3,
            block_out_channels=channels,
            layers_per_block=layers_per_block,
            down_block_types=("DownBlock2D",) * len(channels),
            up_block_types=("UpBlock2D",) * len(channels),
            norm_num_groups=groups,
            add_attention=False,
        )


def make_scheduler() -> DDPMScheduler:
    """Cosine noise schedule (better than SD's for small pixel images), epsilon target."""
    return DDPMScheduler(
        num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2", prediction_type="epsilon"
    )


def tiny_models(unet: PixelUNet, device="cpu"):
    """A :class:`~mitexture.guidance.models.DiffusionModels` around the tiny prior: pixel space
    (no VAE), no text encoder, no ControlNet; ``unet`` plays the base model."""
    from .models import DiffusionModels

    dev = torch.device(device)
    return DiffusionModels(
        tokenizer=None,
        text_encoder=None,
        vae=None,
        unet=unet.to(dev).eval().requires_grad_(False),
        scheduler=make_scheduler(),
        controlnet=None,
        model_path=Path("tiny"),
        controlnet_path=None,
        model_key=f"tiny-v{TINY_VERSION}",
        device=dev,
        dtype=torch.float32,
        backend="tiny",
    )


# --------------------------------------------------------------------------- the photo data
def normalise_photos(photos, photo_res: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each photo cropped to its foreground's bounding box and scaled so its longest side is
    ``photo_res``: (3, h, w) sRGB in [0, 1] and (1, h, w) mask tensors. The renders are made
    at the same object size, so patch statistics compare like with like."""
    out = []
    for img, mask in zip(photos.images, photos.masks, strict=True):
        ys, xs = np.nonzero(mask > 0.5)
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        im = torch.from_numpy(np.ascontiguousarray(img[y0:y1, x0:x1].transpose(2, 0, 1)))
        m = torch.from_numpy(np.ascontiguousarray(mask[y0:y1, x0:x1]))[None]
        s = photo_res / max(y1 - y0, x1 - x0)
        size = (max(1, round((y1 - y0) * s)), max(1, round((x1 - x0) * s)))
        im = F.interpolate(im[None], size, mode="bilinear", antialias=True)[0]
        m = F.interpolate(m[None], size, mode="bilinear", antialias=True)[0]
        out.append((im.clamp(0, 1), m.clamp(0, 1)))
    return out


class PatchSampler:
    """Random foreground patches of the normalised photos, with rescales and flips.

    Patch corners are drawn among the pixels whose whole patch is at least ``min_fg``
    foreground (found once per scale with a box filter), so no patch shows background. Each
    patch picks a scale, then a photo at that scale, then a position in it, uniformly. All
    photos at all scales live in one flat (3, N) buffer, so a batch is one gather.
    """

    def __init__(self, photos, size: int, photo_res: int, scales=(0.8, 1.0, 1.25), min_fg=0.95):
        self.size = size
        flat, corners, widths = [], [], []  # per (scale, photo) entry
        level_of = []  # the scale index of each entry
        offset = 0
        base = normalise_photos(photos, photo_res)
        for li, s in enumerate(scales):
            for im, m in base:
                h, w = im.shape[1:]
                hh, ww = max(size, round(h * s)), max(size, round(w * s))
                ims = F.interpolate(im[None], (hh, ww), mode="bilinear", antialias=True)[0]
                ms = F.interpolate(m[None], (hh, ww), mode="bilinear", antialias=True)[0]
                cover = F.avg_pool2d(ms[None], size, stride=1)[0, 0]  # (hh-size+1, ww-size+1)
                idx = torch.nonzero(cover >= min_fg)
                if len(idx):
                    flat.append(ims.reshape(3, -1))
                    corners.append(offset + idx[:, 0] * ww + idx[:, 1])
                    widths.append(ww)
                    level_of.append(li)
                    offset += hh * ww
        if not flat:
            raise ValueError(
                f"no {size}x{size} patch lies inside the photos' foreground; the objects are "
                "too small or too thin for tiny.size"
            )
        self.buffer = torch.cat(flat, 1)  # (3, N)
        self.corners = torch.cat(corners)  # flat top-left indices, entry after entry
        counts = torch.tensor([len(c) for c in corners])
        self.corner_start = torch.cumsum(counts, 0) - counts
        self.corner_count = counts
        self.width = torch.tensor(widths)
        levels = torch.tensor(level_of)
        self.levels = torch.unique(levels)  # scales with at least one patch
        # entries were appended scale by scale, so each scale's are one contiguous run
        self.entry_count = torch.stack([(levels == li).sum() for li in self.levels])
        self.entry_start = torch.cumsum(self.entry_count, 0) - self.entry_count
        self._dy = torch.arange(size).view(1, size, 1)
        self._dx = torch.arange(size).view(1, 1, size)

    def sample(self, n: int, gen: torch.Generator) -> torch.Tensor:
        """(n, 3, size, size) patches in [-1, 1]."""
        u = torch.rand(4, n, generator=gen)
        lvl = (u[0] * len(self.levels)).long().clamp_max(len(self.levels) - 1)
        cnt = self.entry_count[lvl]
        entry = self.entry_start[lvl] + (u[1] * cnt).long().clamp_max(cnt - 1)
        cnt = self.corner_count[entry]
        pos = self.corner_start[entry] + (u[2] * cnt).long().clamp_max(cnt - 1)
        w = self.width[entry].view(n, 1, 1)
        flip = (u[3] < 0.5).view(n, 1, 1)
        dx = torch.where(flip, self.size - 1 - self._dx, self._dx)
        index = self.corners[pos].view(n, 1, 1) + self._dy * w + dx  # (n, size, size)
        return self.buffer[:, index].transpose(0, 1) * 2.0 - 1.0


def foreground_crops(image, alpha, size: int, n: int, gen: torch.Generator, min_fg=0.9):
    """``n`` random ``size`` x ``size`` crops of a (1, 3, H, W) render lying at least
    ``min_fg`` on the object (``alpha`` (H, W)); differentiable w.r.t. ``image``. Falls back to
    the crops with the most coverage when the object is small in this view."""
    a = alpha.detach().reshape(1, 1, *alpha.shape[-2:]).float()
    cover = F.avg_pool2d(a, size, stride=1)[0, 0]
    idx = torch.nonzero(cover >= min_fg)
    if len(idx) == 0:
        flat = torch.argsort(cover.flatten(), descending=True)[: max(n, 16)]
        idx = torch.stack([flat // cover.shape[1], flat % cover.shape[1]], 1)
    pick = idx[torch.randint(len(idx), (n,), generator=gen)]
    return torch.cat([image[:, :, y : y + size, x : x + size] for y, x in pick.tolist()])


# --------------------------------------------------------------------------- training eps_psi
def tiny_cache_key(photos_digest: str, tiny_cfg, seed: int) -> str:
    """Hash of everything that determines the tiny prior's weights."""
    blob = json.dumps(
        {"version": TINY_VERSION, "photos": photos_digest, "tiny": asdict(tiny_cfg), "seed": seed},
        sort_keys=True,
    )
    return "tiny-" + hashlib.sha256(blob.encode()).hexdigest()[:20]


def prior_optimizer(unet, lr: float, fused: bool = True):
    """AdamW over the prior's weights; the fused kernel (one pass over all tensors instead of
    ~10 ops per tensor: a 20th of a step at the default size) where the build has one."""
    if fused:
        try:
            return torch.optim.AdamW(unet.parameters(), lr=lr, weight_decay=0.0, fused=True)
        except (RuntimeError, TypeError):  # devices/builds without a fused AdamW
            pass
    return torch.optim.AdamW(unet.parameters(), lr=lr, weight_decay=0.0)


def bfloat16_native(device="cpu") -> bool:
    """Whether bfloat16 convolutions run natively here (CPUs with AVX512-BF16 or AMX)."""
    if torch.device(device).type != "cpu":
        return False
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def prior_precision(tiny_cfg, device="cpu") -> str:
    """``tiny.precision`` resolved: ``auto`` is bfloat16 where it is native, else float32."""
    p = tiny_cfg.precision
    if p == "auto":
        return "bfloat16" if bfloat16_native(device) else "float32"
    return p


def prior_step(
    unet, opt, x0, noise, t, alphas_cumprod, channels_last: bool = True, bf16: bool = False
) -> float:
    """One denoising-score-matching step of eps_psi on clean patches ``x0`` (epsilon target,
    gradient norm clipped to 1); the loss. ``channels_last`` hands the UNet NHWC input (the
    layout its weights should then have: oneDNN's float32 convolutions, forward and backward,
    are ~10 % faster in it on the CPU at these sizes); ``bf16``: the UNet's forward under
    bfloat16 autocast (weights, gradients, loss and AdamW stay float32; ~0.8x the step, in
    NCHW, where bfloat16 is native). ``benchmarks/prior_step.py``."""
    ab = alphas_cumprod[t].view(-1, 1, 1, 1)
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
    if channels_last:
        x_t = x_t.contiguous(memory_format=torch.channels_last)
    with torch.autocast(x_t.device.type, dtype=torch.bfloat16, enabled=bf16):
        pred = unet(x_t, t).sample
    loss = F.mse_loss(pred.float(), noise)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(unet.parameters(), 1.0, foreach=True)
    opt.step()
    return float(loss.detach())


def prior_lr(lr: float, step: int, steps: int, warmup: int = 0, final: float = 0.1) -> float:
    """Linear warm-up over ``warmup`` steps (at most a tenth of ``steps``: a short run is
    not spent warming up), then a cosine decay to ``final`` x ``lr``: a from-scratch model
    needs a large rate early, a small one late."""
    warmup = min(warmup, steps // 10)
    if step < warmup:
        return lr * (step + 1) / warmup
    x = (step - warmup) / max(1, steps - warmup)
    return lr * (final + (1 - final) * 0.5 * (1 + np.cos(np.pi * x)))


def train_tiny_prior(photos, tiny_cfg, *, seed: int = 0, progress: bool = True, device="cpu"):
    """Train eps_psi from scratch on foreground patches of the photos; (unet, losses)."""
    from tqdm import tqdm

    c = tiny_cfg
    gen = torch.Generator().manual_seed(seed)
    sampler = PatchSampler(photos, c.size, c.photo_res, min_fg=c.min_fg)
    unet = build_unet(c.size, c.channels, c.layers_per_block, seed=seed).to(device)
    bf16 = prior_precision(c, device) == "bfloat16"
    channels_last = not bf16  # bfloat16's fast kernels here are NCHW ones (measured)
    if channels_last:
        unet.to(memory_format=torch.channels_last)
    unet.train()
    ab_all = make_scheduler().alphas_cumprod.to(device, torch.float32)
    opt = prior_optimizer(unet, c.lr)
    losses = []
    bar = tqdm(range(c.steps), desc="personalize (tiny)", unit="step", disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = prior_lr(c.lr, step, c.steps, c.warmup, c.lr_final)
        x0 = sampler.sample(c.batch, gen).to(device)
        noise = torch.randn(x0.shape, generator=gen).to(device)
        t = torch.randint(0, 1000, (x0.shape[0],), generator=gen).to(device)
        losses.append(prior_step(unet, opt, x0, noise, t, ab_all, channels_last, bf16))
        if step % 10 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    bar.close()
    # back to NCHW, the layout the cache holds and load_tiny gives (the training layout is
    # a speed choice of this loop, not a property of the prior)
    unet.to(memory_format=torch.contiguous_format)
    unet.eval().requires_grad_(False)
    return unet, losses


def load_tiny(path: Path, device="cpu") -> PixelUNet:
    """A cached tiny prior (diffusers layout, safetensors)."""
    from .models import quiet_libraries

    with quiet_libraries():
        unet = PixelUNet.from_pretrained(path / "unet", low_cpu_mem_usage=False)
    return unet.to(device).eval().requires_grad_(False)


def personalize_tiny(
    photos, tiny_cfg, *, seed: int = 0, progress: bool = True, cache: Path, force: bool = False
):
    """The tiny backend's personalisation (a
    :class:`~mitexture.guidance.cache.PersonalizeResult`): the prior trained from scratch on
    ``photos``, or loaded from ``cache/tiny/<key>`` when this exact training was done before,
    cached as DreamBooth's UNet is (:mod:`mitexture.guidance.cache`)."""
    from ..assets.photos import warn_if_few
    from .cache import cached_or_trained, load_cached

    warn_if_few(photos)
    key = tiny_cache_key(photos.digest(), tiny_cfg, seed)
    path = Path(cache) / "tiny" / key
    return cached_or_trained(
        path,
        key,
        load=lambda: load_cached(path, lambda: load_tiny(path)),
        train=lambda: train_tiny_prior(photos, tiny_cfg, seed=seed, progress=progress),
        info={"steps": tiny_cfg.steps},
        force=force,
    )
