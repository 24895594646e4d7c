"""Bitmap pyramid versus hash-grid field on the Spot known-answer fit (issue 3).

Part 1 (``--part sizes``): both parameterisations at texture sizes 512, 1024 and 2048 on the
24-view case of ``fit_spot.py``: relit PSNR (unseen views, other envmap), fit wall time,
time per step and its breakdown, and peak memory (each fit runs in its own process, so
``ru_maxrss`` is that fit's own peak).

Part 2 (``--part fewviews``): 6 training views instead of 24, both parameterisations at 1024:
relit PSNR and the smoothness of the albedo (mean absolute difference between neighbouring
chart texels; the ground truth's own value is printed for reference).

    .venv/bin/python benchmarks/hashgrid.py [--part sizes|fewviews|all] [--steps N]
        [--sizes 512,1024,2048] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fit_spot import DATA, EVAL_SPP, spot_case  # noqa: E402


def child(args) -> int:
    """One fit in this process; prints one JSON line."""
    import resource
    import time

    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.mesh import load_mesh
    from mitexture.config import FitConfig, load_config
    from mitexture.pipeline.fit import run_fit
    from mitexture.pipeline.result import load_result
    from mitexture.pipeline.synthetic import relit_psnr
    from mitexture.render.camera import standard_views
    from mitexture.texture.dilate import texel_coverage_from_uv
    from mitexture.texture.hashgrid import field_smoothness

    case = json.loads(Path(args.case).read_text())
    cfg = load_config(
        FitConfig,
        None,
        [f"texture.kind={args.kind}", f"texture.res={args.size}", f"optim.steps={args.steps}"],
    )
    out = Path(args.out)
    t0 = time.perf_counter()
    metrics = run_fit(case["views"], case["mesh"], case["train"], out, cfg, overwrite=True)
    fit_s = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    loaded = load_result(out)
    mesh, maps = loaded.mesh, loaded.maps()
    gt = {k: np.load(case["gt"])[k] for k in ("albedo", "roughness", "metallic")}
    cams = list(standard_views(mesh.center, mesh.radius, res=256).values())
    mesh0 = load_mesh(case["mesh"])
    relit = relit_psnr(mesh0, gt, maps, load_envmap(case["test"]), cams, spp=EVAL_SPP)
    cov = texel_coverage_from_uv(mesh0, args.size)
    t = metrics["timings"]
    print(
        json.dumps(
            {
                "kind": args.kind,
                "size": args.size,
                "views": case["n_views"],
                "relit_db": relit,
                "fit_s": fit_s,
                "ms_per_step": t["ms_per_step"],
                "texture_ms": 1000 * t["texture_s"] / t["steps"],
                "render_ms": 1000 * t["render_s"] / t["steps"],
                "backward_ms": 1000 * t["backward_s"] / t["steps"],
                "optimizer_ms": 1000 * t["optimizer_s"] / t["steps"],
                "peak_rss_mb": rss,
                "albedo_tv": field_smoothness(maps["albedo"], cov),
            }
        )
    )
    return 0


def make_case(work: Path, n_views: int) -> Path:
    """Write a Spot case with ``n_views`` training views; return its description file."""
    folder = work / f"case_{n_views}"
    desc = folder / "case.json"
    if desc.is_file():
        return desc
    folder.mkdir(parents=True, exist_ok=True)
    mesh_path, envs, gt = spot_case(folder, n_views=n_views)
    np.savez(folder / "gt.npz", **gt)
    desc.write_text(
        json.dumps(
            {
                "views": str(folder / "views"),
                "mesh": str(mesh_path),
                "train": str(envs["train"]),
                "test": str(envs["test"]),
                "gt": str(folder / "gt.npz"),
                "n_views": n_views,
            }
        )
    )
    return desc


def run(case: Path, kind: str, size: int, steps: int, work: Path) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--case",
        str(case),
        "--kind",
        kind,
        "--size",
        str(size),
        "--steps",
        str(steps),
        "--out",
        str(work / f"{case.parent.name}_{kind}_{size}"),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{kind} {size} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def gt_smoothness(case: Path, size: int) -> float:
    import torch
    import torch.nn.functional as F

    from mitexture.assets.mesh import load_mesh
    from mitexture.texture.dilate import texel_coverage_from_uv
    from mitexture.texture.hashgrid import field_smoothness

    d = json.loads(case.read_text())
    alb = torch.from_numpy(np.load(d["gt"])["albedo"]).permute(2, 0, 1)[None]
    alb = F.interpolate(alb, size=(size, size), mode="area")[0].permute(1, 2, 0).numpy()
    return field_smoothness(alb, texel_coverage_from_uv(load_mesh(d["mesh"]), size))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=["sizes", "fewviews", "all"], default="all")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--sizes", default="512,1024,2048")
    ap.add_argument("--kinds", default="bitmap,hashgrid")
    ap.add_argument("--work", type=Path)
    # internal: one fit per process
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--kind", help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args)
    if not (DATA / "meshes" / "spot" / "spot.obj").is_file():
        print("skipped: shared data (spot) not found")
        return 0
    work = args.work or Path(tempfile.mkdtemp(prefix="hashgrid_bench_"))
    kinds = args.kinds.split(",")
    rows = []
    if args.part in ("sizes", "all"):
        case = make_case(work, 24)
        print(f"\n24 views, {args.steps} steps, relit under studio_small_03 at 4 unseen views")
        print(
            f"{'kind':9s} {'size':>5s} {'relit dB':>9s} {'fit s':>7s} {'ms/step':>8s} "
            f"{'texture':>8s} {'render':>7s} {'backward':>9s} {'adam':>6s} {'peak MB':>8s}"
        )
        for size in (int(s) for s in args.sizes.split(",")):
            for kind in kinds:
                r = run(case, kind, size, args.steps, work)
                rows.append(r)
                print(
                    f"{kind:9s} {size:5d} {r['relit_db']:9.2f} {r['fit_s']:7.0f} "
                    f"{r['ms_per_step']:8.0f} {r['texture_ms']:8.0f} {r['render_ms']:7.0f} "
                    f"{r['backward_ms']:9.0f} {r['optimizer_ms']:6.0f} {r['peak_rss_mb']:8.0f}",
                    flush=True,
                )
    if args.part in ("fewviews", "all"):
        case = make_case(work, 6)
        print(f"\n6 views, texture 1024, {args.steps} steps")
        print(f"{'kind':9s} {'relit dB':>9s} {'albedo TV':>10s}")
        for kind in kinds:
            r = run(case, kind, 1024, args.steps, work)
            rows.append(r)
            print(f"{kind:9s} {r['relit_db']:9.2f} {r['albedo_tv']:10.4f}", flush=True)
        print(f"{'truth':9s} {'':9s} {gt_smoothness(case, 1024):10.4f}")
    (work / "hashgrid_bench.json").write_text(json.dumps(rows, indent=2))
    print(f"(work folder: {work})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
