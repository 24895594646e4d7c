"""Where the tiny prior's training step goes, and what its layout choices buy.

The tiny backend's personalisation (``train_tiny_prior``) is ``tiny.steps`` denoising steps
of a small UNet on 32 px photo patches; its wall time is the steps' time. This times the
step (``tiny.prior_step``, the code training runs) at the default ``tiny`` configuration in
two layouts, interleaved in one process so both share the machine's state:

* ``baseline``: NCHW tensors, the per-tensor (foreach) AdamW;
* ``ours``: channels_last weights and input, the fused AdamW (what training uses).

It also runs both from the same weights on the same batches for a few steps and prints how
far their losses drift apart (the same arithmetic up to float rounding), and with
``--photos`` trains a whole prior on a photo folder and prints its wall time.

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
    layouts = {"baseline": (False, False), "ours": (True, True)}  # (channels_last, fused)
    nets = {}
    for name, (cl, fused) in layouts.items():
        net = copy.deepcopy(base)
        if cl:
            net.to(memory_format=torch.channels_last)
        nets[name] = (net, tiny.prior_optimizer(net, c.lr, fused=fused), cl)

    def batch():
        x0 = torch.rand(c.batch, 3, c.size, c.size, generator=gen) * 2 - 1
        return x0, torch.randn(x0.shape, generator=gen), torch.randint(0, 1000, (c.batch,))

    # the same arithmetic: both layouts from the same weights on the same batches
    drift = []
    for _ in range(10):
        b = batch()
        la, lb = (tiny.prior_step(n, o, *b, ab, channels_last=cl) for n, o, cl in nets.values())
        drift.append(abs(la - lb) / la)
    print(f"loss drift baseline vs ours over 10 steps: max {max(drift):.1e} (relative)")

    times = {k: [] for k in nets}
    for i in range(args.steps + 5):
        b = batch()
        for name, (net, opt, cl) in nets.items():
            t0 = time.perf_counter()
            tiny.prior_step(net, opt, *b, ab, channels_last=cl)
            if i >= 5:  # warm-up: oneDNN picks its kernels on the first calls
                times[name].append(time.perf_counter() - t0)
    ms = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    print(f"tiny prior step, batch {c.batch} x {c.size}^2, channels {c.channels}, "
          f"{torch.get_num_threads()} threads, median of {args.steps}:")  # fmt: skip
    for k, v in ms.items():
        print(f"  {k:9s} {v:6.1f} ms/step  -> {v * c.steps / 1e3:5.0f} s for {c.steps} steps")
    print(f"  ours / baseline {ms['ours'] / ms['baseline']:.2f}")

    if args.photos:
        from mitexture.assets.photos import load_photos

        photos = load_photos(args.photos)
        t0 = time.perf_counter()
        tiny.train_tiny_prior(photos, c, seed=0, progress=False)
        print(f"whole prior on {args.photos.name}: {time.perf_counter() - t0:.0f} s "
              f"({c.steps} steps, photo loading and masks not included)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
