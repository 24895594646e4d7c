"""The bitmap pyramid of :class:`~mitexture.texture.bitmap.BitmapTexture`, held in Dr.Jit.

``fit``'s step is in Dr.Jit, so with this texture its loss, texture and optimiser stay on
Dr.Jit's side of the bridge: the pyramid's upsampling, the clamp and Adam become Dr.Jit
kernels next to Mitsuba's own, with no torch pass and no copy between the two (the torch
texture's extra passes cost 1.3x to 4x a bare Mitsuba step; benchmarks/render.py).

The parameterisation is the same as ``BitmapTexture``'s, texel for texel: the same layout
(:class:`~mitexture.texture.bitmap.BitmapLayout`: levels, ``material_skip`` and
``detail_skip``, initial values, ranges), the same bilinear upsampling and straight-through
clamp, and the same ``state_dict`` layout (``pyramid.<level>`` as (C, h, w) torch tensors),
so a checkpoint of either loads into the other. One option is this pyramid's alone:
``albedo_space="srgb"``, albedo levels that sum to the map's sRGB encoding (decoded at the
native level, before the renderer's lookups), so that Adam's steps, a fixed size per texel
whatever its gradient's scale, are even in sRGB rather than in linear albedo. Call after
``mitexture.render.init()``.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..material import CHANNELS, MAPS, SLICES
from .bitmap import BitmapLayout, level_rates, resample_packed
from .drjit_ops import (
    linear_to_srgb,
    resize_adjoint,
    resize_bilinear,
    srgb_to_linear,
    srgb_to_linear_slope,
)


class DrJitBitmapTexture(BitmapLayout):
    """Albedo/roughness/metallic maps as a multi-resolution sum of Dr.Jit bitmaps.

    ``levels[l][name]`` is level ``l``'s flat (h, w, C) ``mi.Float`` of map ``name``
    (level 0 the finest; levels below ``material_skip`` hold albedo only) and
    ``grads[l][name]`` its gradient, which :class:`~mitexture.pipeline.drjit_optim.DrJitAdam`
    steps on. The maps are AD leaves, as in a bare Mitsuba loop: Dr.Jit's backward pass stops
    at them and :meth:`backward` carries their gradients to the levels by hand (through the
    clamp unchanged, a straight-through estimator; back through the upsampling by its
    gather adjoint). Left to Dr.Jit's AD graph the same pass costs a copy of every map's
    gradient per step (12 ms at 2048^2, measured).

    It implements :class:`~mitexture.texture.protocol.Texture` on Dr.Jit's side of the
    bridge (``backend`` ``drjit``): its optimiser and average are
    :class:`~mitexture.pipeline.drjit_optim.DrJitAdam` and ``DrJitEMA``."""

    backend = "drjit"

    def __init__(self, res: int = 1024, levels: int = 1, **layout):
        """``layout``: :meth:`~mitexture.texture.bitmap.BitmapLayout.set_layout`'s keywords
        but ``chroma_skip`` (the grey-detail pyramid is a torch module only)."""
        if layout.get("chroma_skip"):
            raise ValueError("the Dr.Jit bitmap has no grey-detail levels (chroma_skip)")
        self.set_layout(res, levels, **layout)
        self.levels: list[dict] = []
        initial = dict(self.initial)
        if self.albedo_space == "srgb":
            initial["albedo"] = float(linear_to_srgb(mi.Float(initial["albedo"]))[0])
        for lvl, r in enumerate(self.sizes):
            # the coarsest level holds the initial values
            value = initial if lvl == self.n_levels - 1 else dict.fromkeys(MAPS, 0.0)
            self.levels.append(
                {
                    k: dr.full(mi.Float, float(value[k]), r * r * CHANNELS[k])
                    for k in self.level_maps(lvl)
                }
            )
        self.grads: list[dict] = []
        self.zero_grad()
        self._maps: dict | None = None
        self._slope = None  # d albedo / d levels' sum at the last maps() (albedo_space srgb)
        self._pending: list = []

    def level_maps(self, lvl: int) -> tuple[str, ...]:
        """The maps level ``lvl`` holds."""
        return ("albedo",) if lvl < self.material_skip else MAPS

    def native_level(self, name: str) -> int:
        """The finest level holding map ``name``: roughness and metallic at ``material_skip``,
        albedo at 0; above it the map is a pure upsampling."""
        return 0 if name == "albedo" else self.material_skip

    def native_size(self, name: str) -> int:
        """The resolution map ``name`` varies at (its finest level's), what :meth:`maps`
        gives the renderer."""
        return self.sizes[self.native_level(name)]

    def _upsampling_sizes(self, name: str) -> list[int]:
        """The doublings from map ``name``'s native size to ``res``: through the finer
        levels that do not hold it, then one per left-out detail level."""
        finer = [self.sizes[lvl] for lvl in range(self.native_level(name) - 1, -1, -1)]
        return finer + [self.res >> (i - 1) for i in range(self.detail_skip, 0, -1)]

    # -- the maps ---------------------------------------------------------------------------
    def maps(self) -> dict:
        """{'albedo': (n, n, 3), 'roughness': (m, m, 1), 'metallic': (m, m, 1)} as fresh
        ``mi.TensorXf`` AD leaves, each at the resolution it varies at (:meth:`native_size`:
        n = res / 2**detail_skip, m = n / 2**material_skip); a loss's ``dr.backward`` leaves
        their gradients for :meth:`backward`.

        The renderer looks them up there (bilinear, as every map): the written maps
        (:meth:`bake`) are their bilinear upsampling to ``res``, whose lookups differ only
        below a texel of these (measured: tests/test_drjit_texture.py), while the render's
        texture work and its gradient arrays shrink by the texel ratio (roughness and
        metallic: 16x at the default material_skip 2)."""
        out = self._sum_levels(full=False)
        # the maps and the optimiser's deferred updates of their native levels are the same
        # size: one kernel computes the new level, its Adam moments and the map from it
        dr.eval(out, self._pending, self._slope)
        self._pending = []
        for t in out.values():
            dr.enable_grad(t)
        self._maps = out
        return out

    def defer(self, arrays) -> None:
        """Leave ``arrays`` (unevaluated updates of native-level values, such as Adam's new
        level and moments) to be evaluated with the next :meth:`maps`, in the kernel that
        reads the level to make the map, instead of a pass of their own that writes the
        level for that kernel to read again (a 2048^2 albedo: ~8 ms of a 100 ms step).
        Anything that reads them sooner evaluates them then, as Dr.Jit always does."""
        self._pending.extend(arrays)

    def _sum_levels(self, full: bool = True) -> dict:
        """The maps' values: levels summed coarse to fine, upsampling by 2 at each level,
        clamped to the maps' ranges at their native level (then, ``albedo_space`` srgb,
        decoded), then (``full``) upsampled to ``res`` (bilinear weights are convex: the maps
        stay in range). Sets ``_slope``, the decoding's derivative (None when linear)."""
        out = {}
        with dr.suspend_grad():
            for k in MAPS:
                c = CHANNELS[k]
                size = self.sizes[-1]
                total = self.levels[-1][k]
                for lvl in range(self.n_levels - 2, self.native_level(k) - 1, -1):
                    total = resize_bilinear(total, (size, size), (self.sizes[lvl],) * 2, c)
                    size = self.sizes[lvl]
                    total = total + self.levels[lvl][k]
                lo, hi = self.bounds[k]
                total = dr.clip(total, lo, hi)
                if k == "albedo":
                    self._slope = None
                    if self.albedo_space == "srgb":
                        self._slope = srgb_to_linear_slope(total)
                        total = srgb_to_linear(total)
                if full:
                    for nxt in self._upsampling_sizes(k):
                        total = resize_bilinear(total, (size, size), (nxt, nxt), c)
                        size = nxt
                out[k] = mi.TensorXf(total, (size, size, c))
        return out

    def backward(self) -> None:
        """Add the gradients the last :meth:`maps` received to the levels' ``grads``:
        through the sRGB decoding (``albedo_space`` srgb), straight through the clamp, then
        the upsampling's adjoint, fine to coarse."""
        if self._maps is None:
            raise RuntimeError("backward() before maps()")
        for k, t in self._maps.items():
            c = CHANNELS[k]
            g = dr.grad(t.array)
            if k == "albedo" and self._slope is not None:
                g = g * self._slope
            first = self.native_level(k)
            for lvl in range(first, self.n_levels):
                if lvl > first:
                    g = resize_adjoint(g, (self.sizes[lvl],) * 2, (self.sizes[lvl - 1],) * 2, c)
                    # the next level's adjoint gathers from this one: evaluated, or Dr.Jit
                    # inlines its whole expression into every gather (199 ops instead of 54
                    # a texel, 7 ms of a 2048^2 pyramid's backward; benchmarks/README.md)
                    dr.eval(g)
                self.grads[lvl][k] = self.grads[lvl][k] + g
        self._maps = None
        dr.eval(self.grads)

    def zero_grad(self) -> None:
        """Set the levels' gradients to zero."""
        self.grads = [
            {k: dr.zeros(mi.Float, dr.width(v)) for k, v in level.items()} for level in self.levels
        ]

    def packed_numpy(self) -> np.ndarray:
        """The current (5, res, res) maps as float32 numpy (channels as in ``SLICES``)."""
        maps = self._sum_levels()
        return np.concatenate(
            [np.array(maps[k], np.float32).transpose(2, 0, 1) for k in MAPS], axis=0
        ).astype(np.float32)

    def maps_numpy(self) -> dict[str, np.ndarray]:
        """The current maps as float32 numpy arrays (HWC)."""
        p = self.packed_numpy().transpose(1, 2, 0)
        return {k: np.ascontiguousarray(p[..., SLICES[k]]) for k in MAPS}

    def bake(self, res: int | None = None) -> dict[str, np.ndarray]:
        """The maps as float32 numpy arrays, resampled to ``res`` (area down, bilinear up)."""
        import torch

        return resample_packed(torch.from_numpy(self.packed_numpy()), res)

    # -- what the loops ask (texture.protocol) ------------------------------------------------
    def make_optimizer(self, optim, hashgrid=None):
        """:class:`~mitexture.pipeline.drjit_optim.DrJitAdam` over the levels: one group at
        ``optim.lr``, or with ``optim.level_lr`` one per level (``BitmapTexture``'s rates)."""
        from ..pipeline.drjit_optim import DrJitAdam

        n = self.n_levels
        if optim.level_lr != 1.0:
            groups = [
                {"levels": [lvl], "lr": r, "base_lr": r}
                for lvl, r in enumerate(level_rates(n, optim))
            ]
        else:
            groups = [{"levels": list(range(n)), "lr": optim.lr, "base_lr": optim.lr}]
        return DrJitAdam(self, groups, moment_floor=optim.moment_floor)

    def make_average(self, decay: float):
        """:class:`~mitexture.pipeline.drjit_optim.DrJitEMA` of the levels."""
        from ..pipeline.drjit_optim import DrJitEMA

        return DrJitEMA(self, decay)

    def init_albedo(self, rgb_linear) -> None:
        """Start the albedo at one linear colour (the coarsest level holds it)."""
        r = self.sizes[-1]
        rgb = mi.Float(np.asarray(rgb_linear, np.float32).ravel())
        if self.albedo_space == "srgb":
            rgb = linear_to_srgb(dr.clip(rgb, 0.0, 1.0))
        self.levels[-1]["albedo"] = dr.tile(rgb, r * r)

    # -- parameters -------------------------------------------------------------------------
    def parameters(self) -> list:
        """Every level's arrays, finest level first, maps in ``MAPS`` order."""
        return [v for level in self.levels for v in level.values()]

    def parameters_finite(self) -> bool:
        """Whether every texel of every level is finite."""
        return all(bool(dr.all(dr.isfinite(v))) for v in self.parameters())

    def level_tensor(self, lvl: int, arrays: dict | None = None):
        """Level ``lvl`` (or ``arrays``, per-map arrays of its shape) as one (C, h, w) torch
        tensor, the layout of ``BitmapTexture.pyramid[lvl]``."""
        import torch

        r = self.sizes[lvl]
        arrays = self.levels[lvl] if arrays is None else arrays
        parts = [
            np.array(arrays[k], np.float32).reshape(r, r, CHANNELS[k]).transpose(2, 0, 1)
            for k in self.level_maps(lvl)
        ]
        return torch.from_numpy(np.ascontiguousarray(np.concatenate(parts, 0)))

    def level_arrays(self, lvl: int, tensor) -> dict:
        """The inverse of :meth:`level_tensor`: per-map flat arrays (detached) of level
        ``lvl`` from a (C, h, w) tensor, checked against the level's shape."""
        from ..tensors import to_numpy

        r, names = self.sizes[lvl], self.level_maps(lvl)
        want = (sum(CHANNELS[k] for k in names), r, r)
        if tuple(tensor.shape) != want:
            raise RuntimeError(
                f"size mismatch for pyramid.{lvl}: the checkpoint has {tuple(tensor.shape)}, "
                f"this texture {want}"
            )
        a = to_numpy(tensor).astype(np.float32).transpose(1, 2, 0)
        out, c0 = {}, 0
        for k in names:
            c = CHANNELS[k]
            out[k] = mi.Float(np.ascontiguousarray(a[..., c0 : c0 + c]).ravel())
            c0 += c
        return out

    def set_level(self, lvl: int, arrays: dict) -> None:
        """Make level ``lvl`` hold ``arrays``."""
        for k, v in arrays.items():
            self.levels[lvl][k] = mi.Float(dr.detach(v))

    def state_dict(self) -> dict:
        """``BitmapTexture``'s layout: ``pyramid.<l>`` (C, h, w) and the ``lo``/``hi`` bounds
        (and ``albedo_space`` where it is not linear: such levels mean something else)."""
        lo, hi = self.packed_bounds()
        state = {"lo": lo, "hi": hi}
        if self.albedo_space != "linear":
            state["albedo_space"] = self.albedo_space
        for lvl in range(self.n_levels):
            state[f"pyramid.{lvl}"] = self.level_tensor(lvl)
        return state

    def load_state_dict(self, state: dict) -> None:
        """Load a ``state_dict`` of this class or of ``BitmapTexture`` (RuntimeError on a
        layout that does not match, like torch's)."""
        want = {f"pyramid.{lvl}" for lvl in range(self.n_levels)}
        have = {k for k in state if k.startswith("pyramid.")}
        if have != want:
            raise RuntimeError(
                f"checkpoint levels {sorted(have)} do not match this texture's {sorted(want)}"
            )
        space = state.get("albedo_space", "linear")
        if space != self.albedo_space:
            raise RuntimeError(
                f"the checkpoint's albedo levels are {space}, this texture's {self.albedo_space}"
            )
        arrays = [self.level_arrays(lvl, state[f"pyramid.{lvl}"]) for lvl in range(self.n_levels)]
        for lvl, a in enumerate(arrays):
            self.set_level(lvl, a)
