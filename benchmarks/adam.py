"""Adam on fit's bitmap pyramid: ``DrJitAdam`` (hand-written) against ``drjit.opt.Adam``.

Both optimisers step their own copy of the same ``DrJitBitmapTexture`` (fit's layout: 5
levels, material_skip 2, 3 + 1 + 1 channels, a rate group per level) on the same gradients,
in one process, taking turns: one step each per round, every other round in reverse order.
A timed step is ``opt.step()`` followed by the texture's next ``maps()`` (where a deferred
update is evaluated, fused into the kernel that makes the maps) and ``dr.sync_thread()``;
``maps()`` alone is timed too, so the optimiser's share is the difference. Two modes:

- ``fused``: the update left unevaluated (ours: ``defer`` and ``schedule``; the library's:
  ``step(eval=False)``), evaluated by ``maps()``'s ``dr.eval``;
- ``eager``: the update evaluated by the step itself (ours: ``dr.eval`` after ``step``;
  the library's: ``step()``, its default ``eval=True``).

Kernel counts come from Dr.Jit's kernel history (exact); times are medians over rounds.
Then both run N steps on gradients spread over 1e-9..1e-2 (a tenth exactly zero, as texels
no view sees) and their levels are compared with each other and with torch.optim.Adam
(betas 0.9, 0.99) on the same gradients.

    .venv/bin/python benchmarks/adam.py                       # 1024 and 2048, 15 rounds
    .venv/bin/python benchmarks/adam.py --res 1024 --rounds 30
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitexture.render import init  # noqa: E402

mi = init("llvm_ad_rgb")
import drjit as dr  # noqa: E402

from mitexture.pipeline.drjit_optim import DrJitAdam  # noqa: E402
from mitexture.texture.drjit_bitmap import DrJitBitmapTexture  # noqa: E402

LEVELS, MATERIAL_SKIP = 5, 2


def make_texture(res: int, seed: int = 0) -> DrJitBitmapTexture:
    tex = DrJitBitmapTexture(res, LEVELS, material_skip=MATERIAL_SKIP)
    rng = np.random.default_rng(seed)
    for lvl in range(tex.n_levels):
        tex.set_level(
            lvl,
            {
                k: mi.Float(rng.normal(0, 0.1, dr.width(v)).astype(np.float32))
                for k, v in tex.levels[lvl].items()
            },
        )
    dr.eval(tex.levels)
    return tex


def groups(tex, lr=0.03, level_lr=0.5):
    n = tex.n_levels
    return [
        {
            "levels": [lvl],
            "lr": lr * level_lr ** (n - 1 - lvl),
            "base_lr": lr * level_lr ** (n - 1 - lvl),
        }
        for lvl in range(n)
    ]


def gradients(tex, rng, spread: tuple[float, float] | None = None) -> list[dict]:
    """Per-level gradient arrays: N(0, 1e-4) (timing), or (``spread``: exponents lo, hi)
    magnitudes log-uniform over 10**lo..10**hi with random signs and a tenth exactly zero
    (the comparison)."""
    out = []
    for level in tex.levels:
        g = {}
        for k, v in level.items():
            n = dr.width(v)
            if spread:
                a = 10.0 ** rng.uniform(*spread, n) * rng.choice([-1.0, 1.0], n)
                a[rng.uniform(size=n) < 0.1] = 0.0
            else:
                a = rng.normal(0, 1e-4, n)
            g[k] = mi.Float(a.astype(np.float32))
        out.append(g)
    dr.eval(out)
    return out


class LibraryAdam:
    """``drjit.opt.Adam`` (betas 0.9, 0.99) on the texture's levels, one parameter per
    (level, map), the group's rate as the parameter's own: what an adapter would do."""

    def __init__(self, texture, groups, betas=(0.9, 0.99), eps=1e-8, fused=True):
        self.texture, self.fused = texture, fused
        self.param_groups = [dict(g) for g in groups]
        self.opt = dr.opt.Adam(lr=0.0, beta_1=betas[0], beta_2=betas[1], epsilon=eps)
        for lvl, level in enumerate(texture.levels):
            for k, v in level.items():
                self.opt[f"{lvl}.{k}"] = v

    def zero_grad(self, set_to_none=True):
        self.texture.zero_grad()

    def step(self):
        tex, opt = self.texture, self.opt
        for g in self.param_groups:
            for lvl in g["levels"]:
                for k in tex.levels[lvl]:
                    key = f"{lvl}.{k}"
                    dr.set_grad(opt[key], tex.grads[lvl][k])
                    opt.set_learning_rate({key: float(g["lr"])})
        opt.step(eval=not self.fused)
        for lvl, level in enumerate(tex.levels):
            tex.set_level(lvl, {k: opt[f"{lvl}.{k}"] for k in level})


class EagerOurs(DrJitAdam):
    """``DrJitAdam`` with its update evaluated by the step (no deferral)."""

    def step(self):
        super().step()
        dr.eval(self.texture._pending)
        self.texture._pending = []


def set_grads(tex, grads):
    tex.grads = [dict(g) for g in grads]


def timed_step(opt, tex, grads) -> tuple[float, list]:
    dr.sync_thread()
    dr.kernel_history()  # clear
    t0 = time.perf_counter()
    opt.zero_grad()
    set_grads(tex, grads)
    opt.step()
    tex.maps()
    dr.sync_thread()
    dt = time.perf_counter() - t0
    return dt, dr.kernel_history()


def timed_maps(tex) -> tuple[float, list]:
    dr.sync_thread()
    dr.kernel_history()
    t0 = time.perf_counter()
    tex.maps()
    dr.sync_thread()
    return time.perf_counter() - t0, dr.kernel_history()


def jit_kernels(history) -> list:
    return [h for h in history if h["type"] == dr.KernelType.JIT]


def bench(res: int, rounds: int, warmup: int) -> list[dict]:
    rng = np.random.default_rng(1)
    names = ["ours fused", "library fused", "ours eager", "library eager"]
    texs = {n: make_texture(res) for n in names}
    opts = {
        "ours fused": DrJitAdam(texs["ours fused"], groups(texs["ours fused"])),
        "library fused": LibraryAdam(texs["library fused"], groups(texs["library fused"])),
        "ours eager": EagerOurs(texs["ours eager"], groups(texs["ours eager"])),
        "library eager": LibraryAdam(
            texs["library eager"], groups(texs["library eager"]), fused=False
        ),
    }
    grad_sets = [gradients(texs[names[0]], rng) for _ in range(3)]
    for t in texs.values():
        t.maps()
    times = {n: [] for n in names + ["maps only"]}
    kernels, ops, other = {}, {}, {}
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for r in range(warmup + rounds):
            every = names + ["maps only"]
            order = every if r % 2 == 0 else every[::-1]
            grads = grad_sets[r % len(grad_sets)]
            for n in order:
                if n == "maps only":  # the step's other half, on a texture with no update
                    dt, hist = timed_maps(texs["ours fused"])
                else:
                    dt, hist = timed_step(opts[n], texs[n], grads)
                if r >= warmup:
                    times[n].append(dt)
                    k = jit_kernels(hist)
                    kernels.setdefault(n, set()).add(len(k))
                    other.setdefault(n, set()).add(len(hist) - len(k))
                    ops.setdefault(n, set()).add(sum(h["operation_count"] for h in k))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    rows = []
    base = statistics.median(times["maps only"])
    for n in names + ["maps only"]:
        med = statistics.median(times[n])
        ratio = statistics.median(a / b for a, b in zip(times[n], times["ours fused"], strict=True))
        rows.append(
            {
                "res": res,
                "name": n,
                "ms": 1000 * med,
                "ratio": ratio,
                "opt_ms": 1000 * (med - base) if n != "maps only" else 0.0,
                "kernels": sorted(kernels[n]),
                "ops": sorted(ops[n]),
                "other": sorted(other[n]),
            }
        )
    return rows


def torch_reference(tex0, grad_steps, groups_, betas=(0.9, 0.99), eps=1e-8) -> list:
    import torch

    params = [tex0.level_tensor(lvl).clone().requires_grad_(True) for lvl in range(tex0.n_levels)]
    opt = torch.optim.Adam(
        [{"params": [params[g["levels"][0]]], "lr": g["lr"]} for g in groups_],
        betas=betas,
        eps=eps,
    )
    for grads in grad_steps:
        for lvl, p in enumerate(params):
            p.grad = tex0.level_tensor(lvl, grads[lvl])
        opt.step()
    return [p.detach().numpy() for p in params]


def compare(res: int, steps: int, spread: tuple[float, float]) -> dict:
    rng = np.random.default_rng(2)
    ref_tex = make_texture(res)
    grad_steps = [gradients(ref_tex, rng, spread) for _ in range(steps)]
    out = {}
    for name, cls in (("ours", DrJitAdam), ("library", LibraryAdam)):
        tex = make_texture(res)
        opt = cls(tex, groups(tex))
        for grads in grad_steps:
            opt.zero_grad()
            set_grads(tex, grads)
            opt.step()
            tex.maps()
        out[name] = [tex.level_tensor(lvl).numpy() for lvl in range(tex.n_levels)]
    out["torch"] = torch_reference(ref_tex, grad_steps, groups(ref_tex))
    start = [ref_tex.level_tensor(lvl).numpy() for lvl in range(ref_tex.n_levels)]
    moved = max(float(np.abs(a - s).max()) for a, s in zip(out["torch"], start, strict=True))

    def diff(a, b):
        return max(float(np.abs(x - y).max()) for x, y in zip(out[a], out[b], strict=True))

    return {
        "ours-torch": diff("ours", "torch"),
        "library-torch": diff("library", "torch"),
        "ours-library": diff("ours", "library"),
        "moved": moved,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", default="1024,2048")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--compare-steps", type=int, default=20)
    ap.add_argument("--compare-res", type=int, default=256)
    args = ap.parse_args()
    print(f"drjit {dr.__version__}, {LEVELS} levels, material_skip {MATERIAL_SKIP}")
    print(
        f"{'res':>5} {'optimiser':>14} | {'ms/step':>8} {'adam ms':>8} {'/ ours':>7} | "
        f"{'kernels':>8} {'ops':>10} {'memset/host':>12}"
    )
    for res in (int(r) for r in args.res.split(",")):
        for row in bench(res, args.rounds, args.warmup):
            print(
                f"{row['res']:>5} {row['name']:>14} | {row['ms']:8.2f} {row['opt_ms']:8.2f} "
                f"{row['ratio']:7.2f} | "
                f"{'/'.join(map(str, row['kernels'])):>8} "
                f"{'/'.join(map(str, row['ops'])):>10} "
                f"{'/'.join(map(str, row['other'])):>12}",
                flush=True,
            )
    # fit's gradients: the finest level's median 9e-8, its 10 % quantile 5e-9, the
    # coarsest's median 3e-6 (one fit step at 256 px, 1024^2; benchmarks/README.md)
    for spread in ((-9, -2), (-5, -2)):
        c = compare(args.compare_res, args.compare_steps, spread)
        print(
            f"after {args.compare_steps} steps at {args.compare_res}^2, gradients "
            f"1e{spread[0]}..1e{spread[1]} (levels moved up to {c['moved']:.3g}): max "
            f"|ours - torch| {c['ours-torch']:.3g}, |library - torch| "
            f"{c['library-torch']:.3g}, |ours - library| {c['ours-library']:.3g}"
        )


if __name__ == "__main__":
    main()
