"""DreamBooth personalisation: fine-tune the whole UNet on the photos.

As the paper: the instance prompt "a photo of [V] object", photos over white with the shorter
edge resized to the model's resolution, random crops, no prior-preservation loss, the text
encoder frozen. The rest is diffusers' ``examples/dreambooth/train_dreambooth.py`` (the paper
gives no more): horizontal flips, the VAE frozen, AdamW (lr 5e-6, betas 0.9/0.999, weight
decay 1e-2, eps 1e-8, grad-norm clip 1).

The result is cached on disk (:mod:`mitexture.guidance.cache`) in the diffusers layout
(``<cache>/dreambooth/<key>/unet/`` with safetensors weights), keyed by a hash of the photos
and masks, every component of the base model that shapes the training
(``DiffusionModels.model_key``: UNet, VAE or tiny VAE, text encoder, tokenizer, scheduler,
dtype) and every setting that changes the weights: a second transfer with the same photos
loads it instead of training again.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..config import PersonalizeConfig
from ..errors import MitextureError
from .cache import PersonalizeResult, cache_root, cached_or_trained, load_cached
from .prompts import instance_prompt

CACHE_VERSION = 1
"""Bumped whenever the training procedure changes what a key's weights would be."""


def cache_key(photos_digest: str, model_key: str, cfg: PersonalizeConfig, seed: int) -> str:
    """Hash of everything that determines the personalised weights (not where they live)."""
    settings = asdict(cfg)
    settings.pop("cache_dir")
    blob = json.dumps(
        {
            "version": CACHE_VERSION,
            "photos": photos_digest,
            "model": model_key,
            "settings": settings,
            "seed": seed,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def training_resolution(models, cfg: PersonalizeConfig) -> int:
    """``personalize.resolution``, or the model's native image size (512 for SD)."""
    return int(cfg.resolution or models.image_size)


def _resize_shorter(img: np.ndarray, size: int):
    """(H, W, 3) [0, 1] -> torch (3, h, w) with the shorter edge = ``size`` (antialiased)."""
    import torch
    import torch.nn.functional as F

    h, w = img.shape[:2]
    s = size / min(h, w)
    nh, nw = max(size, round(h * s)), max(size, round(w * s))
    x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None]
    return F.interpolate(x, (nh, nw), mode="bilinear", antialias=True, align_corners=False)[0]


def augment(photos: list, size: int, cfg: PersonalizeConfig, gen, batch: int):
    """A batch of random crops (and flips) of the shorter-edge-resized photos, in [-1, 1]."""
    import torch
    import torch.nn.functional as F

    out = []
    for _ in range(batch):
        x = photos[int(torch.randint(len(photos), (1,), generator=gen))]
        _, h, w = x.shape
        side = max(8, round(cfg.crop_scale * size))
        y0 = int(torch.randint(h - side + 1, (1,), generator=gen))
        x0 = int(torch.randint(w - side + 1, (1,), generator=gen))
        crop = x[:, y0 : y0 + side, x0 : x0 + side]
        if side != size:
            crop = F.interpolate(crop[None], (size, size), mode="bilinear", antialias=True)[0]
        if cfg.flip and bool(torch.rand((), generator=gen) < 0.5):
            crop = crop.flip(-1)
        out.append(crop)
    return torch.stack(out) * 2.0 - 1.0


def personalize(
    models,
    photos,
    cfg: PersonalizeConfig,
    *,
    seed: int = 0,
    progress: bool = True,
    force: bool = False,
) -> PersonalizeResult:
    """The personalised UNet eps_psi for ``photos`` (a :class:`~mitexture.assets.photos.Photos`):
    from the cache when this exact training has been done before, else trained and cached.

    ``models.unet`` (the base model) is never modified: training runs on a copy.
    """
    from ..assets.photos import warn_if_few

    warn_if_few(photos)
    prompt = instance_prompt(cfg.prompt, cfg.token, cfg.class_word)
    key = cache_key(photos.digest(), models.model_key, cfg, seed)
    if cfg.steps == 0:  # no personalisation: eps_psi is the base model itself
        return PersonalizeResult(models.unet, key, None, cached=False, prompt=prompt)
    path = cache_root(cfg) / "dreambooth" / key
    return cached_or_trained(
        path,
        key,
        load=lambda: load_personalized(models, path),
        train=lambda: train_dreambooth(models, photos, cfg, prompt, seed=seed, progress=progress),
        info={"prompt": prompt, "steps": cfg.steps},
        prompt=prompt,
        force=force,
    )


def train_dreambooth(models, photos, cfg: PersonalizeConfig, prompt: str, *, seed=0, progress=True):
    """Fine-tune a float32 copy of ``models.unet`` on the photos; returns (unet, losses)."""
    import torch
    import torch.nn.functional as F
    from tqdm import tqdm

    from .models import encode_prompts

    dev = models.device
    size = training_resolution(models, cfg)
    resized = [_resize_shorter(im, size) for im in photos.images]
    text = encode_prompts(models, [prompt]).float()

    from .models import quiet_libraries

    with quiet_libraries():  # diffusers warns on any dtype cast after loading
        unet = copy.deepcopy(models.unet).to(dev, torch.float32)
    unet.train()
    unet.requires_grad_(True)
    params = [p for p in unet.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(
        params,
        lr=cfg.lr,
        betas=(cfg.adam_beta1, cfg.adam_beta2),
        weight_decay=cfg.weight_decay,
        eps=cfg.adam_eps,
    )
    sched = models.scheduler
    ab_all = sched.alphas_cumprod.to(dev, torch.float32)
    n_t = int(sched.config.num_train_timesteps)
    gen = torch.Generator().manual_seed(seed)
    losses = []
    bar = tqdm(range(cfg.steps), desc="personalize", unit="step", disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = cfg.lr * min(1.0, (step + 1) / cfg.warmup) if cfg.warmup else cfg.lr
        x = augment(resized, size, cfg, gen, cfg.batch).to(dev)
        with torch.no_grad():
            z0 = _sample_latents(models, x, gen)
        noise = torch.randn(z0.shape, generator=gen).to(dev)
        t = torch.randint(0, n_t, (z0.shape[0],), generator=gen).to(dev)
        ab = ab_all[t].view(-1, 1, 1, 1)
        z_t = ab.sqrt() * z0 + (1 - ab).sqrt() * noise
        if models.prediction_type == "v_prediction":
            target = ab.sqrt() * noise - (1 - ab).sqrt() * z0
        else:
            target = noise
        pred = unet(z_t, t, encoder_hidden_states=text.expand(z0.shape[0], -1, -1)).sample
        loss = F.mse_loss(pred.float(), target)
        if not torch.isfinite(loss):
            raise MitextureError(f"personalisation diverged at step {step} (loss {loss.item()})")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        opt.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
    bar.close()
    unet.eval()
    unet.requires_grad_(False)
    return unet, losses


def _sample_latents(models, x, gen):
    """Scaled latents of images in [-1, 1] (a sample of the VAE's posterior, as diffusers'
    DreamBooth script does; a tiny VAE's deterministic latents otherwise)."""
    import torch

    vae = models.vae
    enc = vae.encode(x.to(models.dtype))
    if hasattr(enc, "latent_dist"):
        d = enc.latent_dist
        z = d.mean + d.std * torch.randn(d.mean.shape, generator=gen).to(d.mean)
    else:
        z = enc.latents
    return z.float() * float(vae.config.scaling_factor)


def load_personalized(models, path: Path):
    """A cached personalised UNet, frozen, on the models' device and dtype."""
    from diffusers import UNet2DConditionModel

    from .models import quiet_libraries

    def load():
        with quiet_libraries():
            return UNet2DConditionModel.from_pretrained(path / "unet", low_cpu_mem_usage=False)

    unet = load_cached(path, load)
    with quiet_libraries():  # diffusers warns on any dtype cast after loading
        unet.to(models.device, models.dtype).eval().requires_grad_(False)
    if getattr(models, "channels_last", False):
        import torch

        unet.to(memory_format=torch.channels_last)
    return unet
