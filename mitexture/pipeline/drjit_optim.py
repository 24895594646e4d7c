"""Adam and the parameter average for the Dr.Jit texture (``fit``'s loop).

The same updates as ``torch.optim.Adam(betas=(0.9, 0.99))`` and
:class:`~mitexture.pipeline.trainer.ParamEMA`, computed by Dr.Jit on the
:class:`~mitexture.texture.drjit_bitmap.DrJitBitmapTexture` levels, so a fit step never
leaves Dr.Jit. Every per-step scalar (learning rate, bias corrections, decay) enters the
kernels as an opaque value: a literal would be baked into the kernel and recompile it at
every step. Their ``state_dict``s have the layout of the torch classes' (one (C, h, w)
tensor per pyramid level), so checkpoints are interchangeable.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

from ..errors import MitextureError
from .trainer import average_decay


class DrJitAdam:
    """Adam over the levels of a Dr.Jit bitmap texture.

    ``groups``: ``[{"levels": [level indices], "lr": rate, "base_lr": rate}, ...]``; like a
    torch optimiser's ``param_groups``, ``lr`` may be changed between steps.

    Not ``drjit.opt.Adam`` (``mi.ad.Adam``), measured against it on fit's pyramid in one
    process (``benchmarks/adam.py``; numbers in benchmarks/README.md), for three reasons:

    - *Its update is not torch's at a fit's gradients.* It adds epsilon to the uncorrected
      sqrt(v) (as m * rsqrt(v + eps^2)), torch to the bias-corrected one. A fit's texel
      gradients are the size of epsilon (finest level: median 9e-8, 10 % under 5e-9), so
      such texels moved up to 0.034 apart in 20 steps (levels moved 0.36; ours: 1.5e-7
      from torch), and a checkpoint's moments would not continue the same in torch's Adam.
      Its epsilon is baked into its kernels: a per-step one would recompile them.
    - *Its deferred step loses the fusion.* ``step(eval=False)`` schedules every update,
      and the first ``dr.eval`` in the texture's ``maps()`` (the upsampling's) evaluates
      them as passes of their own; :meth:`step` here hands each map's native level to
      ``defer()`` instead, so its update, moments and map are one kernel: 21 kernels a step with
      ``maps()`` against its 23, the two extra being full passes over the finest albedo and
      the material level (1.05-1.10x our step + maps at 2048^2 over three runs, 1.00-1.08x
      at 1024^2, on a shared 2-core machine).
    - It steps AD leaves (``dr.set_grad`` on each level every step) where the texture
      carries its gradients by hand, and keeps no ``state_dict`` in torch's layout.
    """

    def __init__(
        self,
        texture,
        groups: list[dict],
        betas=(0.9, 0.99),
        eps: float = 1e-8,
        moment_floor: float = 0.0,
    ):
        self.texture = texture
        self.moment_floor = float(moment_floor)
        self.param_groups = [dict(g) for g in groups]
        self.betas, self.eps = tuple(float(b) for b in betas), float(eps)
        self.t = [0] * texture.n_levels
        self.exp_avg = [None] * texture.n_levels
        self.exp_avg_sq = [None] * texture.n_levels

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.texture.zero_grad()

    def step(self) -> None:
        """One Adam step from the gradients accumulated in the texture's ``grads``."""
        b1, b2 = self.betas
        tex = self.texture
        fresh = []
        for group in self.param_groups:
            for lvl in group["levels"]:
                level = tex.levels[lvl]
                if self.exp_avg[lvl] is None:
                    self.exp_avg[lvl] = {
                        k: dr.zeros(mi.Float, dr.width(v)) for k, v in level.items()
                    }
                    self.exp_avg_sq[lvl] = dict(self.exp_avg[lvl])
                self.t[lvl] += 1
                t = self.t[lvl]
                step_size = dr.opaque(mi.Float, group["lr"] / (1 - b1**t))
                bc2_sqrt = dr.opaque(mi.Float, math.sqrt(1 - b2**t))
                new = {}
                for k, p in level.items():
                    g = tex.grads[lvl][k]
                    m = dr.fma(self.exp_avg[lvl][k], b1, (1 - b1) * g)
                    v = dr.fma(self.exp_avg_sq[lvl][k], b2, (1 - b2) * g * g)
                    self.exp_avg[lvl][k], self.exp_avg_sq[lvl][k] = m, v
                    if self.moment_floor > 0:
                        v_level = self._level_moment(v)
                        denom = dr.sqrt(dr.maximum(v, v_level * self.moment_floor))
                    else:
                        denom = dr.sqrt(v)
                    new[k] = p - step_size * m / (denom / bc2_sqrt + self.eps)
                    if lvl == tex.native_level(k):
                        tex.defer([m, v, new[k]])  # fused into the next maps()
                    else:
                        fresh += [m, v, new[k]]
                tex.set_level(lvl, new)
        dr.schedule(fresh)  # evaluated with the moving average's update, in one pass

    @staticmethod
    def _level_moment(v):
        """The mean second moment over the level's texels that have one (a width-1 array;
        texels no pixel has reached, outside the uv charts, do not dilute it)."""
        dr.eval(v)  # the reduction reads it; the update kernel reads it back
        return dr.sum(v) / dr.maximum(mi.Float(dr.count(v > 0)), 1.0)

    def state_dict(self) -> dict:
        """``torch.optim.Adam``'s layout: per level ``step``, ``exp_avg``, ``exp_avg_sq``."""
        import torch

        state = {}
        for lvl in range(self.texture.n_levels):
            if self.exp_avg[lvl] is None:
                continue
            state[lvl] = {
                "step": torch.tensor(float(self.t[lvl])),
                "exp_avg": self.texture.level_tensor(lvl, self.exp_avg[lvl]),
                "exp_avg_sq": self.texture.level_tensor(lvl, self.exp_avg_sq[lvl]),
            }
        groups = [
            {
                **{k: v for k, v in g.items() if k != "levels"},
                "betas": self.betas,
                "eps": self.eps,
                "params": list(g["levels"]),
            }
            for g in self.param_groups
        ]
        return {"state": state, "param_groups": groups}

    def load_state_dict(self, state: dict) -> None:
        groups = state["param_groups"]
        if [list(g["params"]) for g in groups] != [list(g["levels"]) for g in self.param_groups]:
            raise MitextureError("the optimiser state does not match the texture's levels")
        for g, saved in zip(self.param_groups, groups, strict=True):
            g.update({k: v for k, v in saved.items() if k in ("lr", "base_lr")})
        for lvl in range(self.texture.n_levels):
            s = state["state"].get(lvl, state["state"].get(str(lvl)))
            if s is None:
                self.t[lvl], self.exp_avg[lvl], self.exp_avg_sq[lvl] = 0, None, None
                continue
            self.t[lvl] = int(float(s["step"]))
            self.exp_avg[lvl] = self.texture.level_arrays(lvl, s["exp_avg"])
            self.exp_avg_sq[lvl] = self.texture.level_arrays(lvl, s["exp_avg_sq"])


class DrJitEMA:
    """:class:`~mitexture.pipeline.trainer.ParamEMA` for the Dr.Jit texture's levels."""

    def __init__(self, texture, decay: float):
        self.decay = float(decay)
        self._tex = texture  # for the (C, h, w) layout of the state
        self.reset(texture)

    def reset(self, texture) -> None:
        """Start the average again from ``texture``'s current levels."""
        self.steps = 0
        self.shadow = [{k: mi.Float(dr.detach(v)) for k, v in lv.items()} for lv in texture.levels]

    def update(self, texture) -> None:
        self.steps += 1
        d = average_decay(self.decay, self.steps)
        w = dr.opaque(mi.Float, 1.0 - d)
        out = []
        for lvl, (shadow, level) in enumerate(zip(self.shadow, texture.levels, strict=True)):
            for k, p in level.items():
                s = shadow[k]
                shadow[k] = dr.fma(w, dr.detach(p) - s, s)
                if lvl == texture.native_level(k):
                    texture.defer([shadow[k]])  # with the level's deferred Adam update
                else:
                    out.append(shadow[k])
        # one pass with Adam's scheduled update of the other levels
        dr.schedule(out)

    def copy_to(self, texture) -> None:
        for lvl, shadow in enumerate(self.shadow):
            texture.set_level(lvl, shadow)

    def state_dict(self) -> dict:
        shadow = [self._tex.level_tensor(lvl, s) for lvl, s in enumerate(self.shadow)]
        return {"decay": self.decay, "steps": self.steps, "shadow": shadow}

    def load_state_dict(self, state: dict) -> None:
        self.decay, self.steps = float(state["decay"]), int(state["steps"])
        self.shadow = [self._tex.level_arrays(lvl, t) for lvl, t in enumerate(state["shadow"])]
