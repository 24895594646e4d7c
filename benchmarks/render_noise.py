"""Monte Carlo render noise against texture contrast, at the diffusers backend's resolution.

A distillation render goes to Stable Diffusion's encoder as it is: at a few samples per pixel
its Monte Carlo noise is high-frequency "texture" that the prior reads (the tiny backend
measured that it then saturates the albedo to remove it). This measures, on Spot with its
ground-truth albedo (roughness 0.5, metallic 0) from the transfer's own random training
cameras, at the diffusers default resolution (512 px):

* noise: the RMS over the foreground (pixels fully covered in the reference) and the three
  channels of ``render(spp) - reference``, both sRGB over white exactly as the encoder sees
  them (``srgb_over_white``); the reference is a 256-spp render with other seeds;
* the reference's own noise (two references with different seeds: RMS of their difference
  over sqrt(2)), which the noise column includes in quadrature;
* texture contrast: the standard deviation of the reference's foreground (per channel, RMS
  over the channels), the scale of what the prior should see;
* the per-render cost at each spp: the forward render through the ``dr.wrap`` bridge, and
  forward + backward into the maps, as a distillation step runs them (median of --repeats);
  and the cost of ``render.forward_spp`` = that spp over a --grad-spp render
  (``pipeline.transfer.render_for_prior``: the value of the spp render, the gradient of the
  cheap one), forward + backward.

Envmaps: the transfer's default studio light and HDRIs with strong, small sources from the
shared data (the sun of mud_road_puresky, the softboxes of studio_small_03), each normalised to
mean luminance 1 as the studio light is.

    .venv/bin/python benchmarks/render_noise.py [--spp 1,2,4,8,16,32,64] [--ref-spp 256]
        [--views 3] [--res 512] [--repeats 3] [--envmaps studio,mud_road_puresky_1k.hdr,...]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ENVMAPS = "studio,mud_road_puresky_1k.hdr,studio_small_03_1k.hdr"


def srgb(rgba) -> np.ndarray:
    """(H, W, 4) linear premultiplied render -> (H, W, 3) sRGB over white (the encoder's
    input)."""
    import torch

    from mitexture.guidance.pgsd import srgb_over_white

    with torch.no_grad():
        x = srgb_over_white(torch.as_tensor(np.asarray(rgba, np.float32)))
    return x[0].permute(1, 2, 0).numpy()


def rms(a: np.ndarray, fg: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a[fg] ** 2)))


def contrast(img: np.ndarray, fg: np.ndarray) -> float:
    """Per-channel std over the foreground, RMS over the channels."""
    return float(np.sqrt(np.mean(img[fg].var(axis=0))))


def timed(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(name, env, mesh, maps, args) -> list[dict]:
    import drjit as dr
    import torch

    from mitexture.config import TransferConfig
    from mitexture.pipeline.transfer import render_for_prior, sample_camera
    from mitexture.render.bridge import make_renderer

    cfg = TransferConfig()
    cfg.render.res = args.res
    renderer = make_renderer(mesh, env, cfg.render, cfg.envmap, texture_res=args.texture_res)
    cams = [sample_camera(cfg, mesh, step, args.res)[0] for step in range(args.views)]
    refs, fgs, ref_noise, contrasts = [], [], [], []
    for v, cam in enumerate(cams):
        a = renderer.render_image(maps, cam, spp=args.ref_spp, seed=10_000 + v)
        b = renderer.render_image(maps, cam, spp=args.ref_spp, seed=20_000 + v)
        fg = (a[..., 3] > 0.999) & (b[..., 3] > 0.999)
        sa, sb = srgb(a), srgb(b)
        refs.append(sa)
        fgs.append(fg)
        ref_noise.append(rms(sa - sb, fg) / np.sqrt(2))
        contrasts.append(contrast(sa, fg))
    texture_contrast = float(np.mean(contrasts))
    grad_maps = {k: torch.as_tensor(m).clone().requires_grad_(True) for k, m in maps.items()}
    weights = torch.rand(args.res, args.res, 4, generator=torch.Generator().manual_seed(0))

    rows = []
    for spp in args.spp:
        noise = [
            rms(srgb(renderer.render_image(maps, cam, spp=spp, seed=v * 1000 + spp)) - ref, fg)
            for v, (cam, ref, fg) in enumerate(zip(cams, refs, fgs, strict=True))
        ]

        def forward(spp=spp):
            with torch.no_grad():
                renderer.render(grad_maps, cams[0], spp=spp, seed=7).sum().item()
            dr.sync_thread()

        def forward_backward(spp=spp):
            img = renderer.render(grad_maps, cams[0], spp=spp, seed=7)
            (img * weights).sum().backward()
            dr.sync_thread()
            for m in grad_maps.values():
                m.grad = None

        def split(spp=spp):
            img = render_for_prior(
                renderer, grad_maps, cams[0], spp=args.grad_spp, forward_spp=spp, seed=7
            )
            (img * weights).sum().backward()
            dr.sync_thread()
            for m in grad_maps.values():
                m.grad = None

        row = {
            "envmap": name,
            "spp": spp,
            "noise": float(np.mean(noise)),
            "ref_noise": float(np.mean(ref_noise)),
            "contrast": texture_contrast,
            "forward_s": timed(forward, args.repeats),
            "forward_backward_s": timed(forward_backward, args.repeats),
            "split_s": timed(split, args.repeats) if spp > args.grad_spp else float("nan"),
        }
        row["ratio"] = row["noise"] / row["contrast"]
        rows.append(row)
        print(
            f"{name} {spp:4d} spp: noise {row['noise']:.4f} (contrast {texture_contrast:.4f}, "
            f"ratio {row['ratio']:.2f}), forward {row['forward_s'] * 1e3:.0f} ms, "
            f"forward + backward {row['forward_backward_s'] * 1e3:.0f} ms, "
            f"split {row['split_s'] * 1e3:.0f} ms",
            flush=True,
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", default="1,2,4,8,16,32,64", help="comma-separated spp to measure")
    ap.add_argument("--ref-spp", type=int, default=256)
    ap.add_argument("--views", type=int, default=3, help="training cameras per envmap")
    ap.add_argument("--res", type=int, default=512, help="render size (diffusers default 512)")
    ap.add_argument("--texture-res", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3, help="timed renders per spp (median)")
    ap.add_argument(
        "--grad-spp", type=int, default=2, help="spp of the gradient's render in the split cost"
    )
    ap.add_argument("--envmaps", default=ENVMAPS, help="studio and/or files in shared/data/hdri")
    ap.add_argument("--threads", type=int, default=0, help="Dr.Jit + torch threads (0 = all)")
    args = ap.parse_args(argv)
    args.spp = [int(s) for s in args.spp.split(",") if s]

    mesh_path = DATA / "meshes" / "spot" / "spot.obj"
    if not mesh_path.is_file():
        print(f"skipped: {mesh_path} not found (the shared data is not beside the checkout)")
        return 0

    from mitexture.assets.envmap import load_envmap, normalize_envmap, studio_envmap
    from mitexture.assets.images import load_image
    from mitexture.assets.mesh import load_mesh
    from mitexture.render import init as render_init

    render_init("llvm_ad_rgb", args.threads)
    mesh = load_mesh(mesh_path)
    albedo = load_image(DATA / "meshes" / "spot" / "spot_texture.png")[..., :3]
    if albedo.shape[0] != args.texture_res:
        import torch
        import torch.nn.functional as F

        t = torch.from_numpy(np.ascontiguousarray(albedo.transpose(2, 0, 1)))[None]
        t = F.interpolate(t, (args.texture_res,) * 2, mode="bilinear", antialias=True)
        albedo = t[0].permute(1, 2, 0).numpy()
    r = args.texture_res
    maps = {
        "albedo": np.ascontiguousarray(albedo, np.float32),
        "roughness": np.full((r, r, 1), 0.5, np.float32),
        "metallic": np.zeros((r, r, 1), np.float32),
    }
    rows = []
    for name in [e for e in args.envmaps.split(",") if e]:
        if name == "studio":
            env = studio_envmap()
        else:
            path = DATA / "hdri" / name
            if not path.is_file():
                print(f"skipped envmap {name}: {path} not found")
                continue
            env = normalize_envmap(load_envmap(path))
        rows += measure(Path(name).stem, env, mesh, maps, args)

    print(
        f"\n{args.res} px, Spot, {args.views} training cameras, reference {args.ref_spp} spp; "
        "sRGB over white, foreground only\n"
    )
    print(
        "| envmap | spp | noise RMS | noise / contrast | texture contrast | reference noise | "
        f"forward ms | forward + backward ms | value at spp, gradient at {args.grad_spp} spp ms |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r_ in rows:
        split = "" if np.isnan(r_["split_s"]) else f"{r_['split_s'] * 1e3:.0f}"
        print(
            f"| {r_['envmap']} | {r_['spp']} | {r_['noise']:.4f} | {r_['ratio']:.2f} | "
            f"{r_['contrast']:.4f} | {r_['ref_noise']:.4f} | {r_['forward_s'] * 1e3:.0f} | "
            f"{r_['forward_backward_s'] * 1e3:.0f} | {split} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
