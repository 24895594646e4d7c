"""The tiny prior's quality against its training cost: held-out denoising loss per variant.

Each photo set's last photo is held out; every variant of ``TinyConfig`` trains on the others
(``train_tiny_prior``, the code ``transfer`` runs, seed ``--seed``, default 0) and is scored
by its epsilon MSE on fixed foreground patches of the held-out photo at fixed noise levels
(the same patches and noise for every variant), and on fresh patches of its own training
photos (so that under- and over-fitting read apart). Lower is better; the number that
matters is the held-out mean over the noise levels PGSD distils at (t in [20, 980]).

The step's cost is timed separately, interleaved in one process (``--time``), because this
machine's speed drifts: ms per step of each variant, ``torch.set_num_threads`` fixed, and
the projected training time (steps x ms per step).

    .venv/bin/python benchmarks/prior_quality.py [--sets bear_plushie,berry_bowl]
        [--variants old,new] [--variant 'name:steps=800,lr=0.002'] [--time 40] [--threads 2]
        [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
T_EVAL = (50, 200, 400, 600, 800, 950)

# the defaults before issue 28, spelled out so that they stay comparable after
OLD = {
    "steps": 1500,
    "batch": 16,
    "size": 32,
    "channels": [16, 32, 64],
    "lr": 1e-3,
    "warmup": 0,
    "lr_final": 0.1,
}


def parse_variant(text: str) -> tuple[str, dict]:
    """``name:key=value,key=value`` (values as YAML) on top of the current defaults."""
    import yaml

    name, _, rest = text.partition(":")
    kv = {}
    for item in filter(None, rest.split(";") if ";" in rest else _split(rest)):
        k, _, v = item.partition("=")
        kv[k.strip()] = yaml.safe_load(v)
    return name, kv


def _split(rest: str) -> list[str]:
    """Split on the commas outside brackets (``channels=[16, 32],steps=800``)."""
    out, depth, cur = [], 0, ""
    for ch in rest:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    return [*out, cur] if cur else out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", default="bear_plushie,berry_bowl")
    ap.add_argument("--photos", type=Path, default=DATA / "photos", help="folder of photo sets")
    ap.add_argument("--variants", default="old,new", help="old (before), new (the defaults)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:K=V,K=V")
    ap.add_argument("--time", type=int, default=40, help="timed steps per variant (0 = none)")
    ap.add_argument("--no-train", action="store_true", help="only time the steps")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--patches", type=int, default=512, help="held-out patches per set")
    ap.add_argument("--out", type=Path, help="append the rows to this JSON-lines file")
    ap.add_argument("--seed", type=int, default=0, help="the priors' training seed")
    args = ap.parse_args(argv)
    if not args.no_train and not args.photos.is_dir():
        print(
            f"skipped: no photo sets at {args.photos} (the shared data is not beside the project)"
        )
        return 0

    import numpy as np
    import torch

    from mitexture.assets.photos import Photos, load_photos
    from mitexture.config import TinyConfig
    from mitexture.guidance import tiny

    torch.set_num_threads(args.threads)
    variants = {}
    for v in filter(None, args.variants.split(",")):
        variants[v] = replace(TinyConfig(), **OLD) if v == "old" else TinyConfig()
    for text in args.variant:
        name, kv = parse_variant(text)
        variants[name] = replace(TinyConfig(), **kv)
    for c in variants.values():
        c.validate()

    if args.time:
        ms = time_steps(variants, args.time)
        print(f"ms per step, {args.threads} threads, median of {args.time}, interleaved:")
        for name, c in variants.items():
            print(f"  {name:12s} {ms[name]:7.1f} ms x {c.steps} steps = "
                  f"{ms[name] * c.steps / 1e3:6.1f} s  ({ms[name] * c.steps / (ms[next(iter(ms))] * next(iter(variants.values())).steps):.2f} of {next(iter(ms))})")  # fmt: skip
    if args.no_train:
        return 0

    ab = tiny.make_scheduler().alphas_cumprod.float()
    for s in filter(None, args.sets.split(",")):
        ph = load_photos(args.photos / s)
        train = Photos(ph.images[:-1], ph.masks[:-1], ph.paths[:-1])
        held = Photos(ph.images[-1:], ph.masks[-1:], ph.paths[-1:])
        for name, c in variants.items():
            t0 = time.perf_counter()
            unet, losses = tiny.train_tiny_prior(train, c, seed=args.seed, progress=False)
            wall = time.perf_counter() - t0
            row = {
                "set": s,
                "variant": name,
                "seed": args.seed,
                "config": {k: getattr(c, k) for k in OLD},
            }
            for label, photos, seed in (("held_out", held, 1), ("train", train, 2)):
                per_t = eval_loss(unet, photos, c, ab, args.patches, seed)
                row[label] = float(np.mean(list(per_t.values())))
                row[f"{label}_per_t"] = per_t
            row["train_s"] = wall
            row["loss_last"] = float(np.mean(losses[-50:]))
            print(json.dumps(row), flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
    return 0


def eval_loss(unet, photos, c, ab, n: int, seed: int) -> dict:
    """Epsilon MSE of ``unet`` on ``n`` fixed patches of ``photos`` (scale 1, no flips'
    randomness beyond the seed) at each of :data:`T_EVAL`, the same noise at every level."""
    import torch
    import torch.nn.functional as F

    from mitexture.guidance import tiny

    gen = torch.Generator().manual_seed(seed)
    sampler = tiny.PatchSampler(photos, c.size, c.photo_res, scales=(1.0,), min_fg=c.min_fg)
    x0 = sampler.sample(n, gen)
    noise = torch.randn(x0.shape, generator=gen)
    out = {}
    with torch.inference_mode():
        for t in T_EVAL:
            a = ab[t]
            xt = a.sqrt() * x0 + (1 - a).sqrt() * noise
            err = 0.0
            for i in range(0, n, 64):
                tt = torch.full((len(xt[i : i + 64]),), t)
                pred = unet(xt[i : i + 64], tt).sample
                err += float(F.mse_loss(pred, noise[i : i + 64], reduction="sum"))
            out[t] = err / noise.numel()
    return out


def time_steps(variants: dict, steps: int) -> dict:
    """Median ms of ``tiny.prior_step`` per variant on random batches, stepped in turn."""
    import numpy as np
    import torch

    from mitexture.guidance import tiny

    ab = tiny.make_scheduler().alphas_cumprod.float()
    gen = torch.Generator().manual_seed(0)
    nets = {}
    for name, c in variants.items():
        net = tiny.build_unet(c.size, c.channels, c.layers_per_block).train()
        cl = tiny.prior_precision(c) == "float32"  # train_tiny_prior's layout choice
        if cl:
            net.to(memory_format=torch.channels_last)
        nets[name] = (net, tiny.prior_optimizer(net, c.lr), cl, c)
    times = {k: [] for k in nets}
    for i in range(steps + 3):
        for name, (net, opt, cl, c) in nets.items():
            x0 = torch.rand(c.batch, 3, c.size, c.size, generator=gen) * 2 - 1
            noise = torch.randn(x0.shape, generator=gen)
            t = torch.randint(0, 1000, (c.batch,), generator=gen)
            bf16 = tiny.prior_precision(c) == "bfloat16"
            t0 = time.perf_counter()
            tiny.prior_step(net, opt, x0, noise, t, ab, cl, bf16)
            if i >= 3:  # warm-up: oneDNN picks its kernels on the first calls
                times[name].append(time.perf_counter() - t0)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}


if __name__ == "__main__":
    raise SystemExit(main())
