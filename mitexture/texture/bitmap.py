"""Bitmap texture parameters: albedo (3), roughness (1), metallic (1) as torch tensors.

The maps are the sum of ``levels`` bitmaps at res, res/2, res/4, ..., each coarser level
upsampled bilinearly into the next (a Laplacian-pyramid parameterisation). With one level
this is a plain bitmap; with more, coarse levels are shared by many texels, so texels that
few pixels observe still converge and Monte Carlo gradient noise is averaged over
neighbourhoods. ``detail_skip`` leaves the finest levels out: the pyramid then starts at
res / 2**detail_skip and the maps are its upsampling to res, one bilinear doubling per
left-out level (as if those levels were there, at zero). Texels finer than what any pixel
resolves are otherwise a null space of the photometric loss (only their average over a
pixel's footprint is observed), in which Adam's per-texel normalisation turns Monte Carlo
noise into a random walk: texel speckle. ``chroma_skip`` gives the finest levels one grey
channel for albedo instead of three: below res / 2**chroma_skip albedo detail is a
luminance offset added alike to R, G and B (``grey_detail: additive``, the default: both
opponent chroma differences R - G, (R + G) / 2 - B stay where the coarser levels put them,
but a dark offset on a brown takes blue to 0 first and leaves a saturated red speck, and the
offsets move at one rate on dark and bright colours alike) or a brightness factor on the
colour c of the coarser levels (``relative``: albedo = c * (1 + d), so a texel keeps its hue
and saturation however dark or bright its detail makes it, and a dark colour's detail moves
in proportion to its brightness), or an offset to the colour's sRGB encoding (``srgb``:
albedo = decode(encode(c) + d), the same offset on the encoded R, G and B, so the opponent
chroma of the encoded map, what a photo's colour differences are measured in, is the coarse
levels' everywhere: the offset stops where the lowest channel reaches 0 or the highest 1,
so no channel clips alone; a dark channel has the encoded headroom to 0 a bright one has,
not its linear value).
Either way per-texel colour grain cannot form while luminance detail can. Values are kept
in range by
a straight-through clamp: the forward pass clamps, the backward pass lets gradients through,
so a texel pushed past a bound can still come back.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..assets.images import REC709_LUMINANCE, linear_to_srgb_torch, srgb_to_linear_torch
from ..material import MAPS, PACKED_CHANNELS, SLICES
from ..tensors import to_numpy
from .protocol import TorchTexture

ALBEDO_SPACES = ("linear", "srgb")
"""What a bitmap pyramid's albedo levels sum to: the linear map or its sRGB encoding."""

GREY_DETAIL = ("relative", "additive", "srgb")
"""How ``chroma_skip``'s grey levels act on the colour: a brightness factor, an offset, or an
offset to the colour's sRGB encoding."""


class _ClampST(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, lo, hi):
        return torch.clamp(x, lo, hi)  # one pass over the maps, not two

    @staticmethod
    def backward(ctx, g):
        return g, None, None


class PackedTexture(torch.nn.Module, TorchTexture):
    """Base of the torch texture parameterisations (:class:`~mitexture.texture.protocol.
    Texture`): a subclass's ``packed()`` gives the (5, H, W) maps in range (albedo,
    roughness, metallic channels as in ``SLICES``)."""

    def maps(self) -> dict[str, torch.Tensor]:
        """{'albedo': (H, W, 3), 'roughness': (H, W, 1), 'metallic': (H, W, 1)} (HWC)."""
        # split, not slice: the backward of three slices allocates and zero-fills three
        # full-size gradient tensors (30 ms at 1024^2, 140 ms at 2048^2 per step); split's
        # backward is one concatenation
        parts = torch.split(self.packed(), [SLICES[k].stop - SLICES[k].start for k in MAPS])
        return {k: t.permute(1, 2, 0).contiguous() for k, t in zip(MAPS, parts, strict=True)}

    def maps_numpy(self) -> dict[str, np.ndarray]:
        """The current maps as float32 numpy arrays (HWC)."""
        with torch.no_grad():
            return {k: to_numpy(v) for k, v in self.maps().items()}

    @torch.no_grad()
    def bake(self, res: int | None = None) -> dict[str, np.ndarray]:
        """The maps as float32 numpy arrays, resampled to ``res`` (area down, bilinear up)."""
        return resample_packed(self.packed(), res)


class BitmapLayout:
    """What both bitmap pyramids are built from, :class:`BitmapTexture` (torch) and
    :class:`~mitexture.texture.drjit_bitmap.DrJitBitmapTexture` (Dr.Jit), so that the two
    stay one parameterisation, texel for texel: the levels and their sizes, the skips, the
    initial values (held by the coarsest level), the maps' ranges and what ``fit``'s
    metrics record. A mixin: :meth:`set_layout` in the texture's constructor."""

    def set_layout(
        self,
        res: int = 1024,
        levels: int = 1,
        *,
        init_albedo: float = 0.5,
        init_roughness: float = 0.5,
        init_metallic: float = 0.0,
        roughness_range: tuple[float, float] = (0.05, 1.0),
        material_skip: int = 0,
        detail_skip: int = 0,
        chroma_skip: int = 0,
        grey_detail: str = "srgb",
        metallic_margin: float = 0.0,
        albedo_space: str = "linear",
    ) -> None:
        """``levels`` bitmaps at res / 2**detail_skip, then halving (the finest, level 0,
        first): the finest ``material_skip`` levels carry albedo only (roughness and
        metallic vary at res / 2**(detail_skip + material_skip) at most, a prior against
        fitting Monte Carlo noise into them), the finest ``chroma_skip`` levels albedo's
        luminance only (one grey channel). ``metallic_margin``: the metallic parameters
        start this far below ``init_metallic`` (the map, clamped, at
        max(0, init_metallic - margin)), so metallic appears only where the gradients keep
        asking for it, not where their noise random-walks it up. ``albedo_space``: what the
        levels sum to for albedo, the linear map or its sRGB encoding (``srgb``: the Dr.Jit
        pyramid only)."""
        self.res = int(res)
        self.n_levels = max(1, int(levels))
        self.detail_skip = max(0, int(detail_skip))
        self.material_skip = min(max(0, int(material_skip)), self.n_levels - 1)
        self.chroma_skip = min(max(0, int(chroma_skip)), self.n_levels - 1)
        if grey_detail not in GREY_DETAIL:
            raise ValueError(f"grey_detail must be one of {GREY_DETAIL}, got {grey_detail!r}")
        self.grey_detail = grey_detail
        if albedo_space not in ALBEDO_SPACES:
            raise ValueError(f"albedo_space must be one of {ALBEDO_SPACES}, got {albedo_space!r}")
        self.albedo_space = albedo_space
        self.sizes = [max(1, self.res >> (lvl + self.detail_skip)) for lvl in range(self.n_levels)]
        self.initial = {
            "albedo": init_albedo,
            "roughness": init_roughness,
            "metallic": init_metallic - max(0.0, float(metallic_margin)),
        }
        self.bounds = {
            "albedo": (0.0, 1.0),
            "roughness": (float(roughness_range[0]), float(roughness_range[1])),
            "metallic": (0.0, 1.0),
        }

    def packed_values(self, values: dict) -> torch.Tensor:
        """Per-map scalars (``initial``, a bound) as the (5, 1, 1) channels of the packed maps."""
        return torch.tensor(
            [float(values[k]) for k in MAPS for _ in range(SLICES[k].stop - SLICES[k].start)]
        )[:, None, None]

    def packed_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The maps' ranges as (5, 1, 1) lower and upper bounds (``state_dict``'s lo, hi)."""
        return tuple(self.packed_values({k: b[i] for k, b in self.bounds.items()}) for i in (0, 1))

    def metrics(self) -> dict:
        """``detail_skip``: the finest levels left out (the finest is res / 2**skip)."""
        return {"detail_skip": int(self.detail_skip)}


class BitmapTexture(BitmapLayout, PackedTexture):
    """Albedo/roughness/metallic maps as a multi-resolution sum of bitmaps."""

    def __init__(self, res: int = 1024, levels: int = 1, *, device: str = "cpu", **layout):
        """``layout``: :meth:`BitmapLayout.set_layout`'s keywords (initial values, the
        roughness range, the skips)."""
        super().__init__()
        self.set_layout(res, levels, **layout)
        if self.albedo_space != "linear":
            raise ValueError("the torch bitmap holds linear albedo only (albedo_space)")
        init = self.packed_values(self.initial)
        pyr = []
        for lvl, r in enumerate(self.sizes):
            t = torch.zeros(self.level_channels(lvl), r, r)
            if lvl == self.n_levels - 1:  # the coarsest level holds the initial values
                t += init
            pyr.append(torch.nn.Parameter(t.to(device)))
        self.pyramid = torch.nn.ParameterList(pyr)
        lo, hi = self.packed_bounds()
        self.register_buffer("lo", lo.to(device))
        self.register_buffer("hi", hi.to(device))

    def level_channels(self, lvl: int) -> int:
        """Channels of level ``lvl``: albedo (3, or 1 grey below ``chroma_skip``), then
        roughness and metallic from level ``material_skip`` on."""
        return (1 if lvl < self.chroma_skip else 3) + (2 if lvl >= self.material_skip else 0)

    def _as_five(self, lvl: int, level: torch.Tensor) -> torch.Tensor:
        """Level ``lvl`` as 5 channels: a grey channel repeated into R, G and B, absent
        materials zero."""
        if lvl >= self.chroma_skip and lvl >= self.material_skip:
            return level
        n = 1 if lvl < self.chroma_skip else 3
        albedo = level[:1].expand(3, -1, -1) if n == 1 else level[:3]
        if lvl >= self.material_skip:
            mats = level[n : n + 2]
        else:
            mats = level.new_zeros((2, *level.shape[-2:]))
        return torch.cat([albedo, mats])

    def packed(self) -> torch.Tensor:
        """(5, res, res) maps, clamped to their ranges.

        Levels are summed coarse to fine, upsampling by 2 at each level (a cascade costs
        about 4/3 of one full-resolution upsample, against one per level done directly).
        Each map is clamped at the finest level that holds it (roughness and metallic at
        level ``material_skip``, albedo at level 0) and only upsampled from there, so the
        maps are the bilinear upsampling of maps at the resolution they vary at: what
        ``fit``'s renderer is given (``DrJitBitmapTexture.maps``).
        """
        relative = self.grey_detail == "relative" and self.chroma_skip > 0
        encoded = self.grey_detail == "srgb" and self.chroma_skip > 0
        total = self.pyramid[-1]
        for lvl in range(self.n_levels - 2, -1, -1):
            if lvl == self.material_skip - 1:
                # roughness and metallic are complete: clamp them where they vary
                mats = _ClampST.apply(total[3:5], self.lo[3:5], self.hi[3:5])
                total = torch.cat([total[:3], mats, total[5:]])
            if (relative or encoded) and lvl == self.chroma_skip - 1:
                # the colour is complete: clamped where it varies (srgb: and encoded), then a
                # 6th channel sums the grey levels (a brightness factor, or an offset to the
                # encoded R, G and B alike), applied once at the finest level
                colour = _ClampST.apply(total[:3], self.lo[:3], self.hi[:3])
                colour = linear_to_srgb_torch(colour) if encoded else colour
                total = torch.cat([colour, total[3:5], torch.zeros_like(total[:1])])
            if (relative or encoded) and lvl < self.chroma_skip:  # grey: the 6th channel
                level = self.pyramid[lvl]
                grey, mats = level[:1], level[1:3]
                if lvl < self.material_skip:
                    mats = level.new_zeros((2, *level.shape[-2:]))
                level = torch.cat([level.new_zeros((3, *level.shape[-2:])), mats, grey])
            else:
                level = self._as_five(lvl, self.pyramid[lvl])
            total = (
                F.interpolate(
                    total[None], size=tuple(level.shape[-2:]), mode="bilinear", align_corners=False
                )[0]
                + level
            )
        if relative:  # the grey levels' sum is a brightness factor on the colour
            total = torch.cat([total[:3] * (1.0 + total[5:6]), total[3:5]])
        if encoded:
            # the offset is limited to what takes the colour's lowest channel to 0 or its
            # highest to 1, so no channel clips alone: clipped one by one, a dark offset on
            # a red-brown took blue to 0 first (30 % of a plush's texels), a saturated
            # speck whose encoded chroma is not the colour's (the relit chroma grain)
            colour = total[:3]
            offset = _ClampST.apply(
                total[5:6], -colour.amin(0, keepdim=True), 1.0 - colour.amax(0, keepdim=True)
            )
            total = torch.cat([colour + offset, total[3:5]])
        total = _ClampST.apply(total, self.lo, self.hi)
        if encoded:  # albedo in [0, 1] encoded: decoded where it varies
            total = torch.cat([srgb_to_linear_torch(total[:3]), total[3:5]])
        # the left-out detail levels: one doubling each (as if they were there, at zero);
        # bilinear weights are convex, so the maps stay in range
        for i in range(self.detail_skip, 0, -1):
            r = self.res >> (i - 1)
            total = F.interpolate(total[None], size=(r, r), mode="bilinear", align_corners=False)[0]
        return total

    # -- what the loops ask (texture.protocol) ------------------------------------------------
    def param_groups(self, optim, hashgrid=None) -> list[dict]:
        """One Adam group, or with ``optim.level_lr`` one per level at :func:`level_rates`."""
        if optim.level_lr == 1.0:
            return super().param_groups(optim)
        rates = level_rates(self.n_levels, optim)
        return [
            {"params": [p], "lr": r, "base_lr": r} for p, r in zip(self.pyramid, rates, strict=True)
        ]

    @torch.no_grad()
    def init_albedo(self, rgb_linear) -> None:
        """Start the albedo at one linear colour (the coarsest level holds it)."""
        level = self.pyramid[-1]
        level[:3] = torch.as_tensor(np.asarray(rgb_linear, np.float32), device=level.device)[
            :, None, None
        ]

    @torch.no_grad()
    def set_maps(self, maps: dict[str, np.ndarray]) -> None:
        """Make the texture equal to ``maps`` (finest level holds the detail, the rest zero;
        with ``detail_skip`` the maps are area-averaged to the finest level's resolution).
        With ``chroma_skip`` only as near as the pyramid can: the colour area-averaged to
        level ``chroma_skip``, the finest level the luminance its upsampling misses."""
        r0 = self.res >> self.detail_skip
        full = torch.zeros(PACKED_CHANNELS, r0, r0)
        for k in MAPS:
            arr = np.asarray(maps[k], np.float32)
            arr = arr[..., None] if arr.ndim == 2 else arr
            m = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)
            if tuple(m.shape[1:]) != (r0, r0):
                m = F.interpolate(m[None], size=(r0, r0), mode="area")[0]
            full[SLICES[k]] = m
        for level in self.pyramid:
            level.zero_()

        def area(x, lvl):
            size = tuple(self.pyramid[lvl].shape[-2:])
            return (
                x if tuple(x.shape[-2:]) == size else F.interpolate(x[None], size, mode="area")[0]
            )

        dev = self.pyramid[0].device
        cs = self.chroma_skip
        coarse = area(full[:3], cs)  # colour goes to the finest level that holds it
        self.pyramid[cs][:3].copy_(coarse.to(dev))
        if cs > 0:
            # the grey finer levels: the luminance the coarse colour's upsampling misses
            # (srgb: the colour is encoded where it varies and upsampled encoded, as packed())
            encoded = self.grey_detail == "srgb"
            up = linear_to_srgb_torch(coarse) if encoded else coarse
            for lvl in range(cs - 1, -1, -1):
                size = tuple(self.pyramid[lvl].shape[-2:])
                up = F.interpolate(up[None], size, mode="bilinear", align_corners=False)[0]
            w = torch.tensor(REC709_LUMINANCE)[:, None, None]
            if encoded:  # the encoded luminance up misses
                miss = ((linear_to_srgb_torch(full[:3]) - up) * w).sum(0, keepdim=True)
            else:
                miss = ((full[:3] - up) * w).sum(0, keepdim=True)  # the luminance up misses
            if self.grey_detail == "relative":  # as a factor on up's luminance
                miss = miss / (up * w).sum(0, keepdim=True).clamp_min(1e-4)
            self.pyramid[0][:1].copy_(miss.to(dev))
        # roughness/metallic go to the finest level that holds them (its last 2 channels)
        self.pyramid[self.material_skip][-2:].copy_(area(full[3:], self.material_skip).to(dev))


def level_rates(n: int, optim) -> list[float]:
    """Adam's base rate of each of a bitmap pyramid's ``n`` levels, finest first: the
    coarsest gets ``optim.lr``, each finer one ``optim.level_lr`` times the next coarser's."""
    return [optim.lr * optim.level_lr ** (n - 1 - lvl) for lvl in range(n)]


def resample_packed(packed: torch.Tensor, res: int | None = None) -> dict[str, np.ndarray]:
    """(5, H, W) maps -> {name: (res, res, C) float32 numpy}, area-averaged when shrinking,
    bilinear when enlarging, as they are (``res`` None or H)."""
    with torch.no_grad():
        if res and int(res) != packed.shape[-1]:
            mode = "area" if res < packed.shape[-1] else "bilinear"
            kw = {} if mode == "area" else {"align_corners": False}
            packed = F.interpolate(packed[None], size=(res, res), mode=mode, **kw)[0]
        p = to_numpy(packed.permute(1, 2, 0))
    return {k: np.ascontiguousarray(p[..., SLICES[k]]) for k in MAPS}


def total_variation(x: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference between neighbouring texels of an (H, W, C) map."""
    return (x[1:] - x[:-1]).abs().mean() + (x[:, 1:] - x[:, :-1]).abs().mean()
