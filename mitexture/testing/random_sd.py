"""Randomly initialised Stable Diffusion components (the real diffusers / transformers classes).

No weights can be downloaded on the development machines, so the tests and benchmarks build
the models from configs and save them in the layout the hub uses; the loader
(:mod:`mitexture.guidance.models`) then reads them back through exactly the code path that
real weights take. A test fixture: product code never imports it (see :mod:`mitexture.testing`).

Two scales:

* ``"tiny"``: 32 x 32 images, 16 x 16 x 4 latents (VAE scale factor 2), a two-level UNet whose
  time embedding is 128 wide (deliberately not SD's 1280, so nothing can hard-code it), a
  3-layer CLIP text encoder of width 32. Everything runs on a CPU in milliseconds.
* ``"sd"``: exactly SD-1.5-shaped (860 M UNet parameters, 768-d CLIP text encoder, 8x VAE),
  random weights; for benchmarks of the real compute cost only, too big for tests.

The tokenizer is a small byte-level BPE with CLIP's conventions (every byte symbol with and
without ``</w>``, a few merges, ``<|startoftext|>`` / ``<|endoftext|>``), built offline from a
``vocab.json`` + ``merges.txt`` as in SD's ``tokenizer/`` folder.
"""

from __future__ import annotations

import inspect
import json
import math
import tempfile
from pathlib import Path
from typing import Any

from ..guidance.models import quiet_libraries
from ..guidance.seed import seeded

SCALES = ("tiny", "sd")
MODEL_MAX_LENGTH = 77  # SD's prompt length; cheap even for the tiny text encoder

# words the test and benchmark prompts use, so they tokenize into a few merged symbols
_MERGE_WORDS = (
    "a", "photo", "of", "sks", "object", "the", "front", "side", "back", "overhead", "view",
)  # fmt: skip

# SD 1.5's scheduler (its hub folder stores a PNDMScheduler config with these values)
_SCHEDULER_CONFIG = {
    "num_train_timesteps": 1000,
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "prediction_type": "epsilon",
    "clip_sample": False,
    "steps_offset": 1,
}


def _check_scale(scale: str) -> None:
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, not {scale!r}")


# ----------------------------------------------------------------------------- configs
def unet_config(scale: str = "tiny") -> dict[str, Any]:
    """UNet2DConditionModel config; "sd" is SD 1.5's ``unet/config.json``."""
    _check_scale(scale)
    if scale == "sd":
        return {
            "sample_size": 64,
            "in_channels": 4,
            "out_channels": 4,
            "block_out_channels": (320, 640, 1280, 1280),
            "layers_per_block": 2,
            "down_block_types": ("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
            "up_block_types": ("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
            "cross_attention_dim": 768,
            "attention_head_dim": 8,
            "norm_num_groups": 32,
            "flip_sin_to_cos": True,
            "freq_shift": 0,
        }
    # SD's pattern (attention on the fine levels, none on the coarsest) in two levels
    return {
        "sample_size": 16,
        "in_channels": 4,
        "out_channels": 4,
        "block_out_channels": (32, 64),
        "layers_per_block": 1,
        "down_block_types": ("CrossAttnDownBlock2D", "DownBlock2D"),
        "up_block_types": ("UpBlock2D", "CrossAttnUpBlock2D"),
        "cross_attention_dim": 32,
        "attention_head_dim": 8,
        "norm_num_groups": 32,
        "flip_sin_to_cos": True,
        "freq_shift": 0,
    }


def vae_config(scale: str = "tiny") -> dict[str, Any]:
    """AutoencoderKL config; "sd" is SD 1.5's ``vae/config.json``."""
    _check_scale(scale)
    channels = (128, 256, 512, 512) if scale == "sd" else (32, 64)
    return {
        "in_channels": 3,
        "out_channels": 3,
        "block_out_channels": channels,
        "down_block_types": ("DownEncoderBlock2D",) * len(channels),
        "up_block_types": ("UpDecoderBlock2D",) * len(channels),
        "layers_per_block": 2 if scale == "sd" else 1,
        "latent_channels": 4,
        "norm_num_groups": 32,
        "sample_size": 512 if scale == "sd" else 32,
        "scaling_factor": 0.18215,
    }


def _vae_scale_factor(scale: str) -> int:
    return 2 ** (len(vae_config(scale)["block_out_channels"]) - 1)


def tiny_vae_config(scale: str = "tiny") -> dict[str, Any]:
    """AutoencoderTiny (TAESD) config; "sd" is ``madebyollin/taesd``'s (diffusers' defaults)."""
    _check_scale(scale)
    if scale == "sd":
        return {"latent_channels": 4}
    # one stride-2 level per VAE level beyond the first: the same latent grid as the VAE
    levels = len(vae_config(scale)["block_out_channels"])
    return {
        "encoder_block_out_channels": (16,) * levels,
        "decoder_block_out_channels": (16,) * levels,
        "num_encoder_blocks": (1,) * levels,
        "num_decoder_blocks": (1,) * levels,
        "latent_channels": vae_config(scale)["latent_channels"],
    }


def text_config(scale: str = "tiny", *, bos_token_id: int = 0, eos_token_id: int = 2) -> dict:
    """CLIPTextConfig keywords; "sd" is CLIP ViT-L/14's text tower (SD 1.5's text encoder)."""
    _check_scale(scale)
    common = {
        "max_position_embeddings": MODEL_MAX_LENGTH,
        "hidden_act": "quick_gelu",
        "layer_norm_eps": 1e-5,
        "bos_token_id": bos_token_id,
        "eos_token_id": eos_token_id,
        # CLIP pads with <|endoftext|>
        "pad_token_id": eos_token_id,
    }
    if scale == "sd":
        return {
            **common,
            "vocab_size": 49408,
            "hidden_size": 768,
            "intermediate_size": 3072,
            "num_hidden_layers": 12,
            "num_attention_heads": 12,
            "projection_dim": 768,
        }
    return {
        **common,
        "vocab_size": 1000,
        "hidden_size": 32,
        "intermediate_size": 37,
        "num_hidden_layers": 3,
        "num_attention_heads": 4,
        "projection_dim": 32,
    }


# ----------------------------------------------------------------------------- tokenizer
def _byte_symbols() -> list[str]:
    """The 256 printable stand-ins byte-level BPE (GPT-2, CLIP) uses for the bytes 0..255."""
    printable = [
        *range(ord("!"), ord("~") + 1),
        *range(ord("¡"), ord("¬") + 1),
        *range(ord("®"), ord("ÿ") + 1),
    ]
    codes = dict(zip(printable, printable, strict=True))
    extra = 0
    for b in range(256):
        if b not in codes:
            codes[b] = 256 + extra
            extra += 1
    return [chr(codes[b]) for b in range(256)]


def _vocab_and_merges() -> tuple[dict[str, int], list[str]]:
    symbols = _byte_symbols()
    vocab: dict[str, int] = {}
    for s in symbols:
        vocab[s] = len(vocab)
    for s in symbols:
        vocab[s + "</w>"] = len(vocab)
    merges: list[str] = []
    for word in _MERGE_WORDS:
        # left-to-right merges ending in the word-final symbol, as CLIP's merges.txt spells them
        parts = list(word[:-1]) + [word[-1] + "</w>"]
        while len(parts) > 1:
            merge = f"{parts[0]} {parts[1]}"
            merged = parts[0] + parts[1]
            if merged not in vocab:
                merges.append(merge)
                vocab[merged] = len(vocab)
            parts = [merged] + parts[2:]
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return vocab, merges


def write_tokenizer_files(folder: str | Path, model_max_length: int = MODEL_MAX_LENGTH) -> Path:
    """Write a CLIP-style tokenizer folder as SD's hub repo holds it (vocab.json, merges.txt,
    tokenizer_config.json, special_tokens_map.json); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vocab, merges = _vocab_and_merges()
    (folder / "vocab.json").write_text(json.dumps(vocab, ensure_ascii=False), encoding="utf-8")
    (folder / "merges.txt").write_text(
        "#version: 0.2\n" + "\n".join(merges) + "\n", encoding="utf-8"
    )
    special = {
        "bos_token": "<|startoftext|>",
        "eos_token": "<|endoftext|>",
        "pad_token": "<|endoftext|>",
        "unk_token": "<|endoftext|>",
    }
    (folder / "special_tokens_map.json").write_text(json.dumps(special, indent=2))
    config = {
        **special,
        "tokenizer_class": "CLIPTokenizer",
        "model_max_length": model_max_length,
        "do_lower_case": True,
        "add_prefix_space": False,
        "errors": "replace",
    }
    (folder / "tokenizer_config.json").write_text(json.dumps(config, indent=2))
    return folder


def build_random_tokenizer(model_max_length: int = MODEL_MAX_LENGTH):
    """A CLIPTokenizer read back from :func:`write_tokenizer_files` (as ``from_pretrained``
    reads SD's tokenizer folder)."""
    from transformers import CLIPTokenizer

    with tempfile.TemporaryDirectory() as tmp:
        return CLIPTokenizer.from_pretrained(write_tokenizer_files(tmp, model_max_length))


# ----------------------------------------------------------------------------- models
def build_random_sd(scale: str = "tiny", seed: int = 0) -> dict[str, Any]:
    """Random SD components ``{tokenizer, text_encoder, vae, unet, scheduler}`` at ``scale``.

    Each model is initialised from its own seed (``seed`` + a per-component offset), so the
    components do not depend on the order in which they are built.
    """
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    _check_scale(scale)
    tokenizer = build_random_tokenizer()
    with seeded(seed + 1):
        text_encoder = CLIPTextModel(
            CLIPTextConfig(
                **text_config(
                    scale,
                    bos_token_id=tokenizer.bos_token_id,
                    eos_token_id=tokenizer.eos_token_id,
                )
            )
        )
    with seeded(seed + 2):
        vae = AutoencoderKL(**vae_config(scale))
    with seeded(seed + 3):
        unet = UNet2DConditionModel(**unet_config(scale))
    scheduler = DDPMScheduler(**_SCHEDULER_CONFIG)
    for m in (text_encoder, vae, unet):
        m.eval()
    return {
        "tokenizer": tokenizer,
        "text_encoder": text_encoder,
        "vae": vae,
        "unet": unet,
        "scheduler": scheduler,
    }


def controlnet_conditioning_channels(vae_scale_factor: int, scale: str = "tiny") -> tuple:
    """``conditioning_embedding_out_channels`` whose stride-2 convolutions bring a full-size
    conditioning image down to the latent grid: log2(vae_scale_factor) + 1 entries."""
    _check_scale(scale)
    levels = int(round(math.log2(vae_scale_factor))) + 1
    if 2 ** (levels - 1) != vae_scale_factor:
        raise ValueError(f"the VAE scale factor must be a power of two, not {vae_scale_factor}")
    widths = (16, 32, 96, 256) if scale == "sd" else (8, 16, 32, 64)
    if levels > len(widths):
        widths = widths + (widths[-1],) * (levels - len(widths))
    return widths[:levels]


def build_random_controlnet(
    unet_config_or_unet, scale: str = "tiny", seed: int = 0, *, vae_scale_factor: int | None = None
):
    """A random ControlNetModel that fits ``unet_config_or_unet`` (a UNet or its config).

    ``vae_scale_factor`` defaults to that of :func:`vae_config` at ``scale``. ControlNet's
    "zero convolutions" are re-initialised with ordinary random weights: a zero ControlNet
    would add nothing to the UNet, and the tests and benchmarks need its residuals to matter
    (a trained one's do).
    """
    import torch
    from diffusers import ControlNetModel

    _check_scale(scale)
    config = getattr(unet_config_or_unet, "config", unet_config_or_unet)
    config = dict(config)
    accepted = inspect.signature(ControlNetModel.__init__).parameters
    kwargs = {k: v for k, v in config.items() if k in accepted and not k.startswith("_")}
    # a ControlNet has only the encoder half: the UNet's up blocks and output have no match
    kwargs.pop("sample_size", None)
    sf = vae_scale_factor or _vae_scale_factor(scale)
    kwargs["conditioning_embedding_out_channels"] = controlnet_conditioning_channels(sf, scale)
    kwargs["conditioning_channels"] = 3
    with seeded(seed + 4):
        controlnet = ControlNetModel(**kwargs)
        zero_convs = [
            *controlnet.controlnet_down_blocks,
            controlnet.controlnet_mid_block,
            controlnet.controlnet_cond_embedding.conv_out,
        ]
        for conv in zero_convs:
            conv.reset_parameters()
            with torch.no_grad():
                conv.weight.mul_(0.1)  # small residuals, as after ControlNet training
    return controlnet.eval()


def build_random_tiny_vae(scale: str = "tiny", seed: int = 0):
    """A random AutoencoderTiny (TAESD) with the VAE's latent channels and scale factor."""
    from diffusers import AutoencoderTiny

    with seeded(seed + 5):
        return AutoencoderTiny(**tiny_vae_config(scale)).eval()


# ----------------------------------------------------------------------------- saving
def _model_index() -> dict[str, Any]:
    import diffusers

    # what StableDiffusionPipeline.save_pretrained writes for SD 1.5 without a safety checker;
    # the scheduler is stored as SD's hub repo stores it (a PNDMScheduler config)
    return {
        "_class_name": "StableDiffusionPipeline",
        "_diffusers_version": diffusers.__version__,
        "feature_extractor": [None, None],
        "image_encoder": [None, None],
        "requires_safety_checker": False,
        "safety_checker": [None, None],
        "scheduler": ["diffusers", "PNDMScheduler"],
        "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"],
        "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"],
    }


def save_random_sd(
    folder: str | Path,
    scale: str = "tiny",
    seed: int = 0,
    *,
    controlnet: bool = True,
    tiny_vae: bool = False,
) -> dict[str, Path]:
    """Save random models in the hub's diffusers layout under ``folder``.

    ``folder/model`` is a full SD pipeline folder (model_index.json, unet/, vae/,
    text_encoder/, tokenizer/, scheduler/), ``folder/controlnet`` a standalone ControlNet
    folder and ``folder/taesd`` an AutoencoderTiny folder, as their hub repos hold them.
    Returns ``{"model": ..., "controlnet": ..., "tiny_vae": ...}`` (only those written).
    """
    with quiet_libraries():  # transformers 5 shows a progress bar for writing one shard
        return _save_random_sd(Path(folder), scale, seed, controlnet, tiny_vae)


def _save_random_sd(
    folder: Path, scale: str, seed: int, controlnet: bool, tiny_vae: bool
) -> dict[str, Path]:
    from diffusers import PNDMScheduler

    model_dir = folder / "model"
    model_dir.mkdir(parents=True, exist_ok=True)
    parts = build_random_sd(scale, seed)
    parts["unet"].save_pretrained(model_dir / "unet", safe_serialization=True)
    parts["vae"].save_pretrained(model_dir / "vae", safe_serialization=True)
    parts["text_encoder"].save_pretrained(model_dir / "text_encoder")
    write_tokenizer_files(model_dir / "tokenizer")
    PNDMScheduler.from_config(
        {**parts["scheduler"].config, "skip_prk_steps": True, "set_alpha_to_one": False}
    ).save_pretrained(model_dir / "scheduler")
    (model_dir / "model_index.json").write_text(json.dumps(_model_index(), indent=2) + "\n")
    paths = {"model": model_dir}
    if controlnet:
        net = build_random_controlnet(parts["unet"], scale, seed)
        net.save_pretrained(folder / "controlnet", safe_serialization=True)
        paths["controlnet"] = folder / "controlnet"
    if tiny_vae:
        build_random_tiny_vae(scale, seed).save_pretrained(
            folder / "taesd", safe_serialization=True
        )
        paths["tiny_vae"] = folder / "taesd"
    return paths
