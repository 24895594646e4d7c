"""Where a PGSD step's time goes at Stable Diffusion scale.

Builds SD-1.5-shaped models with random weights (UNet 860 M, ControlNet 361 M, VAE, CLIP
text encoder; the personalised UNet is a copy), renders a mesh at the model's resolution and
times whole transfer steps (``Distiller.run_step``, the code ``mitexture transfer`` runs)
phase by phase, for several settings in one process so every row shares the same machine
state. The share of a step spent outside the denoisers (render, geometry condition, VAE
encode, backward through the encoder and the renderer, optimiser) is the number to watch.

    .venv/bin/python benchmarks/pgsd_step.py [--steps 2] [--variants vae,taesd,...]
        [--mesh PATH] [--device cpu|cuda] [--dtype float32|bfloat16|float16]
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DENOISER = ("controlnet", "eps_psi", "eps_phi", "rho")

VARIANTS = {
    # name: (config overrides, whether TAESD replaces the VAE encoder)
    "vae": ([], False),
    "taesd": ([], True),
    "taesd_render256": (["render.res=256"], True),
    "vae_cfg7.5": (["guidance.cfg=7.5"], False),
}


def build_models(device: str, dtype: str, channels_last: bool = False):
    import torch

    from mitexture.guidance.models import DiffusionModels
    from mitexture.guidance.random_models import (
        build_random_controlnet,
        build_random_sd,
        build_random_tiny_vae,
    )

    dt = getattr(torch, dtype)
    t0 = time.perf_counter()
    parts = build_random_sd("sd", seed=0)
    cn = build_random_controlnet(parts["unet"], "sd", seed=0)
    taesd = build_random_tiny_vae("sd", seed=0)
    for m in (parts["text_encoder"], parts["vae"], parts["unet"], cn, taesd):
        m.to(device, dt).eval().requires_grad_(False)
    if channels_last:
        for m in (parts["vae"], parts["unet"], cn, taesd):
            m.to(memory_format=torch.channels_last)
    psi = copy.deepcopy(parts["unet"])
    print(f"built SD-shaped random models in {time.perf_counter() - t0:.0f} s", flush=True)

    def models(tiny_vae: bool):
        return DiffusionModels(
            tokenizer=parts["tokenizer"],
            text_encoder=parts["text_encoder"],
            vae=taesd if tiny_vae else parts["vae"],
            unet=parts["unet"],
            scheduler=parts["scheduler"],
            controlnet=cn,
            model_path=Path("random-sd"),
            controlnet_path=Path("random-controlnet"),
            model_key="random",
            device=torch.device(device),
            dtype=dt,
            channels_last=channels_last,
        )

    return models, psi


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--steps", type=int, default=2, help="timed steps per variant (after 1 warm-up)"
    )
    ap.add_argument("--variants", default="vae,taesd,taesd_render256")
    ap.add_argument("--mesh", default=str(DATA / "meshes" / "spot" / "spot.obj"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--texture-res", type=int, default=1024)
    ap.add_argument(
        "--channels-last", action="store_true", help="channels_last denoisers and encoder"
    )
    args = ap.parse_args()

    import numpy as np

    from mitexture.assets.envmap import studio_envmap
    from mitexture.assets.mesh import load_mesh
    from mitexture.config import TransferConfig, load_config
    from mitexture.pipeline.transfer import PHASES, Distiller
    from mitexture.render.bridge import Renderer

    if not Path(args.mesh).is_file():
        print(f"skipped: {args.mesh} not found")
        return 0
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        print(f"unknown variants {unknown}; have {list(VARIANTS)}", file=sys.stderr)
        return 2
    mesh = load_mesh(args.mesh)
    models_for, psi = build_models(args.device, args.dtype, args.channels_last)
    print(f"device {args.device}, {args.dtype}, channels_last={args.channels_last}")
    variant = "cuda_ad_rgb" if args.device.startswith("cuda") else "llvm_ad_rgb"
    rows = []
    for name in names:
        overrides, tiny = VARIANTS[name]
        cfg = load_config(
            TransferConfig,
            overrides=[
                f"texture.res={args.texture_res}",
                f"optim.steps={args.steps + 1}",
                f"render.variant={variant}",
                *overrides,
            ],
        )
        renderer = Renderer(mesh, studio_envmap(), texture_res=cfg.texture.res, variant=variant)
        models = models_for(tiny)
        dist = Distiller(cfg, renderer, mesh, models, psi, "a photo of sks object")
        dist.run_step()  # warm-up: kernel compilation, allocator
        from mitexture.pipeline.transfer import StepTimings

        dist.timings = StepTimings()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            dist.run_step()
        wall = (time.perf_counter() - t0) / args.steps
        sec = {k: v / args.steps for k, v in dist.timings.seconds.items()}
        total = sum(sec.values())
        other = total - sum(sec[k] for k in DENOISER)
        rows.append((name, wall, sec, other / total))
        print(
            f"{name}: {wall:.1f} s/step, outside the denoisers {100 * other / total:.1f} %",
            flush=True,
        )
        del dist, renderer
    cols = [p for p in PHASES]
    print()
    print("| variant | s/step | " + " | ".join(cols) + " | outside denoisers |")
    print("|---|---|" + "---|" * len(cols) + "---|")
    for name, wall, sec, share in rows:
        cells = " | ".join(f"{sec[c]:.2f}" for c in cols)
        print(f"| {name} | {wall:.1f} | {cells} | {100 * share:.1f} % |")
    _ = np
    return 0


if __name__ == "__main__":
    sys.exit(main())
