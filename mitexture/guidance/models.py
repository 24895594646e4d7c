"""Loading Stable Diffusion 1.5 and a ControlNet through diffusers, from a folder or a hub id.

A model is named either by a local folder in the diffusers layout or by a Hugging Face hub id.
Hub ids are looked up in the user's HF cache first and downloaded only when that fails and the
hub is allowed (``HF_HUB_OFFLINE`` unset), through :mod:`mitexture.hub`; any failure is one
line that says how to provide the weights, and a damaged copy is named as such. The tests run
this exact code on tiny random models saved to a folder and to a fake HF cache
(:mod:`mitexture.testing.random_sd`).

diffusers and transformers are imported inside the functions: importing diffusers alone takes
seconds, and ``import mitexture.guidance.models`` must stay cheap.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import MitextureError, one_line
from ..hub import looks_like_path, snapshot, unreadable_message

if TYPE_CHECKING:
    import torch

# Only the diffusers-format fp32 safetensors, configs and tokenizer files: the hub repos also
# hold .bin / .ckpt / fp16 copies of every weight file, several GB that are never read.
SD_PATTERNS = [
    "model_index.json",
    "scheduler/*",
    "text_encoder/config.json",
    "text_encoder/model.safetensors",
    "tokenizer/*",
    "unet/config.json",
    "unet/diffusion_pytorch_model.safetensors",
    "vae/config.json",
    "vae/diffusion_pytorch_model.safetensors",
]
SINGLE_MODEL_PATTERNS = ["config.json", "diffusion_pytorch_model.safetensors"]

_WHAT = {
    # what: (words for messages, marker file, default allow_patterns)
    "model": ("Stable Diffusion weights", "model_index.json", SD_PATTERNS),
    "controlnet": ("ControlNet weights", "config.json", SINGLE_MODEL_PATTERNS),
    "vae": ("VAE weights", "config.json", SINGLE_MODEL_PATTERNS),
}
# how a user points the CLI at a folder (--set is the generic config override)
_OPTION = {
    "model": "--model DIR",
    "controlnet": "--set model.controlnet=DIR",
    "vae": "--set model.tiny_vae=DIR",
}
_DTYPES = ("float32", "float16", "bfloat16")
_TEXT_SUFFIXES = (".json", ".txt")
_TEXT_HASH_LIMIT = 16 << 20  # configs and tokenizer files; weights are never hashed whole


def resolve_model(spec: str, what: str, *, allow_patterns: list[str] | None = None) -> Path:
    """The local folder that holds ``spec``: a diffusers folder as-is, or a hub id's snapshot.

    ``what`` is ``"model"`` (a full SD pipeline folder, marked by ``model_index.json``),
    ``"controlnet"`` or ``"vae"`` (one model, marked by ``config.json``). A hub id is taken
    from the HF cache (``HF_HUB_CACHE`` / ``HF_HOME``) and, failing that and unless
    ``HF_HUB_OFFLINE`` is set, downloaded (only ``allow_patterns``, by default the
    diffusers-format safetensors, configs and tokenizer). Raises MitextureError in one line.
    """
    if what not in _WHAT:
        raise ValueError(f"what must be one of {sorted(_WHAT)}, not {what!r}")
    words, marker, default_patterns = _WHAT[what]
    patterns = list(allow_patterns) if allow_patterns is not None else list(default_patterns)
    spec = str(spec).strip()
    if not spec:
        raise MitextureError(f"no {words} given")

    local = Path(spec).expanduser()
    if local.exists():
        if not local.is_dir():
            raise MitextureError(
                f"{words} '{spec}' is a file, not a diffusers model folder (convert a "
                "single-file checkpoint with diffusers' from_single_file(...).save_pretrained(DIR))"
            )
        if not (local / marker).is_file():
            raise MitextureError(
                f"{words} folder '{spec}' is not in the diffusers layout (no {marker} in it)"
            )
        return local.resolve()
    if looks_like_path(spec):
        raise MitextureError(f"{words} folder '{spec}' does not exist")
    return snapshot(spec, patterns, (marker,), words, _OPTION[what])


# ----------------------------------------------------------------------------- models
@dataclass
class DiffusionModels:
    """The frozen components of SD (+ ControlNet) on one device and dtype.

    Every size below is read from the loaded models' configs, so the same code runs the real
    SD 1.5 (64 x 64 x 4 latents, 1280-d time embedding) and the tiny random test models.
    """

    tokenizer: Any
    text_encoder: Any
    vae: Any
    """AutoencoderKL, or the AutoencoderTiny (TAESD) that replaced it for encoding."""
    unet: Any
    scheduler: Any
    """A diffusers DDPMScheduler with the base model's noise schedule."""
    controlnet: Any | None
    model_path: Path
    controlnet_path: Path | None
    model_key: str
    """16 hex digits identifying every component that shapes a DreamBooth training on these
    models (UNet, VAE or tiny VAE, text encoder, tokenizer, scheduler, dtype; see
    :func:`model_key`): the personalisation cache's key."""
    device: torch.device
    dtype: torch.dtype
    channels_last: bool = False
    """Whether the convolutional models (and so their inputs) use channels_last."""
    backend: str = "diffusers"
    """diffusers, or tiny: a pixel-space prior (``vae`` and ``text_encoder`` None)."""

    @property
    def vae_scale_factor(self) -> int:
        """Image pixels per latent pixel (8 for SD). An AutoencoderTiny registers its
        decoder's widths as ``block_out_channels`` too, one per 2x level."""
        if self.vae is None:  # pixel space
            return 1
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    @property
    def latent_channels(self) -> int:
        return int(self.unet.config.in_channels)

    @property
    def latent_size(self) -> int:
        """The latent resolution the UNet was trained at (64 for SD 1.5)."""
        size = self.unet.config.sample_size
        return int(size if isinstance(size, int) else size[0])

    @property
    def image_size(self) -> int:
        """The image resolution the model was trained at (512 for SD 1.5)."""
        return self.latent_size * self.vae_scale_factor

    @property
    def time_embed_dim(self) -> int:
        """Width of the UNet's time embedding, where the camera encoder's output is added."""
        return int(self.unet.time_embedding.linear_2.out_features)

    @property
    def cross_attention_dim(self) -> int:
        """Width of the text embeddings (1 for a prior without text conditioning)."""
        return int(getattr(self.unet.config, "cross_attention_dim", None) or 1)

    @property
    def scaling_factor(self) -> float:
        return float(self.vae.config.scaling_factor) if self.vae is not None else 1.0

    @property
    def prediction_type(self) -> str:
        return str(self.scheduler.config.prediction_type)


@contextlib.contextmanager
def quiet_libraries():
    """diffusers / transformers at error level, without progress bars, for one load."""
    from diffusers.utils import logging as dlog
    from transformers.utils import logging as tlog

    saved = (dlog.get_verbosity(), tlog.get_verbosity())
    bars = (dlog.is_progress_bar_enabled(), tlog.is_progress_bar_enabled())
    dlog.set_verbosity_error()
    tlog.set_verbosity_error()
    dlog.disable_progress_bar()
    tlog.disable_progress_bar()
    try:
        yield
    finally:
        dlog.set_verbosity(saved[0])
        tlog.set_verbosity(saved[1])
        if bars[0]:
            dlog.enable_progress_bar()
        if bars[1]:
            tlog.enable_progress_bar()


def _torch_dtype(dtype, device) -> torch.dtype:
    import torch

    if isinstance(dtype, torch.dtype):
        name = str(dtype).removeprefix("torch.")
    else:
        name = str(dtype)
    if name not in _DTYPES:
        raise MitextureError(f"dtype must be one of {', '.join(_DTYPES)}, not {dtype!r}")
    if name == "float16" and device.type == "cpu":
        # CPU fp16 kernels are missing or very slow for convolutions and attention
        raise MitextureError("float16 needs a CUDA device; on the CPU use bfloat16 or float32")
    return getattr(torch, name)


def _torch_device(device) -> torch.device:
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise MitextureError(f"device {device!r} is not a torch device ({one_line(exc)})") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise MitextureError(f"device {device!r} asked for, but torch sees no CUDA GPU")
    return dev


def _load_component(component: str, folder: Path, required: str | tuple[str, ...], load):
    """``load()``, with a missing or unreadable component turned into one line.

    ``required``: the file (or any one of the files) a readable folder must hold.
    """
    names = (required,) if isinstance(required, str) else required
    if not any((folder / n).is_file() for n in names):
        raise MitextureError(
            f"the {component} in '{folder}' is missing ({' or '.join(names)} not found)"
        )
    try:
        return load()
    except MitextureError:
        raise
    except Exception as exc:  # a truncated download, a damaged blob, a bad config
        raise MitextureError(unreadable_message(f"the {component}", folder, exc)) from exc


def _freeze(model, device, channels_last: bool = False):
    """Eval mode, no gradients, on ``device`` (the loaders already gave each model its dtype:
    a later ``.to(dtype)`` would override modules a model keeps in float32)."""
    import torch

    model.eval()
    model.requires_grad_(False)
    model.to(device=device)
    if channels_last:
        model.to(memory_format=torch.channels_last)
    return model


def folder_digest(folder: str | Path) -> str:
    """Hex digest of one model component's folder, cheap (reads no GB of weights).

    Small text files (configs, vocab.json, merges.txt) are hashed by content; every other
    file by name and size, plus its hub blob name (a content hash) for a cache snapshot's
    symlinks or its mtime for plain files. A missing folder has the digest of an empty one.
    """
    folder = Path(folder)
    h = hashlib.sha256()
    for f in sorted(folder.iterdir() if folder.is_dir() else []):
        if not f.is_file():
            continue
        st = f.stat()
        h.update(f"{f.name}\0{st.st_size}\0".encode())
        if f.suffix in _TEXT_SUFFIXES and st.st_size <= _TEXT_HASH_LIMIT:
            h.update(f.read_bytes())
        elif f.is_symlink():
            h.update(Path(os.readlink(f)).name.encode())
        else:
            h.update(str(st.st_mtime_ns).encode())
    return h.hexdigest()


def model_key(
    model_path: str | Path, *, tiny_vae: str | Path | None = None, dtype="float32"
) -> str:
    """16 hex digits identifying everything of the SD folder ``model_path`` that shapes a
    DreamBooth training on it (the personalisation cache's key, with the photos and settings).

    That is the UNet, the VAE that encodes the photos (or the AutoencoderTiny ``tiny_vae``
    folder that replaces it: a UNet trained on TAESD latents is not one trained on the VAE's),
    the text encoder and tokenizer that embed the prompt, the scheduler config (the noise
    schedule and prediction target) and ``dtype``, in which the frozen parts run. Not the
    ControlNet (personalisation never runs it) nor the device. Each folder's digest is
    :func:`folder_digest`.
    """
    root = Path(model_path)
    vae = ("tiny", folder_digest(tiny_vae)) if tiny_vae else ("kl", folder_digest(root / "vae"))
    parts = {
        "unet": folder_digest(root / "unet"),
        "vae": vae,
        "text_encoder": folder_digest(root / "text_encoder"),
        "tokenizer": folder_digest(root / "tokenizer"),
        "scheduler": folder_digest(root / "scheduler"),
        "dtype": str(dtype).removeprefix("torch."),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]


def _check_fits(models: DiffusionModels) -> None:
    """A ControlNet or TAESD made for another base model fails here, not as a shape error."""
    unet = models.unet.config
    if models.controlnet is not None:
        net = models.controlnet.config
        if (
            tuple(net.block_out_channels) != tuple(unet.block_out_channels)
            or net.cross_attention_dim != unet.cross_attention_dim
            or net.in_channels != unet.in_channels
        ):
            raise MitextureError(
                f"ControlNet '{models.controlnet_path}' does not fit the base model "
                f"'{models.model_path}' (block widths {tuple(net.block_out_channels)} vs "
                f"{tuple(unet.block_out_channels)}, cross-attention {net.cross_attention_dim} "
                f"vs {unet.cross_attention_dim})"
            )
    if models.vae.config.latent_channels != unet.in_channels:
        raise MitextureError(
            f"the VAE makes {models.vae.config.latent_channels}-channel latents but the UNet of "
            f"'{models.model_path}' takes {unet.in_channels}"
        )


def load_diffusion_models(
    model: str,
    controlnet: str | None,
    *,
    device="cpu",
    dtype="float32",
    tiny_vae: str | None = None,
    channels_last: bool = False,
) -> DiffusionModels:
    """Load SD (tokenizer, text encoder, VAE, UNet, DDPM scheduler) and optionally a ControlNet.

    ``model`` / ``controlnet`` / ``tiny_vae`` are local diffusers folders or hub ids (see
    :func:`resolve_model`); ``controlnet`` None or "" or "none" loads none. ``tiny_vae`` names
    an AutoencoderTiny (TAESD) that replaces the VAE (used to encode renders). Every model is
    in eval mode, frozen, on ``device`` in ``dtype`` (float32, bfloat16, or float16 on CUDA).
    """
    import torch
    import transformers

    dev = _torch_device(device)
    tdtype = _torch_dtype(dtype, dev)
    if controlnet is not None and str(controlnet).strip().lower() in ("", "none"):
        controlnet = None
    if tiny_vae is not None and not str(tiny_vae).strip():
        tiny_vae = None
    model_path = resolve_model(model, "model")
    controlnet_path = resolve_model(controlnet, "controlnet") if controlnet else None
    tiny_vae_path = resolve_model(tiny_vae, "vae") if tiny_vae else None

    from diffusers import (
        AutoencoderKL,
        AutoencoderTiny,
        ControlNetModel,
        DDPMScheduler,
        UNet2DConditionModel,
    )
    from diffusers.utils import is_accelerate_available
    from transformers import CLIPTextModel, CLIPTokenizer

    # transformers 5 renamed from_pretrained's torch_dtype to dtype (4.x ignores ``dtype``)
    text_dtype = {
        "dtype" if int(transformers.__version__.split(".")[0]) >= 5 else "torch_dtype": tdtype
    }
    # diffusers' default low_cpu_mem_usage=True needs accelerate (else it warns and falls back)
    low_mem = {"low_cpu_mem_usage": is_accelerate_available()}
    with quiet_libraries(), torch.no_grad():
        tokenizer = _load_component(
            "tokenizer",
            model_path / "tokenizer",
            ("vocab.json", "tokenizer.json"),
            lambda: CLIPTokenizer.from_pretrained(model_path, subfolder="tokenizer"),
        )
        text_encoder = _load_component(
            "text encoder",
            model_path / "text_encoder",
            "config.json",
            lambda: CLIPTextModel.from_pretrained(
                model_path, subfolder="text_encoder", **text_dtype
            ),
        )
        if tiny_vae_path is not None:
            vae = _load_component(
                "tiny VAE",
                tiny_vae_path,
                "config.json",
                lambda: AutoencoderTiny.from_pretrained(
                    tiny_vae_path, torch_dtype=tdtype, **low_mem
                ),
            )
        else:
            vae = _load_component(
                "VAE",
                model_path / "vae",
                "config.json",
                lambda: AutoencoderKL.from_pretrained(
                    model_path, subfolder="vae", torch_dtype=tdtype, **low_mem
                ),
            )
        unet = _load_component(
            "UNet",
            model_path / "unet",
            "config.json",
            lambda: UNet2DConditionModel.from_pretrained(
                model_path, subfolder="unet", torch_dtype=tdtype, **low_mem
            ),
        )
        # SD's hub folder stores a PNDM config; DDPM with the same betas is the training
        # schedule that score distillation adds noise with
        scheduler = _load_component(
            "scheduler",
            model_path / "scheduler",
            "scheduler_config.json",
            lambda: DDPMScheduler.from_pretrained(model_path, subfolder="scheduler"),
        )
        net = None
        if controlnet_path is not None:
            net = _load_component(
                "ControlNet",
                controlnet_path,
                "config.json",
                lambda: ControlNetModel.from_pretrained(
                    controlnet_path, torch_dtype=tdtype, **low_mem
                ),
            )
        _freeze(text_encoder, dev)
        _freeze(vae, dev, channels_last)
        _freeze(unet, dev, channels_last)
        if net is not None:
            _freeze(net, dev, channels_last)
    models = DiffusionModels(
        tokenizer=tokenizer,
        text_encoder=text_encoder,
        vae=vae,
        unet=unet,
        scheduler=scheduler,
        controlnet=net,
        model_path=model_path,
        controlnet_path=controlnet_path,
        model_key=model_key(model_path, tiny_vae=tiny_vae_path, dtype=tdtype),
        device=dev,
        dtype=tdtype,
        channels_last=channels_last,
    )
    _check_fits(models)
    return models


# ----------------------------------------------------------------------------- helpers
def encode_prompts(models: DiffusionModels, prompts: list[str]) -> torch.Tensor:
    """CLIP text embeddings (N, L, cross_attention_dim) of ``prompts``, padded to the
    tokenizer's length as SD was trained, on the models' device and dtype."""
    import torch

    if models.text_encoder is None:  # a prior without text: one empty token per prompt
        return torch.zeros(
            len(prompts), 1, models.cross_attention_dim, device=models.device, dtype=models.dtype
        )
    tok = models.tokenizer
    # a tokenizer folder without tokenizer_config.json reports an "infinite" model_max_length
    length = min(int(tok.model_max_length), models.text_encoder.config.max_position_embeddings)
    ids = tok(
        list(prompts),
        padding="max_length",
        max_length=length,
        truncation=True,
        return_tensors="pt",
    ).input_ids.to(models.device)
    with torch.no_grad():
        emb = models.text_encoder(ids)[0]
    return emb.to(device=models.device, dtype=models.dtype)


def latent_dist_encode(vae, images: torch.Tensor) -> torch.Tensor:
    """Scaled latents of ``images`` (B, 3, H, W) in [-1, 1]: the posterior mean for an
    AutoencoderKL, the latents of an AutoencoderTiny. Differentiable (SDS backpropagates
    through the encoder into the render). ``vae`` None: pixel space, the images themselves."""
    if vae is None:
        return images
    p = next(vae.parameters())
    out = vae.encode(images.to(device=p.device, dtype=p.dtype))
    latents = out.latent_dist.mean if hasattr(out, "latent_dist") else out.latents
    shift = getattr(vae.config, "shift_factor", None)
    if shift:
        latents = latents - shift
    return latents * vae.config.scaling_factor
