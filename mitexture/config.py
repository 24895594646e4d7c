"""Typed dataclass configs; YAML presets in configs/ map onto them; ``a.b=c`` overrides.

Every field carries an attribute docstring (the string literal under it); ``field_docs``
reads them back for ``--help-config``. Unknown keys, wrong types and out-of-range values are
``MitextureError``s naming the key.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from .errors import MitextureError, one_line

T = TypeVar("T")


# --------------------------------------------------------------------------- config classes
@dataclass
class RenderConfig:
    """How renders are made during optimisation."""

    res: int = 256
    """Render width in pixels; fit resamples its views to it (aspect ratio kept)."""
    spp: int = 4
    """Samples per pixel of each optimisation render."""
    max_depth: int = 2
    """prb path depth: 2 = direct light only, 3 = one indirect bounce."""
    variant: str = "llvm_ad_rgb"
    """Mitsuba variant: llvm_ad_rgb (CPU) or cuda_ad_rgb (GPU)."""
    threads: int = 0
    """Threads for Dr.Jit and torch together (0 = all cores)."""
    rfilter: Literal["box", "gaussian", "tent"] = "box"
    """Film reconstruction filter (box integrates each pixel exactly)."""
    sampler: Literal["independent", "multijitter"] = "independent"
    """Mitsuba sampler of the renders: independent (uniform random numbers) or multijitter
    (stratified in each dimension, for any sample count)."""
    views_res: int = 512
    """Size of the 4 standard views written to renders/ at the end."""
    views_spp: int = 64
    """Samples per pixel of those views."""

    def validate(self) -> None:
        _positive(self, "res", "spp", "views_res", "views_spp")
        if self.max_depth < 2:
            raise MitextureError("render.max_depth must be >= 2 (2 = direct lighting)")


@dataclass
class FitRenderConfig(RenderConfig):
    """How fit renders its training views at each step."""

    spp: int = 8
    """Samples per pixel of each step's image (the one compared with the photo); with
    spp_start, the last stage's."""
    spp_grad: int = 4
    """Samples per pixel of the gradient (adjoint) pass, at most spp (0 = spp). Near
    convergence most of the gradient's variance is the image's Monte Carlo noise times the
    adjoint, so samples in the image buy most of what samples in both buy, for less: under
    the warehouse's lamps 8 / 4 relights 0.5-1.5 dB better than 4 / 4 for 6-18 % more time
    per step (benchmarks/README.md, fit_grid.py)."""
    spp_start: int = 0
    """Samples per pixel of the first stages' image (0 = spp throughout): the samples
    double in stages of equal length, spp_start, 2 spp_start, ... up to spp, the gradient
    pass's in the same ratio. What the maps keep of the renders' noise is mostly the last
    stage's under soft or sunlit light, not under lamps: the first half at 4 / 2 relit spot
    -0.02 to +0.08 dB under an interior's windows and a sun for 0.8-0.9x the time, but
    spot under small studio lamps -0.10 and animal under a warehouse's lamps -0.42 dB
    (benchmarks/README.md, fit_grid.py)."""
    res_start: float = 1.0
    """Image width of the first stage's renders as a fraction of res (1 = res throughout):
    the width doubles in stages of equal length up to res, each stage comparing its renders
    with the views area-averaged to its size. With spp_start too, the run has as many
    stages as the longer of the two doublings, and both reach res and spp in the last one.
    0.5 (the first half at 128 of 256 px) relit spot 33.14-33.17 dB against 33.09 under an
    interior's windows and the same under a sun for about 0.7x the time, but 31.20 against
    31.88 under small studio lamps (benchmarks/README.md, fit_grid.py)."""
    max_depth: int = 3
    """3: one indirect bounce. Real objects interreflect, and what direct light alone cannot
    explain is baked into the albedo: relit, evo_bowl's inside under a warehouse's lamps
    26.4 -> 29.2 dB, spot under st_fagans 31.9 -> 32.7 dB, for 1.5-1.7x the step
    (benchmarks/README.md, fit_grid.py)."""
    sampler: Literal["independent", "multijitter"] = "multijitter"
    """multijitter: a fit's error is mostly its renders' Monte Carlo noise, and stratified
    samples halve its variance at 8 spp under a window-lit interior for about 1.1x the
    render's time (benchmarks/README.md, fit_grid.py)."""

    def validate(self) -> None:
        super().validate()
        _positive(self, "spp_grad", "spp_start", zero=True)  # 0 = off
        if not 0.0 < self.res_start <= 1.0:
            raise MitextureError("render.res_start must be in (0, 1] (a fraction of render.res)")

    @property
    def adjoint_spp(self) -> int:
        """The adjoint pass's samples per pixel: spp_grad, capped at spp (0 = spp)."""
        return min(self.spp_grad, self.spp) if self.spp_grad else self.spp

    def stages(self) -> list[tuple[float, int, int]]:
        """(image scale, image spp, adjoint spp) of each stage of a run, in order: the
        scale is the stage's image width over ``res`` (:attr:`res_start`), the samples
        :attr:`spp_start`'s. One stage at (1, spp, adjoint_spp) without either."""

        def doublings(start, end) -> list:
            out = [start] if 0 < start < end else []
            while out and out[-1] * 2 < end:
                out.append(out[-1] * 2)
            return out + [end]

        widths, samples = doublings(self.res_start, 1.0), doublings(self.spp_start, self.spp)
        n = max(len(widths), len(samples))
        # each list right-aligned: its start value holds until its own doublings begin
        widths = [widths[0]] * (n - len(widths)) + widths
        samples = [samples[0]] * (n - len(samples)) + samples
        grad = self.adjoint_spp
        return [
            (w, s, max(1, round(grad * s / self.spp))) for w, s in zip(widths, samples, strict=True)
        ]

    def stage_at(self, step: int, steps: int) -> tuple[float, int, int]:
        """(image scale, image spp, adjoint spp) of step ``step`` (0-based) of a ``steps``-step
        run."""
        stages = self.stages()
        return stages[min(len(stages) - 1, max(0, step) * len(stages) // max(1, steps))]


@dataclass
class TransferRenderConfig(RenderConfig):
    """How transfer renders: the differentiable render the gradient flows through, and the
    image the denoisers see."""

    forward_spp: int = 0
    """Samples per pixel of the image the denoisers see (0 = spp). Above spp, the step
    renders that image without gradients and swaps it in for the value of the spp render,
    whose gradient is kept (an unbiased estimate): the prior sees little Monte Carlo noise,
    which it would read as texture, and only the cheap spp render pays for the backward
    pass (measured in benchmarks/README.md, render_noise.py)."""
    exposure: float | Literal["auto"] = "auto"
    """The camera's exposure: the multiplier on the linear renders the denoisers and the
    colour anchor see (and renders/ shows). auto: fixed at the start of the run so that a
    flat texture of the photos' mean colour renders with the photos' median foreground
    luminance (the photos are auto-exposed; an envmap scaled by s gives the same texture);
    a number: that multiplier (1 = the envmap's brightness as given). The envmap keeps its
    brightness for relighting and the exports (mitexture/render/exposure.py)."""
    light_rotation: Literal["fixed", "random"] = "fixed"
    """How the envmap is turned about +Y during the distillation. fixed: always at
    envmap.rotation_deg. random: each step at an azimuth of its own (uniform, on top of
    envmap.rotation_deg), so a sun or a window lights every side of the object in turn and
    no side's light or shadow is worth baking into the albedo; measured worse under a sun
    (the texture turns to glossy metal patches instead: benchmarks/README.md,
    transfer_lighting.py), so not the default. The exposure, the views, the report and the
    exports use envmap.rotation_deg either way."""

    def validate(self) -> None:
        super().validate()
        _positive(self, "forward_spp", zero=True)  # 0 = render.spp
        if self.exposure != "auto" and not self.exposure > 0:
            raise MitextureError(f"render.exposure must be auto or > 0, got {self.exposure}")


@dataclass
class TextureConfig:
    """The optimised texture maps (albedo, roughness, metallic)."""

    res: int = 1024
    """Texture resolution in texels (square maps)."""
    kind: str = "bitmap"
    """Parameterisation, a registered one (``mitexture.texture.texture_kinds()``): bitmap
    (texels optimised directly) or hashgrid (a neural BRDF field, hash encoding + MLP,
    queried at every texel's 3D point; see the hashgrid section)."""
    levels: int = 5
    """Multi-resolution levels of the bitmap parameterisation: the map is the sum of
    upsampled levels at res, res/2, ...; coarse levels fill texels that few pixels see
    (1 = a plain bitmap)."""
    material_skip: int = 2
    """Finest pyramid levels that hold albedo only: roughness and metallic vary at
    res / 2**(detail_skip + material_skip) at most (a prior; they are far less observable
    than albedo)."""
    chroma_skip: int = 0
    """Finest pyramid levels whose albedo is one grey channel: colour varies at
    res / 2**(detail_skip + chroma_skip) at most, while luminance detail keeps every level
    (a prior against per-texel colour grain)."""
    grey_detail: Literal["additive", "relative", "srgb"] = "srgb"
    """What chroma_skip's grey levels do to the coarser levels' colour. srgb: add one offset
    to the colour's sRGB-encoded R, G and B (albedo = decode(encode(colour) + detail), the
    offset limited to what takes the lowest channel to 0 or the highest to 1), so the
    encoded map's opponent chroma stays the colour's; additive: the same offset on
    linear R, G and B (on a saturated colour an offset is a larger step on a dark channel's
    encoding, and a dark offset clips its weakest channel at 0 first: a speck of stronger
    colour); relative: scale the colour (albedo = colour * (1 + detail): a texel keeps its
    hue, a dark colour gets less detail). Measured in benchmarks/README.md
    (transfer_lighting.py): srgb takes a red-brown plush's relit chroma grain from 2.0-2.1
    to 1.1-1.3 of the photos' and pales a white bowl's dark berries under a dim sky."""
    detail_skip: int | Literal["auto"] = "auto"
    """Finest levels of res, res/2, ... left out of the bitmap pyramid (the maps are the
    bilinear upsampling of the rest). ``auto``: fit measures how many texels one pixel of
    its training views covers (the mip level those views sample) and leaves out the levels
    no pixel resolves, whose texels would otherwise collect Monte Carlo noise as speckle;
    transfer keeps every level (its prior, not its pixels, decides the detail)."""
    albedo_space: Literal["linear", "srgb"] = "linear"
    """What fit's Dr.Jit bitmap levels hold for albedo: linear values, or sRGB-encoded ones
    decoded into the map (Adam's steps, a fixed size per texel, are then even in sRGB: a
    dark texel moves as far in its encoded value as a bright one, not as far in linear
    albedo, where a step is several times its brightness). Bitmaps in fit only (transfer's
    torch pyramid holds linear albedo)."""
    init_albedo: float = 0.5
    """Initial linear albedo (grey)."""
    init_roughness: float = 0.5
    """Initial roughness."""
    init_metallic: float = 0.0
    """Initial metallic."""
    metallic_margin: float = 0.0
    """Bitmaps: the metallic parameters start this far below init_metallic (the map starts
    at max(0, init_metallic - margin)), a prior that metallic appears only where the
    gradients keep asking for it (about margin / lr steps of a steady push), not where their
    noise random-walks it up (benchmarks/README.md, transfer_lighting.py)."""
    init_from_photos: bool = False
    """transfer: start the albedo at the photos' mean foreground colour instead of
    init_albedo (bitmap textures)."""
    roughness_min: float = 0.05
    """Lower bound of roughness (near-mirror surfaces are unstable to fit)."""
    roughness_max: float = 1.0
    """Upper bound of roughness."""

    def validate(self) -> None:
        from .texture import texture_kinds  # the registry: import-light, no torch

        if self.kind not in texture_kinds():
            raise MitextureError(
                f"texture.kind must be one of {', '.join(texture_kinds())}, got {self.kind!r}"
            )
        _positive(self, "res", "levels")
        _positive(self, "material_skip", "chroma_skip", "metallic_margin", zero=True)
        if self.detail_skip != "auto" and self.detail_skip < 0:
            raise MitextureError("texture.detail_skip must be 'auto' or >= 0")
        if not 0.0 <= self.roughness_min < self.roughness_max <= 1.0:
            raise MitextureError("texture.roughness_min/max must satisfy 0 <= min < max <= 1")
        skip = 0 if self.detail_skip == "auto" else self.detail_skip
        if self.res >> (self.levels - 1 + skip) < 4:
            raise MitextureError(
                "texture.levels (+ detail_skip) too many for texture.res (coarsest level < 4)"
            )


@dataclass
class HashGridConfig:
    """The neural BRDF field used when texture.kind is hashgrid (instant-ngp's defaults)."""

    levels: int = 16
    """Resolution levels of the hash encoding."""
    features: int = 2
    """Features stored per level and grid vertex."""
    log2_table: int = 19
    """log2 of the hash table size per level (levels with fewer grid vertices are dense)."""
    base_res: int = 16
    """Grid resolution of the coarsest level, over the mesh's bounding box."""
    per_level_scale: float = 1.447
    """Resolution factor between successive levels (16 levels: 16 -> ~4096)."""
    hidden: int = 64
    """Neurons per hidden layer of the MLP."""
    hidden_layers: int = 1
    """Hidden layers of the MLP."""
    lr_encoding: float = 0.01
    """Adam learning rate of the hash table (the paper's)."""
    lr_mlp: float = 0.001
    """Adam learning rate of the MLP (the paper's); both follow optim's cosine decay."""

    def validate(self) -> None:
        _positive(self, "levels", "features", "base_res", "hidden", "lr_encoding", "lr_mlp")
        if not 4 <= self.log2_table <= 24:
            raise MitextureError("hashgrid.log2_table must be in [4, 24]")
        if not self.per_level_scale >= 1.0:
            raise MitextureError("hashgrid.per_level_scale must be >= 1")
        _positive(self, "hidden_layers", zero=True)


@dataclass
class EnvmapConfig:
    """Lighting: the envmap is used as given unless scaled or rotated here."""

    scale: float = 1.0
    """Multiplier on the envmap's radiance."""
    rotation_deg: float = 0.0
    """Rotation of the envmap about the world's +Y axis, in degrees."""

    def validate(self) -> None:
        if not self.scale > 0:
            raise MitextureError("envmap.scale must be > 0")


@dataclass
class OptimBase:
    """What every optimisation loop shares (fit and transfer): Adam on the texture with a
    short warm-up and a cosine-decayed learning rate, an optional moving average of the
    parameters, smoothness priors on the material maps, checkpoints."""

    steps: int = 600
    """Optimisation steps."""
    lr: float = 0.03
    """Adam learning rate (bitmaps: of the coarsest pyramid level; the hash-grid field uses
    its own rates, hashgrid.lr_*)."""
    level_lr: float = 1.0
    """Each finer pyramid level's rate is this times the next coarser one's (1 = the same
    rate everywhere). Adam moves every texel by about lr per step whatever its gradient's
    size, so texels that few pixels observe random-walk into speckle at the full rate."""
    lr_final: float = 0.003
    """Learning rate reached at the last step (cosine decay)."""
    warmup: int = 20
    """Steps of linear learning-rate warm-up before the cosine decay."""
    ema: float = 0.98
    """Decay of the moving average of the texture parameters that becomes the result
    (0 = the last iterate); averages out Monte Carlo gradient noise."""
    tv_roughness: float = 0.03
    """Total-variation smoothness weight on roughness."""
    tv_metallic: float = 0.03
    """Total-variation smoothness weight on metallic."""
    checkpoint_every: int = 100
    """Steps between checkpoints (resume points)."""

    def validate(self) -> None:
        _positive(self, "steps", "lr", "lr_final", "checkpoint_every")
        if not 0.0 <= self.ema < 1.0:
            raise MitextureError("optim.ema must be in [0, 1)")
        if not 0.0 < self.level_lr <= 1.0:
            raise MitextureError("optim.level_lr must be in (0, 1]")
        _positive(self, "tv_roughness", "tv_metallic", "warmup", zero=True)


@dataclass
class OptimConfig(OptimBase):
    """fit: Adam on the texture maps against the photos, with a cosine-decayed rate."""

    batch: int = 1
    """Views rendered per step."""
    loss: Literal["srgb_mse", "l1", "l2"] = "srgb_mse"
    """Photometric loss on coverage-premultiplied colours: srgb_mse (squared error weighted by
    the sRGB slope at the photo; unbiased under render noise), or l1 / l2 on sRGB values."""
    clipped: Literal["lower_bound", "ignore", "target"] = "lower_bound"
    """Photo channels an 8/16-bit file stored at its maximum code (saturated, "at least this
    bright"): lower_bound (no error while the render is at or above them, the loss's own
    below), ignore (left out of the loss) or target (compared as exact values)."""
    metallic_prior: float = 0.005
    """Weight of mean(metallic): where photos cannot tell a dark metal from a dark
    dielectric, prefer the dielectric (metallic 0)."""
    tv_albedo: float = 0.03
    """Total-variation weight on the albedo (the mean over its channels; 0 = off): an
    edge-keeping prior against texel speckle in the albedo, which costs most of a fit's relit
    error. 0.03 relit spot +0.38 dB (the protocol's case) and +0.33 dB (trained under small
    studio lamps), evo_bowl -0.09 dB (thin contour lines, its error mostly interreflection);
    benchmarks/README.md, fit_grid.py."""
    moment_floor: float = 1.0
    """Bitmap texels: Adam's second moment is floored at this times its level's mean over
    the texels with gradients (0 = plain Adam). Plain Adam moves every texel by about lr a
    step whatever its evidence, so texels few pixels see random-walk on Monte Carlo noise
    into speckle; floored, texels with weaker gradients than their level's typical one move
    in proportion to them, as under SGD (benchmarks/README.md, fit_grid.py)."""

    def validate(self) -> None:
        super().validate()
        _positive(self, "batch")
        _positive(self, "metallic_prior", "moment_floor", "tv_albedo", zero=True)


@dataclass
class FitConfig:
    """``mitexture fit``: photometric multi-view fit of the maps to calibrated views."""

    seed: int = 0
    """Random seed (view order, Monte Carlo samples)."""
    render: FitRenderConfig = field(default_factory=FitRenderConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    hashgrid: HashGridConfig = field(default_factory=HashGridConfig)
    envmap: EnvmapConfig = field(default_factory=EnvmapConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def validate(self) -> None:
        _validate_sections(self)


# --------------------------------------------------------------------------- transfer (PGSD)
FORWARD_SPP = 32
"""transfer's default ``render.forward_spp`` (Stable Diffusion): at 512 px the image the
prior sees then carries Monte Carlo noise of about 0.13 of the texture contrast, against
0.56 at the 2 spp of the gradient's render (benchmarks/README.md, render_noise.py)."""
DEFAULT_MODEL = "stable-diffusion-v1-5/stable-diffusion-v1-5"
DEFAULT_CONTROLNET = "lllyasviel/control_v11p_sd15_normalbae"
DEPTH_CONTROLNET = "lllyasviel/control_v11f1p_sd15_depth"


@dataclass
class ModelConfig:
    """The diffusion models: a hub id or a local folder in the diffusers layout."""

    backend: Literal["auto", "tiny", "diffusers"] = "auto"
    """Denoiser backend: tiny (a small prior trained on the photos, no pretrained weights),
    diffusers (Stable Diffusion + ControlNet), or auto (diffusers when model.model is set,
    else tiny)."""
    model: str = ""
    """Base latent diffusion model for the diffusers backend: hub id or folder with
    model_index.json ("" = stable-diffusion-v1-5/stable-diffusion-v1-5)."""
    controlnet: str = DEFAULT_CONTROLNET
    """ControlNet fed the rendered geometry (hub id, folder, or none)."""
    condition: Literal["normal", "depth"] = "normal"
    """What the ControlNet sees: normal (camera-space normal map) or depth (inverse depth)."""
    tiny_vae: str = ""
    """Optional TAESD (AutoencoderTiny) used instead of the VAE's encoder ("" = the VAE)."""
    device: str = "cpu"
    """Torch device of the denoisers: cpu or cuda."""
    dtype: Literal["float32", "float16", "bfloat16"] = "float32"
    """Denoiser precision: float32, float16 (GPU) or bfloat16 (GPU, or CPUs with AMX/
    AVX512-BF16, where it is ~4x faster: benchmarks/README.md)."""
    channels_last: bool = False
    """channels_last memory format for the convolutional models (faster on GPU, and with
    bfloat16 on the CPU)."""
    controlnet_scale: float = 1.0
    """Strength of the ControlNet residuals."""

    def validate(self) -> None:
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise MitextureError(f"model.device must be cpu or cuda, not {self.device!r}")
        if self.dtype == "float16" and self.device == "cpu":
            raise MitextureError("model.dtype float16 needs model.device cuda (use bfloat16)")
        _positive(self, "controlnet_scale", zero=True)

    @property
    def resolved_backend(self) -> str:
        """tiny or diffusers (auto resolved)."""
        if self.backend == "auto":
            return "diffusers" if self.model.strip() else "tiny"
        return self.backend

    @property
    def model_id(self) -> str:
        """The diffusers model to load (the default SD 1.5 when none is named)."""
        return self.model.strip() or DEFAULT_MODEL

    @property
    def use_controlnet(self) -> bool:
        """Whether a ControlNet is loaded (the tiny backend has none)."""
        return self.resolved_backend == "diffusers" and self.controlnet.strip().lower() not in (
            "",
            "none",
        )


@dataclass
class TinyConfig:
    """The tiny backend's prior: a pixel-space UNet trained from scratch on the photos."""

    size: int = 32
    """Patch size in pixels the prior models (and distils through)."""
    channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    """UNet block widths (one per resolution level)."""
    layers_per_block: int = 1
    """ResNet layers per UNet block."""
    steps: int = 750
    """Training steps of the prior (the personalisation stage). 750 at lr 4e-3 with a
    warm-up denoise held-out photos as well as 1500 at 1e-3 without (benchmarks/README.md,
    prior_quality.py) in half the time."""
    batch: int = 16
    """Patches per training step."""
    lr: float = 4e-3
    """AdamW peak learning rate (8e-3 varies more from seed to seed; 1.6e-2 diverges)."""
    warmup: int = 50
    """Linear learning-rate warm-up steps (at most a tenth of tiny.steps), then a cosine
    decay to ``lr_final`` x ``lr``."""
    lr_final: float = 0.05
    """The learning rate at the last step, as a fraction of ``lr``."""
    photo_res: int = 112
    """The photos' foreground is scaled so its longest side has this many pixels; renders
    show the object at about this size too."""
    min_fg: float = 0.95
    """Fraction of a training patch that must be foreground."""
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    """Arithmetic of the prior's training: bfloat16 autocast (float32 weights, ~0.8x the
    step) or float32; auto = bfloat16 where the CPU has native bfloat16 (AVX512-BF16, AMX)
    and the prior trains on the CPU, else float32 (emulated bfloat16 is slower)."""

    def validate(self) -> None:
        _positive(self, "size", "layers_per_block", "steps", "batch", "lr", "photo_res")
        _positive(self, "warmup", "lr_final", zero=True)
        if not self.channels or any(c <= 0 for c in self.channels):
            raise MitextureError("tiny.channels must be a non-empty list of positive widths")
        if self.size % (2 ** (len(self.channels) - 1)):
            raise MitextureError("tiny.size must be divisible by 2**(len(tiny.channels) - 1)")
        if not 0.0 < self.min_fg <= 1.0:
            raise MitextureError("tiny.min_fg must be in (0, 1]")
        if self.photo_res < 2 * self.size:
            raise MitextureError("tiny.photo_res must be at least 2 * tiny.size")


@dataclass
class PersonalizeConfig:
    """DreamBooth: full-UNet fine-tune on the photos (diffusers' example defaults)."""

    steps: int = 400
    """Training steps (0 = no personalisation: eps_psi is the base model)."""
    lr: float = 5e-6
    """AdamW learning rate (constant after warm-up)."""
    warmup: int = 0
    """Linear learning-rate warm-up steps."""
    batch: int = 1
    """Photos per step."""
    token: str = "sks"
    """The rare identifier token [V]."""
    class_word: str = "object"
    """The class noun after the token."""
    prompt: str = "a photo of {token} {class_word}"
    """Instance prompt; {token} and {class_word} are filled in."""
    resolution: int = 0
    """Training image size (0 = the model's native size, 512 for SD)."""
    flip: bool = True
    """Random horizontal flips."""
    crop_scale: float = 1.0
    """Random crops of the shorter-edge-resized photo: side = crop_scale * resolution
    resized back to resolution (1 = plain random crops as in DreamBooth)."""
    adam_beta1: float = 0.9
    """AdamW beta1."""
    adam_beta2: float = 0.999
    """AdamW beta2."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    adam_eps: float = 1e-8
    """AdamW epsilon."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip (diffusers' example default)."""
    cache_dir: str = ""
    """Where personalised UNets are cached ("" = $MITEXTURE_CACHE or ~/.cache/mitexture)."""

    def validate(self) -> None:
        _positive(self, "lr", "batch", "crop_scale", "max_grad_norm")
        _positive(self, "steps", "warmup", "resolution", zero=True)
        if not self.token.strip():
            raise MitextureError("personalize.token must not be empty")
        if self.crop_scale > 1:
            raise MitextureError("personalize.crop_scale must be in (0, 1]")


@dataclass
class GuidanceConfig:
    """Personalised geometry-aware score distillation (PGSD = VSD without LoRA)."""

    mode: Literal["vsd", "sds"] = "vsd"
    """vsd: w(t) (eps_psi - eps_phi); sds: w(t) (eps_psi - noise)."""
    phi: Literal["base", "personalized", "copy"] = "base"
    """eps_phi's UNet: base (the original model, the paper's choice), personalized, or copy
    (a copy of eps_psi fine-tuned on the renders at phi_lr: the tiny backend's VSD)."""
    phi_lr: float = 1e-4
    """Learning rate of eps_phi's weights when phi is copy."""
    patches: int = 0
    """0: the whole render goes to the denoiser (resized to its resolution, as SD); N > 0:
    N random crops of the denoiser's size lying on the object (the tiny backend)."""
    camera_encoder: Literal["train", "frozen", "none"] = "train"
    """The camera encoder rho added to eps_phi's time embedding: train (its output layer
    starts at zero, so eps_phi starts as its UNet; lr camera_lr), frozen (randomly
    initialised as torch's linear layers are, as threestudio's camera embedding, and never
    trained: the paper's "w/o rho updated") or none."""
    camera_lr: float = 1e-4
    """Adam learning rate of rho (and of the LoRA when lora is on)."""
    camera_hidden: int = 0
    """Width of rho's hidden layer (0 = the UNet's time-embedding width)."""
    lora: bool = False
    """Ablation: a LoRA in eps_phi's attention, trained on the renders with rho (VSD)."""
    lora_rank: int = 4
    """Rank of that LoRA."""
    phi_updates: int = 1
    """Denoising-loss updates of rho (and LoRA) per step."""
    phi_patches: int = 0
    """How many of the step's latents (the tiny backend: its patches, random crops) rho and
    eps_phi's weights train on; 0 = all of them. eps_phi's training is the largest part of a
    tiny distillation step (a forward, a backward and AdamW over the copy); half the patches
    cost a plush's texture patch quality under a soft sky for a tenth of the step
    (benchmarks/README.md, transfer_lighting.py), so all of them by default."""
    cfg: float = 1.0
    """Classifier-free guidance scale of the personalised score eps_psi (1 = one conditional
    pass; otherwise a conditional and an unconditional pass, eps_u + cfg (eps_c - eps_u))."""
    cfg_phi: float = 1.0
    """Guidance scale of eps_phi in VSD, independent of cfg (1 = one conditional pass, as in
    ProlificDreamer's VSD). Otherwise its unconditional pass sees neither the prompt nor the
    camera (no rho offset)."""
    prompt: str = ""
    """Prompt for distillation ("" = the personalisation prompt)."""
    negative_prompt: str = ""
    """Prompt of the unconditional pass when cfg != 1."""
    view_prompts: bool = True
    """Append ", front view" / ", side view" / ", back view" / ", overhead view"."""
    t_min: float = 0.02
    """Lowest diffusion time (fraction of the schedule)."""
    t_max: float = 0.98
    """Highest diffusion time at the start (t ~ U[t_min, t_max], threestudio's range; the
    paper gives none)."""
    t_max_final: float = 0.0
    """Highest diffusion time at the last distillation step (0 = no annealing), reached
    linearly from t_max over optim.steps. Annealing t_max is the usual companion of VSD
    (ProlificDreamer lowers it from 0.98 to 0.5 after its first stage); the paper does not
    say, so it is off. rho is always trained over [t_min, t_max]."""
    weighting: Literal["1-alpha_bar", "sqrt-alpha_bar-1-alpha_bar", "uniform"] = "1-alpha_bar"
    """w(t): 1-alpha_bar (DreamFusion's and threestudio's choice; the paper gives no w(t)),
    sqrt-alpha_bar-1-alpha_bar or uniform."""
    grad_clip: float = 0.0
    """Clip the latent gradient's magnitude element-wise (0 = off)."""
    encode_res: int = 0
    """Resolution the render is resized to before the VAE (0 = the model's native size)."""

    def validate(self) -> None:
        _positive(self, "camera_lr", "lora_rank", "phi_updates", "cfg", "cfg_phi")
        _positive(self, "phi_lr")
        _positive(self, "patches", "grad_clip", "encode_res", "camera_hidden", zero=True)
        _positive(self, "phi_patches", zero=True)
        if not 0.0 < self.t_min < self.t_max <= 1.0:
            raise MitextureError("guidance.t_min/t_max must satisfy 0 < t_min < t_max <= 1")
        if self.t_max_final and not self.t_min < self.t_max_final <= 1.0:
            raise MitextureError("guidance.t_max_final must be in (t_min, 1] (or 0 = off)")


@dataclass
class CameraSamplingConfig:
    """Random training cameras around the mesh (distances in bounding-sphere radii)."""

    elevation_deg: list[float] = field(default_factory=lambda: [-10.0, 45.0])
    """Elevation range (degrees above the horizon)."""
    azimuth_deg: list[float] = field(default_factory=lambda: [-180.0, 180.0])
    """Azimuth range (0 = the front, +Z)."""
    distance: list[float] = field(default_factory=lambda: [2.8, 3.8])
    """Camera distance range in bounding-sphere radii (3.2 frames the sphere at 40 deg)."""
    fov_deg: list[float] = field(default_factory=lambda: [35.0, 45.0])
    """Horizontal field-of-view range."""

    def validate(self) -> None:
        for name in ("elevation_deg", "azimuth_deg", "distance", "fov_deg"):
            v = getattr(self, name)
            if len(v) != 2 or v[0] > v[1]:
                raise MitextureError(f"cameras.{name} must be [min, max], got {v}")
        if not (-90 <= self.elevation_deg[0] and self.elevation_deg[1] <= 90):
            raise MitextureError("cameras.elevation_deg must lie in [-90, 90]")
        if self.distance[0] <= 1.0:
            raise MitextureError("cameras.distance must be > 1 radius (outside the mesh)")
        if not (1.0 <= self.fov_deg[0] and self.fov_deg[1] < 170):
            raise MitextureError("cameras.fov_deg must lie in [1, 170)")


@dataclass
class TransferOptimConfig(OptimBase):
    """transfer: Adam on the texture during distillation."""

    steps: int = 2000
    """Distillation steps."""
    lr: float = 0.01
    """Texture learning rate (bitmaps: of the coarsest pyramid level; the hash-grid field
    uses its own rates, hashgrid.lr_*)."""
    ema: float = 0.0
    """Moving average of the texture parameters that becomes the result (0 = last iterate)."""
    tv_roughness: float = 0.0
    """Total-variation smoothness weight on roughness."""
    tv_metallic: float = 0.0
    """Total-variation smoothness weight on metallic."""
    checkpoint_every: int = 50
    """Steps between checkpoints (resume points)."""
    colour_anchor: float = 0.0
    """Weight of a loss tying each render's mean foreground colour (sRGB) to the photos'
    (0 = off). A small prior's colour calibration is biased, and distillation follows the
    bias into a global cast; the photos give the mean exactly."""

    def validate(self) -> None:
        super().validate()
        _positive(self, "colour_anchor", zero=True)


@dataclass
class TransferConfig:
    """``mitexture transfer``: DreamBooth on the photos, then PGSD into the mesh's texture."""

    seed: int = 0
    """Random seed (cameras, diffusion times, noise, Monte Carlo samples)."""
    render: TransferRenderConfig = field(
        default_factory=lambda: TransferRenderConfig(res=512, spp=2, forward_spp=FORWARD_SPP)
    )
    texture: TextureConfig = field(default_factory=TextureConfig)
    hashgrid: HashGridConfig = field(default_factory=HashGridConfig)
    envmap: EnvmapConfig = field(default_factory=EnvmapConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    tiny: TinyConfig = field(default_factory=TinyConfig)
    personalize: PersonalizeConfig = field(default_factory=PersonalizeConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    cameras: CameraSamplingConfig = field(default_factory=CameraSamplingConfig)
    optim: TransferOptimConfig = field(default_factory=TransferOptimConfig)

    def validate(self) -> None:
        _validate_sections(self)
        if self.guidance.lora and self.guidance.mode != "vsd":
            raise MitextureError("guidance.lora needs guidance.mode vsd")
        if self.guidance.patches > 0 and self.model.use_controlnet:
            raise MitextureError(
                "guidance.patches crops the render, which a ControlNet cannot follow: "
                "set model.controlnet=none"
            )

    def check_backend(self) -> None:
        """Refuse settings that the resolved backend cannot compute as they say (one line).

        The tiny backend has one model, its prior trained on the photos: no original model
        for eps_phi beside it (``phi`` base or personalized would make eps_phi eps_psi
        itself, and the PGSD gradient zero up to rho), no ControlNet, no prompt (classifier-
        free guidance changes nothing) and no attention layers for a LoRA. A preset that
        asks for any of these is a diffusers experiment: it needs ``--model``.
        """
        if self.model.resolved_backend != "tiny":
            return
        g = self.guidance
        why = None
        if g.mode == "vsd" and g.phi != "copy":
            why = (
                f"guidance.phi {g.phi} needs the original model beside the personalised one; "
                "the tiny backend has only its prior (use guidance.phi=copy)"
            )
        elif g.lora:
            why = "guidance.lora needs attention layers, which the tiny prior has none of"
        elif g.cfg != 1.0 or g.cfg_phi != 1.0:
            why = "classifier-free guidance needs a prompt, which the tiny prior does not take"
        elif self.model.condition != "normal":
            why = f"model.condition {self.model.condition} feeds a ControlNet; the tiny backend has none"
        if why:
            raise MitextureError(
                f"{why}: this is a Stable Diffusion experiment, run it with --model ID|DIR "
                "(or model.backend=diffusers)"
            )

    def summary(self) -> dict[str, str]:
        """What a run computes, in the paper's terms: backend, eps_phi, rho, the guidance
        scales of eps_psi and eps_phi, the geometry condition and the texture (for
        ``sweep --dry-run``, so a grid can be read before it runs)."""
        m, g = self.model, self.guidance
        vsd = g.mode == "vsd"
        if vsd:
            phi = {"base": "base", "personalized": "personalized", "copy": "copy (trained)"}
            eps_phi = phi[g.phi] + (" + LoRA" if g.lora else "")
        else:
            eps_phi = "noise (SDS)"
        return {
            "backend": m.resolved_backend,
            "eps_phi": eps_phi,
            "rho": g.camera_encoder if vsd else "-",
            "cfg_psi": f"{g.cfg:g}",
            "cfg_phi": f"{g.cfg_phi:g}" if vsd else "-",
            "condition": f"{m.condition} ControlNet" if m.use_controlnet else "none",
            "texture": self.texture.kind,
        }


def _validate_sections(cfg) -> None:
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            v.validate()


def _positive(obj, *names: str, zero: bool = False) -> None:
    """Each named field > 0 (``zero``: >= 0), else a one-line error naming its key."""
    section = next((_SECTION[c] for c in type(obj).__mro__ if c in _SECTION), "")
    for n in names:
        if getattr(obj, n) < 0 or (getattr(obj, n) == 0 and not zero):
            raise MitextureError(
                f"{section}.{n} must be {'>=' if zero else '>'} 0, got {getattr(obj, n)}"
            )


_SECTION = {  # each section's class (and its dataclass bases) -> its key in the configs
    base: name
    for root in (FitConfig, TransferConfig)
    for name, tp in typing.get_type_hints(root).items()
    if dataclasses.is_dataclass(tp)
    for base in tp.__mro__
    if dataclasses.is_dataclass(base)
}


# --------------------------------------------------------------------------- (de)serialisation
def to_dict(cfg: Any) -> dict:
    """Plain nested dict of a config (for YAML)."""
    return dataclasses.asdict(cfg)


def key_type(cls: type, key: str, *, what: str = "config key") -> Any:
    """The declared type of the dotted ``key`` of ``cls`` (an unknown key is an error)."""
    tp = cls
    for part in key.split("."):
        hints = typing.get_type_hints(tp) if dataclasses.is_dataclass(tp) else {}
        if part not in hints:
            raise unknown_key(key, cls, what)
        tp = hints[part]
    return tp


def unknown_key(key: str, cls: type, what: str = "config key", prefix: str = "") -> MitextureError:
    """One line naming the unknown ``key`` (in the section ``cls`` at ``prefix``), with the
    closest known key and where the others are."""
    import difflib

    close = difflib.get_close_matches(key, [prefix + k for k, _, _ in field_docs(cls)], n=1)
    hint = f"did you mean {close[0]}? " if close else ""
    beside = ", ".join(prefix + f.name for f in dataclasses.fields(cls))
    where = "--help-config lists every key" if what == "config key" else f"known: {beside}"
    return MitextureError(f"unknown {what} {key!r} ({hint}{where})")


def from_dict(cls: type[T], data: dict | None, prefix: str = "", *, what: str = "config key") -> T:
    """Build ``cls`` from a nested dict (None: its defaults); unknown keys and wrong types are
    one-line errors naming the dotted key (``what`` says what kind of key)."""
    if not isinstance(data or {}, dict):
        raise MitextureError(f"{what} {prefix[:-1] or '<root>'!r} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    for k in data or {}:
        if k not in hints:
            raise unknown_key(prefix + str(k), cls, what, prefix)
    return cls(**{k: coerce(v, hints[k], prefix + k, what=what) for k, v in (data or {}).items()})


_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
_BOOLS = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}


def _describe(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(map(str, args))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(map(_describe, args))
    if origin in (list, tuple):  # a list of integers, numbers, strings
        return f"a list of {_NAMES[args[0]].split()[-1]}s" if args[0] in _NAMES else "a list"
    if origin is dict:
        return "a mapping"
    return _NAMES.get(tp, "null" if tp is type(None) else str(tp))


def coerce(value: Any, tp: Any, key: str, *, what: str = "config key", text: bool = False) -> Any:
    """``value`` as the declared type ``tp`` of ``key``: the one conversion of YAML presets,
    ``--set``, flags, saved runs and sweep grids (Literal choices, unions, lists and tuples,
    mappings, bool, int, float, str). ``text``: ``value`` is typed text (``--set k=v``), read
    as YAML unless the field is a string, which takes the text as it is."""
    if text and tp is not str:
        value = _read_text(value)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):  # a section
        return from_dict(tp, value, key + ".", what=what)
    if origin is Literal:
        if value in args:
            return value
    elif origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            try:
                return coerce(value, a, key, what=what)
            except MitextureError:
                pass
    elif origin in (list, tuple):
        if isinstance(value, (list, tuple)):
            items = [coerce(v, args[0], key, what=what) for v in value]
            return tuple(items) if origin is tuple else items
    elif origin is dict:
        if isinstance(value, dict):
            return {k: coerce(v, args[1], key, what=what) for k, v in value.items()}
    elif tp is bool:
        if isinstance(value, bool) or (isinstance(value, str) and value.lower() in _BOOLS):
            return value if isinstance(value, bool) else _BOOLS[value.lower()]
    elif tp is int:
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, str):  # YAML 1.1 reads '1e-2' (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is not type(None):
        return value  # Any
    raise MitextureError(f"{what} {key!r} must be {_describe(tp)}, got {value!r}")


def _read_text(raw: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        return raw


def apply_override(data: dict, text: str, cls: type) -> None:
    """Apply ``a.b=c`` to the nested dict ``data`` of ``cls``: the key must exist, and ``c``
    is read as its field's type."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise MitextureError(f"--set expects key=value, got {text!r}")
    tp = key_type(cls, key)
    *sections, leaf = key.split(".")
    node = data
    for part in sections:
        node = node.setdefault(part, {})
    node[leaf] = coerce(raw, tp, key, text=True)


def read_yaml(path: str | Path, what: str = "config file") -> dict:
    """The mapping a YAML file holds (empty: {}); a missing or broken file is one line."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise MitextureError(f"{what} not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise MitextureError(f"{what} {p} is not valid YAML ({one_line(exc)})") from None
    if not isinstance(data, dict):
        raise MitextureError(f"{what} {p} must hold a mapping")
    return data


def load_config(
    cls: type[T],
    yaml_path: str | Path | list | tuple | None = None,
    overrides: list[str] | None = None,
    base: dict | None = None,
    *,
    validate: bool = True,
) -> T:
    """Defaults <- ``base`` dict <- YAML file(s) <- ``key=value`` overrides, then validated
    (unless ``validate`` is False: types and choices are still checked)."""
    data = to_dict(cls())
    _merge(data, base or {})
    # several presets apply in order, later ones winning (a sweep's base preset, then its
    # ablation preset)
    paths = yaml_path if isinstance(yaml_path, (list, tuple)) else [yaml_path]
    for p in filter(None, paths):
        loaded = read_yaml(p)
        from_dict(cls, loaded)  # reject unknown keys with their full names
        _merge(data, loaded)
    for text in overrides or []:
        apply_override(data, text, cls)
    cfg = from_dict(cls, data)
    if validate:
        cfg.validate()
    return cfg


TINY_TRANSFER_DEFAULTS = {
    # 16 spp: with fewer the prior reads Monte Carlo noise as texture, and the cheapest way
    # to remove it is to saturate the albedo to white (measured: 2 spp -> ratios ~3.0,
    # 16 spp -> ~0.5 on bear_plushie -> teddy)
    "render": {"res": 128, "spp": 16, "forward_spp": 0, "views_res": 512},
    # colour on the pyramid's 64^2 level and coarser, luminance detail on every level: finer
    # colour levels collect the guidance's noise as rainbow grain (chroma detail 5.4-5.5x
    # the photos' on colorful_sneaker and berry_bowl -> animal; chroma_skip 2: 2.1 / 1.8,
    # 3: 1.2 / 0.9, with the colour ratio better too; table in benchmarks/README.md)
    "texture": {"res": 512, "levels": 5, "init_from_photos": True, "chroma_skip": 3},
    "guidance": {
        "phi": "copy",
        "patches": 8,
        "view_prompts": False,
        "camera_encoder": "train",
        "camera_lr": 1e-3,
        "phi_lr": 1e-4,
    },
    # the small prior's colour calibration is biased (too dark on bear_plushie, too yellow on
    # colorful_sneaker): tie each render's mean colour to the photos' (0.1 / 0.3 / 1.0
    # measured on both: 0.3 best, benchmarks/README.md). lr 0.02: at 0.01 the 400 steps
    # end before the fine levels reach the detail the prior asks for (relit under a soft
    # sky, luminance detail 0.53-0.68 of the photos'; 0.65-0.93 at 0.02, colour better on 9
    # of 10 cells, patch on 8; transfer_lighting.py in benchmarks/README.md)
    "optim": {"steps": 400, "lr": 0.02, "lr_final": 0.002, "ema": 0.9, "colour_anchor": 0.3},
}
"""What ``transfer`` changes from TransferConfig's (Stable Diffusion) defaults when the
backend is tiny; any of it can still be set by a preset or --set."""


def load_transfer_config(
    yaml_path: str | Path | list | tuple | None = None, overrides: list[str] | None = None
) -> TransferConfig:
    """TransferConfig from a preset (or several, applied in order) and overrides, on top of
    the defaults of the backend they select (:data:`TINY_TRANSFER_DEFAULTS` under the tiny
    backend), checked against that backend (:meth:`TransferConfig.check_backend`)."""
    first = load_config(TransferConfig, yaml_path, overrides, validate=False)
    tiny = first.model.resolved_backend == "tiny"
    cfg = load_config(
        TransferConfig, yaml_path, overrides, TINY_TRANSFER_DEFAULTS if tiny else None
    )
    cfg.check_backend()
    return cfg


def load_saved_config(cls: type[T], path: str | Path) -> T:
    """A run's own saved configuration (``checkpoints/config.yaml``), in today's terms, so
    that a run saved by an earlier version resumes as it started: ``guidance.cfg_phi`` 0
    meant "the same as guidance.cfg" before it became eps_phi's own scale, and a transfer
    saved before ``render.forward_spp`` existed showed the denoisers its spp render, and
    one saved before ``render.exposure`` showed them the renders unexposed (1), and
    ``texture.grey_detail`` was ``additive`` before it became ``srgb`` (a run saved before
    the key existed had that form)."""
    data = read_yaml(path)
    guidance, render = data.get("guidance"), data.get("render")
    texture = data.get("texture")
    if isinstance(texture, dict) and "grey_detail" not in texture:
        texture["grey_detail"] = "additive"
    if isinstance(guidance, dict) and guidance.get("cfg_phi") == 0:
        guidance["cfg_phi"] = guidance.get("cfg", 1.0)
    if cls is TransferConfig and isinstance(render, dict) and "forward_spp" not in render:
        render["forward_spp"] = 0
    if cls is TransferConfig and isinstance(render, dict) and "exposure" not in render:
        render["exposure"] = 1.0  # the renders were not exposed before render.exposure
    from_dict(cls, data)  # unknown keys with their full names
    return load_config(cls, base=data)


def _merge(dst: dict, src: dict) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = v


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the fully resolved config as YAML."""
    import yaml

    from .files import write_text

    write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))


def field_docs(cfg: Any, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(dotted key, value, docstring) for every leaf field of the config ``cfg`` (a class:
    its defaults), the docstrings read from the attribute docstrings."""
    cfg = cfg() if isinstance(cfg, type) else cfg
    docs = _attribute_docstrings(type(cfg))
    out = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out += field_docs(v, prefix + f.name + ".")
        else:
            out.append((prefix + f.name, v, docs.get(f.name, "")))
    return out


def _attribute_docstrings(cls: type) -> dict[str, str]:
    """Attribute docstrings of ``cls`` and its dataclass bases (a subclass's own win)."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__):
        if base is not cls and dataclasses.is_dataclass(base):
            docs.update(_attribute_docstrings(base))
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return docs
    body = tree.body[0].body
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs
