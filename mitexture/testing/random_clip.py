"""A randomly initialised tiny CLIP, saved in the layout of a CLIP hub repo (the real
transformers classes), for tests and demos without weights."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ..evaluate.clip import CLIP_MEAN, CLIP_STD
from ..guidance.models import quiet_libraries
from ..guidance.seed import seeded
from .random_sd import build_random_tokenizer, text_config, write_tokenizer_files

_BICUBIC = 3  # PIL's code for bicubic, what CLIP's preprocessor_config.json names as "resample"


def random_clip_config(image_size: int = 32) -> dict[str, Any]:
    """A tiny ``CLIPConfig`` (as keywords): a 2-layer ViT of width 32 on ``image_size`` px
    inputs (8 px patches) and a 2-layer text tower, both projected to 32 dimensions."""
    tok = build_random_tokenizer()  # the tokenizer files save_random_clip writes
    text = text_config("tiny", bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id)
    text["num_hidden_layers"] = 2
    vision = {
        "image_size": int(image_size),
        "patch_size": 8,
        "hidden_size": 32,
        "intermediate_size": 37,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "hidden_act": "quick_gelu",
        "projection_dim": 32,
    }
    return {"text_config": text, "vision_config": vision, "projection_dim": 32}


def save_random_clip(folder: str | os.PathLike, seed: int = 0, *, image_size: int = 32) -> Path:
    """Save a randomly initialised tiny ``CLIPModel`` in the layout of a CLIP hub repo:
    ``config.json``, ``model.safetensors``, ``preprocessor_config.json`` (CLIP's, at
    ``image_size``) and the tokenizer files. Fully offline; returns the folder."""
    from transformers import CLIPConfig, CLIPModel

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with seeded(seed):  # without disturbing the caller's RNG
        model = CLIPModel(CLIPConfig(**random_clip_config(image_size))).eval()
    with quiet_libraries():
        model.save_pretrained(folder, safe_serialization=True)
    s = int(image_size)
    pre = {
        "crop_size": {"height": s, "width": s},
        "do_center_crop": True,
        "do_convert_rgb": True,
        "do_normalize": True,
        "do_rescale": True,
        "do_resize": True,
        "image_mean": list(CLIP_MEAN),
        "image_processor_type": "CLIPImageProcessor",
        "image_std": list(CLIP_STD),
        "resample": _BICUBIC,
        "rescale_factor": 1.0 / 255.0,
        "size": {"shortest_edge": s},
    }
    (folder / "preprocessor_config.json").write_text(json.dumps(pre, indent=2) + "\n")
    write_tokenizer_files(folder)
    return folder
