"""Where the tiny prior's training step goes, and what its layout choices buy.

The tiny backend's personalisation (``train_tiny_prior``) is ``tiny.steps`` denoising steps
of a small UNet on 32 px photo patches; its wall time is the steps' time. This times the
step (``tiny.prior_step``, the code training runs) at the default ``tiny`` configuration in
two layouts, interleaved in one process so both share the machine's state:

* ``baseline``: NCHW tensors, float32, the per-tensor (foreach) AdamW;
* ``float32``: channels_last weights and input, the fused AdamW (``tiny.precision:
  float32``);
* ``bfloat16``: NCHW, the UNet's forward under bfloat16 autocast, the fused AdamW (what
  ``tiny.precision: auto`` trains with where bfloat16 is native; left out where it is not).

It also runs them from the same weights on the same batches for a few steps and prints how
far their losses drift from the baseline's (float32: rounding; bfloat16: its 8-bit
mantissa), and with ``--photos`` trains a whole default prior on a photo folder and prints
its wall time.

    .venv/bin/python benchmarks/prior_step.py [--steps 60] [--photos ../shared/data/photos/teapot]
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=60, help="timed steps per layout")
    ap.add_argument("--photos", type=Path, help="also train a whole default prior on these")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from mitexture.config import TinyConfig
    from mitexture.guidance import tiny

    c = TinyConfig()
    ab = tiny.make_scheduler().alphas_cumprod.float()
    gen = torch.Generator().manual_seed(0)
    base = tiny.build_unet(c.size, c.channels, c.layers_per_block, seed=0).train()
    # name: (channels_last, fused AdamW, bfloat16 autocast)
    layouts = {"baseline": (False, False, False), "float32": (True, True, False)}
    if tiny.bfloat16_native():
        layouts["bfloat16"] = (False, True, True)
    nets = {}
    for name, (cl, fused, bf16) in layouts.items():
        net = copy.deepcopy(base)
        if cl:
            net.to(memory_format=torch.channels_last)
        nets[name] = (net, tiny.prior_optimizer(net, c.lr, fused=fused), cl, bf16)

    def batch():
        x0 = torch.rand(c.batch, 3, c.size, c.size, generator=gen) * 2 - 1
        return x0, torch.randn(x0.shape, generator=gen), torch.randint(0, 1000, (c.batch,))

    # the same arithmetic: both layouts from the same weights on the same batches
    drift = {k: [] for k in nets if k != "baseline"}
    for _ in range(10):
        b = batch()
        loss = {k: tiny.prior_step(n, o, *b, ab, cl, bf) for k, (n, o, cl, bf) in nets.items()}
        for k in drift:
            drift[k].append(abs(loss[k] - loss["baseline"]) / loss["baseline"])
    for k, v in drift.items():
        print(f"loss drift {k} vs baseline over 10 steps: max {max(v):.1e} (relative)")

    times = {k: [] for k in nets}
    for i in range(args.steps + 5):
        b = batch()
        for name, (net, opt, cl, bf16) in nets.items():
            t0 = time.perf_counter()
            tiny.prior_step(net, opt, *b, ab, cl, bf16)
            if i >= 5:  # warm-up: oneDNN picks its kernels on the first calls
                times[name].append(time.perf_counter() - t0)
    ms = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    print(f"tiny prior step, batch {c.batch} x {c.size}^2, channels {c.channels}, "
          f"{torch.get_num_threads()} threads, median of {args.steps}:")  # fmt: skip
    for k, v in ms.items():
        print(f"  {k:9s} {v:6.1f} ms/step  -> {v * c.steps / 1e3:5.0f} s for {c.steps} steps"
              f"  ({v / ms['baseline']:.2f} of baseline)")  # fmt: skip

    if args.photos:
        from mitexture.assets.photos import load_photos

        photos = load_photos(args.photos)
        t0 = time.perf_counter()
        tiny.train_tiny_prior(photos, c, seed=0, progress=False)
        print(f"whole prior on {args.photos.name}: {time.perf_counter() - t0:.0f} s "
              f"({c.steps} steps, {tiny.prior_precision(c)}, photo loading and masks not "
              "included)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
