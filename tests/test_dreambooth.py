"""DreamBooth personalisation on tiny random models: it learns the photos, leaves the base
model alone, and is cached by a key that changes with everything that matters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import write_photos

from mitexture.assets.photos import load_photos
from mitexture.config import PersonalizeConfig
from mitexture.errors import MitextureError
from mitexture.guidance import dreambooth as db


def denoising_loss(models, unet, photos, n=24, seed=123):
    """Mean epsilon-MSE of ``unet`` on fixed noisy latents of the photos (an independent
    evaluation: fixed crops, timesteps and noise)."""
    from mitexture.guidance.models import encode_prompts, latent_dist_encode

    size = models.image_size
    imgs = torch.stack([db._resize_shorter(im, size)[:, :size, :size] for im in photos.images])
    with torch.no_grad():
        z0 = latent_dist_encode(models.vae, imgs * 2 - 1)
        text = encode_prompts(models, ["a photo of sks object"])
        g = torch.Generator().manual_seed(seed)
        losses = []
        for _ in range(n // len(imgs)):
            t = torch.randint(50, 950, (len(imgs),), generator=g)
            noise = torch.randn(z0.shape, generator=g)
            ab = models.scheduler.alphas_cumprod[t].view(-1, 1, 1, 1).float()
            pred = unet(
                ab.sqrt() * z0 + (1 - ab).sqrt() * noise,
                t,
                encoder_hidden_states=text.expand(len(imgs), -1, -1),
            ).sample
            losses.append(float(((pred - noise) ** 2).mean()))
    return float(np.mean(losses))


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    return load_photos(write_photos(tmp_path_factory.mktemp("photos") / "p"))


def test_personalisation_lowers_the_loss_and_leaves_the_base_alone(tiny_models, photos, tmp_path):
    cfg = PersonalizeConfig(steps=60, lr=2e-3, cache_dir=str(tmp_path))
    base = {n: p.clone() for n, p in tiny_models.unet.state_dict().items()}
    before = denoising_loss(tiny_models, tiny_models.unet, photos)
    res = db.personalize(tiny_models, photos, cfg, seed=0, progress=False)
    after = denoising_loss(tiny_models, res.unet, photos)
    assert not res.cached and len(res.losses) == 60
    assert after < 0.8 * before, (before, after)
    for n, p in tiny_models.unet.state_dict().items():
        assert torch.equal(p, base[n]), n
    assert res.unet is not tiny_models.unet
    assert not any(p.requires_grad for p in res.unet.parameters())
    # on disk in the diffusers layout, safetensors weights
    assert (res.path / "unet" / "config.json").is_file()
    assert (res.path / "unet" / "diffusion_pytorch_model.safetensors").is_file()

    # a second call hits the cache: no training, the same weights
    def boom(*a, **k):
        raise AssertionError("trained again")

    orig = db.train_dreambooth
    db.train_dreambooth = boom
    try:
        again = db.personalize(tiny_models, photos, cfg, seed=0, progress=False)
    finally:
        db.train_dreambooth = orig
    assert again.cached and again.key == res.key and again.losses == []
    for (n, a), b in zip(
        res.unet.state_dict().items(), again.unet.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), n


def test_cache_key_depends_on_photos_masks_model_and_settings(photos):
    cfg = PersonalizeConfig()
    k = db.cache_key(photos.digest(), "m1", cfg, 0)
    assert k == db.cache_key(photos.digest(), "m1", cfg, 0)
    assert k != db.cache_key(photos.digest(), "m2", cfg, 0)
    assert k != db.cache_key(photos.digest(), "m1", cfg, 1)
    assert k != db.cache_key(photos.digest(), "m1", dataclasses.replace(cfg, steps=401), 0)
    assert k != db.cache_key(photos.digest(), "m1", dataclasses.replace(cfg, token="zzv"), 0)
    # where the cache lives is not part of what it holds
    assert k == db.cache_key(photos.digest(), "m1", dataclasses.replace(cfg, cache_dir="/x"), 0)
    masks = [m.copy() for m in photos.masks]
    masks[0][0, 0] = 1.0 - masks[0][0, 0]
    other = type(photos)(photos.images, masks, photos.paths)
    assert other.digest() != photos.digest()


def test_cache_key_follows_every_component_that_shapes_the_training(tiny_sd_dirs, photos):
    """The same SD folder personalised with the VAE or a TAESD, in float32 or bfloat16, makes
    four different UNets: four keys. The ControlNet (not used in training) changes none."""
    from mitexture.guidance.models import load_diffusion_models

    cfg = PersonalizeConfig(steps=0)  # the key without the training

    def key(tiny_vae=None, dtype="float32", controlnet=None):
        models = load_diffusion_models(
            str(tiny_sd_dirs["model"]), controlnet, dtype=dtype, tiny_vae=tiny_vae
        )
        return db.personalize(models, photos, cfg, progress=False).key

    taesd = str(tiny_sd_dirs["tiny_vae"])
    keys = {
        "vae": key(),
        "taesd": key(taesd),
        "vae-bf16": key(dtype="bfloat16"),
        "taesd-bf16": key(taesd, "bfloat16"),
    }
    assert len(set(keys.values())) == 4, keys
    assert key() == keys["vae"] and key(taesd) == keys["taesd"]
    assert key(controlnet=str(tiny_sd_dirs["controlnet"])) == keys["vae"]


def test_zero_steps_means_the_base_model(tiny_models, photos, tmp_path):
    res = db.personalize(
        tiny_models, photos, PersonalizeConfig(steps=0, cache_dir=str(tmp_path)), progress=False
    )
    assert res.unet is tiny_models.unet and res.path is None


def test_augmentation_crops_flips_and_keeps_range(photos):
    size = 32
    resized = [db._resize_shorter(im, size) for im in photos.images]
    assert min(resized[0].shape[1:]) == size
    gen = torch.Generator().manual_seed(0)
    batch = db.augment(resized, size, PersonalizeConfig(crop_scale=0.8), gen, 6)
    assert batch.shape == (6, 3, size, size)
    assert batch.min() >= -1.0 - 1e-5 and batch.max() <= 1.0 + 1e-5


def test_photos_need_a_foreground(tmp_path):
    from mitexture.assets.images import save_png

    d = tmp_path / "opaque"
    d.mkdir()
    save_png(d / "a.jpg.png", np.full((8, 8, 3), 0.5, np.float32))
    with pytest.raises(MitextureError, match="no alpha channel.*--masks"):
        load_photos(d, auto=False)
    m = tmp_path / "masks"
    m.mkdir()
    mask = np.zeros((8, 8, 3), np.float32)
    mask[2:6, 2:6] = 1.0
    save_png(m / "a.jpg.png", mask, srgb=False)
    ph = load_photos(d, m)
    assert ph.masks[0][3, 3] == pytest.approx(1.0) and ph.masks[0][0, 0] == 0.0
    assert np.allclose(ph.images[0][0, 0], 1.0)  # background composited to white
    with pytest.raises(MitextureError, match="photo folder not found"):
        load_photos(tmp_path / "nope")
    with pytest.raises(MitextureError, match="no mask for"):
        load_photos(d, tmp_path)


def test_a_damaged_cache_entry_is_named_with_what_to_do(tiny_models, photos, tmp_path):
    cfg = PersonalizeConfig(steps=1, cache_dir=str(tmp_path))
    res = db.personalize(tiny_models, photos, cfg, seed=0, progress=False)
    weights = res.path / "unet" / "diffusion_pytorch_model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(MitextureError) as info:
        db.personalize(tiny_models, photos, cfg, seed=0, progress=False)
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 400, msg
    assert f"personalised model in '{res.path}' is corrupt or unreadable" in msg, msg
    assert "SafetensorError" in msg and "delete that folder to retrain" in msg, msg
