"""The prepared GPU check: ``fit`` and ``transfer`` on CUDA, compared with the CPU.

Run on a machine with an NVIDIA GPU, a CUDA build of torch and Mitsuba's ``cuda_ad_rgb``
variant (``scripts/gpu_check.sh`` sets up nothing; it only runs this file):

1. a short ``fit`` of the demo's procedural vase on the CPU (``llvm_ad_rgb``) and on the GPU
   (``render.variant=cuda_ad_rgb``): the two fitted albedos must agree (the same loss and
   schedule; only the Monte Carlo samples differ between the backends), and the CUDA fit
   must actually reach the photos (its train PSNR near the CPU's);
2. ``transfer`` with the tiny backend and ``--device cuda`` (denoiser on the GPU, renders
   on ``cuda_ad_rgb``);
3. ``transfer`` with the diffusers backend on random tiny SD + ControlNet folders built by
   the tests' builder (``mitexture.testing``), ``--device cuda``.

Each stage prints one line with its result and seconds; the script exits non-zero on the
first failure. At most a few minutes in all. ``--device cpu`` runs the same stages on the
CPU (a dry run of the script itself, here on machines without a GPU).

    python scripts/gpu_check.py [--device cuda|cpu] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FIT_STEPS = 60
TRANSFER = ["--steps", "6", "--res", "64", "--texture-res", "64", "--quiet"]
TRANSFER_SET = ["texture.levels=2", "render.views_res=64", "render.views_spp=4"]


def run_cli(argv: list) -> None:
    from mitexture.cli import main

    code = main([str(a) for a in argv])
    if code != 0:
        raise SystemExit(f"FAILED (exit {code}): mitexture {' '.join(map(str, argv))}")


def sets(*keys: str) -> list[str]:
    return [x for k in keys for x in ("--set", k)]


def stage(name: str, fn) -> None:
    t0 = time.perf_counter()
    detail = fn()
    print(f"[gpu-check] {name}: ok ({time.perf_counter() - t0:.0f} s) {detail or ''}", flush=True)


def check_environment(device: str) -> str:
    import mitsuba as mi
    import torch

    if device == "cpu":
        return "dry run on the CPU"
    if not torch.cuda.is_available():
        raise SystemExit("torch sees no CUDA device (a CPU build of torch?)")
    if "cuda_ad_rgb" not in mi.variants():
        raise SystemExit(f"Mitsuba has no cuda_ad_rgb variant (have {mi.variants()})")
    return f"{torch.cuda.get_device_name(0)}, torch {torch.__version__}, mitsuba {mi.__version__}"


def fit_both(work: Path, device: str) -> str:
    from mitexture.export.textures import read_textures
    from mitexture.testing.procedural import write_sample

    sample = write_sample(work / "sample", n_views=8, res=64, texture_res=64, spp=32)
    base = [
        "fit", "--views", sample["views"], "--mesh", sample["mesh"],
        "--envmap", sample["envmap"], "--steps", FIT_STEPS, "--texture-res", 64, "--quiet",
        *sets("render.views_res=64", "render.views_spp=8"),
    ]  # fmt: skip
    variant = "cuda_ad_rgb" if device == "cuda" else "llvm_ad_rgb"
    run_cli([*base, "--out", work / "fit_cpu"])
    run_cli([*base, "--out", work / "fit_dev", *sets(f"render.variant={variant}")])
    a = read_textures(work / "fit_cpu" / "textures")["albedo"]
    b = read_textures(work / "fit_dev" / "textures")["albedo"]
    gt = sample["maps"]["albedo"]
    diff = float(np.abs(a - b).mean())
    moved = float(np.abs(a - 0.5).mean())
    pa = json.loads((work / "fit_cpu" / "metrics.json").read_text())["train_psnr_db"]
    pb = json.loads((work / "fit_dev" / "metrics.json").read_text())["train_psnr_db"]
    err_a, err_b = float(np.abs(a - gt).mean()), float(np.abs(b - gt).mean())
    line = (
        f"albedo |cpu - {device}| {diff:.4f} (moved {moved:.4f}); train PSNR cpu {pa:.2f} dB, "
        f"{device} {pb:.2f} dB; albedo error vs truth cpu {err_a:.4f}, {device} {err_b:.4f}"
    )
    if not (diff < 0.25 * moved and pb > pa - 1.0):
        raise SystemExit(f"FAILED: the {device} fit differs from the CPU fit: {line}")
    return line


def photos_and_mesh(work: Path) -> tuple[Path, Path]:
    from mitexture.assets.images import save_png
    from mitexture.testing.procedural import procedural_mesh, save_obj

    photos = work / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    h, w = 72, 80
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(3):
        alpha = np.clip(28 - np.hypot(yy - h / 2, xx - w / 2), 0, 1).astype(np.float32)
        stripes = 0.5 + 0.5 * np.sin((xx + yy) / 3.0 + i)
        rgb = np.stack([0.7 * stripes + 0.1, 0.2 + 0 * xx, 0.6 * (1 - stripes) + 0.1], -1)
        save_png(photos / f"{i:02d}.png", np.dstack([rgb, alpha]).astype(np.float32))
    return photos, save_obj(work / "vase.obj", procedural_mesh())


def transfer_tiny(work: Path, device: str) -> str:
    photos, mesh = photos_and_mesh(work)
    out = work / "tiny"
    run_cli(
        [
            "transfer", "--images", photos, "--mesh", mesh, "--out", out, "--device", device,
            *TRANSFER,
            *sets(*TRANSFER_SET, "tiny.size=16", "tiny.channels=[8, 16]", "tiny.steps=20",
                  "tiny.photo_res=40"),
        ]
    )  # fmt: skip
    m = json.loads((out / "metrics.json").read_text())
    return f"{m['timings']['steps']} steps, {m['timings']['ms_per_step']:.0f} ms/step"


def transfer_diffusers(work: Path, device: str) -> str:
    from mitexture.testing.random_sd import save_random_sd

    dirs = save_random_sd(work / "random_sd", "tiny", seed=0)
    photos, mesh = photos_and_mesh(work)
    out = work / "sd"
    run_cli(
        [
            "transfer", "--images", photos, "--mesh", mesh, "--out", out, "--device", device,
            "--model", dirs["model"], "--controlnet", dirs["controlnet"],
            "--personalize-steps", 3, *TRANSFER, *sets(*TRANSFER_SET),
        ]
    )  # fmt: skip
    m = json.loads((out / "metrics.json").read_text())
    return f"{m['timings']['steps']} steps, {m['timings']['ms_per_step']:.0f} ms/step"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    ap.add_argument("--work", help="working folder (default: a temporary one)")
    args = ap.parse_args()
    import os

    os.environ.setdefault("MITEXTURE_CACHE", tempfile.mkdtemp(prefix="gpu_check_cache_"))
    work = Path(args.work or tempfile.mkdtemp(prefix="gpu_check_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stage("environment", lambda: check_environment(args.device))
    stage("fit cpu vs " + args.device, lambda: fit_both(work, args.device))
    stage("transfer tiny on " + args.device, lambda: transfer_tiny(work, args.device))
    stage("transfer diffusers on " + args.device, lambda: transfer_diffusers(work, args.device))
    print(f"[gpu-check] all passed in {time.perf_counter() - t0:.0f} s ({work})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
