"""Where a PGSD step's time goes at Stable Diffusion scale.

Builds SD-1.5-shaped models with random weights (UNet 860 M, ControlNet 361 M, VAE, CLIP
text encoder; the personalised UNet is a copy), renders a mesh at the model's resolution and
times whole transfer steps (``Trainer.run_step`` on the ``Distiller``, the code
``mitexture transfer`` runs) phase by phase, for several settings in one process so every row shares the same machine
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
    from mitexture.testing.random_sd import (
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


def time_dreambooth(steps: int, device: str, dtype: str) -> None:
    """Seconds per DreamBooth step at SD scale (full-UNet AdamW in float32, batch 1)."""
    import torch

    from mitexture.assets.photos import Photos
    from mitexture.config import PersonalizeConfig
    from mitexture.guidance import dreambooth as db

    models_for, psi = build_models(device, dtype)
    del psi  # the PGSD copy is not needed; training makes its own
    models = models_for(False)
    rng = torch.Generator().manual_seed(0)
    photos = Photos([torch.rand(600, 520, 3, generator=rng).numpy()], [], [])
    cfg = PersonalizeConfig(steps=steps + 1)
    t0 = time.perf_counter()
    db.train_dreambooth(models, photos, cfg, "a photo of sks object", progress=True)
    total = time.perf_counter() - t0
    print(f"dreambooth: {total / cfg.steps:.1f} s/step over {cfg.steps} steps (incl. warm-up)")


def time_encoders(repeats: int = 2) -> None:
    """The VAE's and TAESD's encoders alone at 512 px: forward and backward to the input, in
    float32 / bfloat16 and NCHW / channels_last (the last of ``repeats`` runs)."""
    import torch
    from diffusers import AutoencoderKL, AutoencoderTiny

    from mitexture.guidance.models import latent_dist_encode
    from mitexture.testing.random_sd import tiny_vae_config, vae_config

    for name, cls, cfg in (
        ("vae", AutoencoderKL, vae_config("sd")),
        ("taesd", AutoencoderTiny, tiny_vae_config("sd")),
    ):
        for dt in (torch.float32, torch.bfloat16):
            for cl in (False, True):
                m = cls(**cfg).eval().requires_grad_(False).to(dt)
                if cl:
                    m.to(memory_format=torch.channels_last)
                for _ in range(repeats):
                    x = torch.rand(1, 3, 512, 512, requires_grad=True)
                    t0 = time.perf_counter()
                    xx = (x * 2 - 1).to(dt)
                    if cl:
                        xx = xx.contiguous(memory_format=torch.channels_last)
                    z = latent_dist_encode(m, xx).float()
                    t1 = time.perf_counter()
                    z.sum().backward()
                    t2 = time.perf_counter()
                print(
                    f"{name} {str(dt)[6:]} channels_last={cl}: forward {t1 - t0:.2f} s, "
                    f"backward {t2 - t1:.2f} s",
                    flush=True,
                )
                del m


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
    ap.add_argument(
        "--dreambooth", type=int, default=0, metavar="N", help="instead: time N DreamBooth steps"
    )
    ap.add_argument("--encoders", action="store_true", help="instead: time the encoders alone")
    args = ap.parse_args()
    if args.encoders:
        time_encoders()
        return 0
    if args.dreambooth:
        time_dreambooth(args.dreambooth, args.device, args.dtype)
        return 0

    import numpy as np

    from mitexture.assets.envmap import studio_envmap
    from mitexture.assets.mesh import load_mesh
    from mitexture.config import TransferConfig, load_config
    from mitexture.pipeline.trainer import PhaseTimings
    from mitexture.pipeline.transfer import PHASES, make_distillation
    from mitexture.render.bridge import make_renderer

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
        renderer = make_renderer(
            mesh, studio_envmap(), cfg.render, cfg.envmap, texture_res=cfg.texture.res
        )
        models = models_for(tiny)
        trainer, dist = make_distillation(cfg, renderer, mesh, models, psi, "a photo of sks object")
        trainer.run_step(dist)  # warm-up: kernel compilation, allocator
        trainer.timings = PhaseTimings(PHASES + ("optimizer",))
        t0 = time.perf_counter()
        for _ in range(args.steps):
            trainer.run_step(dist)
        wall = (time.perf_counter() - t0) / args.steps
        sec = {k: v / args.steps for k, v in trainer.timings.seconds.items()}
        total = sum(sec.values())
        other = total - sum(sec[k] for k in DENOISER)
        rows.append((name, wall, sec, other / total))
        print(
            f"{name}: {wall:.1f} s/step, outside the denoisers {100 * other / total:.1f} %",
            flush=True,
        )
        del trainer, dist, renderer
    cols = [*PHASES, "optimizer"]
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
