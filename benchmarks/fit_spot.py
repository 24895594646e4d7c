"""Known-answer fit benchmark on Spot (issue 2's quality bar).

Renders 24 views (256 px) of Spot with its albedo, a striped roughness map and metallic 0
under one normalised envmap, runs ``mitexture fit`` with the default settings, then relights
the fitted maps and the ground truth under another normalised envmap at the 4 standard
(unseen) views and reports the foreground sRGB PSNR, next to the PSNR of the ground truth
re-rendered with new noise (the ceiling) and of the box-filtered ground truth albedo at the
fit's texture size.

    .venv/bin/python benchmarks/fit_spot.py [--steps N] [--set key=value ...] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

EVAL_SPP = 512  # at 64 spp Monte Carlo noise alone caps PSNR near 26-29 dB
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def spot_case(
    work: Path,
    *,
    n_views=24,
    res=256,
    train_env="mud_road_puresky_1k.hdr",
    test_env="studio_small_03_1k.hdr",
    gt_spp=128,
):
    """Write the training views; return (mesh path, envmap paths, gt maps)."""
    from mitexture.assets.envmap import load_envmap, normalize_envmap, save_envmap_exr
    from mitexture.assets.images import load_image
    from mitexture.assets.mesh import load_mesh
    from mitexture.pipeline.synthetic import striped_roughness, write_fit_case

    mesh_path = DATA / "meshes" / "spot" / "spot.obj"
    if not mesh_path.is_file():
        print(f"skipped: {mesh_path} not found")
        sys.exit(0)
    mesh = load_mesh(mesh_path)
    albedo = load_image(DATA / "meshes" / "spot" / "spot_texture.png")[..., :3]
    t = albedo.shape[0]
    gt = {
        "albedo": albedo.astype(np.float32),
        "roughness": striped_roughness(t),
        "metallic": np.zeros((t, t, 1), np.float32),
    }
    envs = {}
    for tag, name in (("train", train_env), ("test", test_env)):
        env = normalize_envmap(load_envmap(DATA / "hdri" / name))
        envs[tag] = work / f"{tag}_{Path(name).stem}.exr"
        save_envmap_exr(envs[tag], env)
    write_fit_case(
        work / "views",
        mesh,
        gt,
        load_envmap(envs["train"]),
        n_views=n_views,
        res=res,
        spp=gt_spp,
        fmt="exr",
    )
    return mesh_path, envs, gt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--work", type=Path)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument(
        "--train-env",
        default="mud_road_puresky_1k.hdr",
        help="envmap of the training views (in shared/data/hdri)",
    )
    ap.add_argument(
        "--test-env", default="studio_small_03_1k.hdr", help="envmap of the relighting evaluation"
    )
    args = ap.parse_args(argv)

    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.mesh import load_mesh
    from mitexture.config import FitConfig, load_config
    from mitexture.pipeline.fit import run_fit
    from mitexture.pipeline.result import load_result
    from mitexture.pipeline.synthetic import relit_psnr
    from mitexture.render.camera import standard_views

    work = args.work or Path(tempfile.mkdtemp(prefix="fit_spot_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mesh_path, envs, gt = spot_case(
        work, n_views=args.views, res=args.res, train_env=args.train_env, test_env=args.test_env
    )
    t_case = time.perf_counter() - t0
    overrides = ([f"optim.steps={args.steps}"] if args.steps else []) + args.set
    cfg = load_config(FitConfig, None, overrides)
    t0 = time.perf_counter()
    metrics = run_fit(
        work / "views", mesh_path, envs["train"], work / "result", cfg, overwrite=True
    )
    t_fit = time.perf_counter() - t0
    loaded = load_result(work / "result")
    mesh, maps = loaded.mesh, loaded.maps()
    cams = list(standard_views(mesh.center, mesh.radius, res=args.res).values())
    test_env = load_envmap(envs["test"])
    train_env = load_envmap(envs["train"])
    mesh0 = load_mesh(mesh_path)
    rows = {
        "fit relit (test envmap, unseen views)": relit_psnr(
            mesh0, gt, maps, test_env, cams, spp=EVAL_SPP
        ),
        "fit, train envmap, unseen views": relit_psnr(
            mesh0, gt, maps, train_env, cams, spp=EVAL_SPP
        ),
        "ground truth re-rendered (ceiling)": relit_psnr(
            mesh0, gt, gt, test_env, cams, spp=EVAL_SPP
        ),
    }
    import torch
    import torch.nn.functional as F

    r = cfg.texture.res
    boxed = {
        k: F.interpolate(torch.from_numpy(v).permute(2, 0, 1)[None], size=(r, r), mode="area")[0]
        .permute(1, 2, 0)
        .numpy()
        for k, v in gt.items()
    }
    rows[f"ground truth box-filtered to {r}"] = relit_psnr(
        mesh0, gt, boxed, test_env, cams, spp=EVAL_SPP
    )
    print(
        f"\nspot fit: {args.views} views {args.res}px, texture {r}, steps {cfg.optim.steps}, "
        f"spp {cfg.render.spp}, batch {cfg.optim.batch}"
    )
    print(
        f"case generation {t_case:.1f} s, fit wall time {t_fit:.1f} s "
        f"({metrics['timings']['ms_per_step']:.0f} ms/step), train PSNR "
        f"{metrics['train_psnr_db']:.2f} dB"
    )
    for k, v in rows.items():
        print(f"  {k:45s} {v:6.2f} dB")
    (work / "bench.json").write_text(
        json.dumps({"rows": rows, "fit_s": t_fit, "metrics": metrics}, indent=2)
    )
    print(f"(work folder: {work})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
