"""The known-answer fit under real light: meshes x training envmaps, relit under another.

For each mesh (spot with its own albedo; animal and evo_bowl with spot's albedo image laid on
their own uv atlas: a known texture with sharp detail) and each training envmap (the soft
sky, two with strong sources, and an outdoor sky with a real sun's proportions), renders 24 views (256 px, 128 spp) of the ground-truth
maps (that albedo, a striped roughness 0.25 / 0.8, metallic 0) under the normalised envmap,
runs ``fit`` with the given settings (the defaults unless --set), then measures foreground
sRGB PSNR at 512 spp against the ground truth:

* relit: the 4 standard views (unseen) under a different envmap (the relight column);
* train: 4 of the training cameras under the training envmap (how well the fit explains
  its own photos, without the 16-spp noise of metrics.json's train PSNR);
* ceiling: the ground truth box-filtered to the fit's texture resolution, relit (what a
  perfect fit at that resolution would score; the measurement's own noise included).

    .venv/bin/python benchmarks/fit_grid.py [--meshes spot,animal,evo_bowl]
        [--envs mud_road,st_fagans,warehouse,sun] [--set key=value ...] [--work DIR] [--tag T]

Skips with a message when ../shared/data is absent. Writes WORK/grid_<tag>.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

EVAL_SPP = 512
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MESHES = {
    "spot": "meshes/spot/spot.obj",
    "animal": "meshes/animal/animal.obj",
    "evo_bowl": "meshes/evo_bowl/evo_bowl.gltf",
}
ENVS = {  # training envmap -> the one it is relit under
    "mud_road": ("mud_road_puresky_1k.hdr", "studio_small_03_1k.hdr"),
    "st_fagans": ("st_fagans_interior_1k.hdr", "mud_road_puresky_1k.hdr"),
    "warehouse": ("empty_warehouse_01_1k.hdr", "studio_small_03_1k.hdr"),
    "sun": ("sun", "mud_road_puresky_1k.hdr"),
}
SUN = "sun"
"""The outdoor case with a sun: the procedural sky with a real sun's proportions (a disc of
0.5 degrees radius holding about 8x the sky's irradiance), made here, not read."""


def load_env(name: str) -> np.ndarray:
    """A training or relighting envmap by file name (``SUN``: the procedural sun sky)."""
    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.sky import procedural_sky

    if name == SUN:
        return procedural_sky(1024, sun_radiance=4.0e4, sun_radius_deg=0.5)
    return load_envmap(DATA / "hdri" / name)


def ground_truth(t: int = 1024) -> dict:
    from mitexture.assets.images import load_image
    from mitexture.pipeline.synthetic import striped_roughness

    albedo = load_image(DATA / "meshes" / "spot" / "spot_texture.png")[..., :3]
    assert albedo.shape[0] == t
    return {
        "albedo": albedo.astype(np.float32),
        "roughness": striped_roughness(t),
        "metallic": np.zeros((t, t, 1), np.float32),
    }


def box(maps: dict, r: int) -> dict:
    import torch
    import torch.nn.functional as F

    out = {}
    for k, v in maps.items():
        x = torch.from_numpy(v).permute(2, 0, 1)[None]
        out[k] = F.interpolate(x, size=(r, r), mode="area")[0].permute(1, 2, 0).numpy()
    return out


def run_cell(work: Path, mesh_name: str, env_name: str, overrides: list[str]) -> dict:
    from mitexture.assets.envmap import load_envmap, normalize_envmap, save_envmap_exr
    from mitexture.assets.mesh import load_mesh
    from mitexture.assets.views import load_views
    from mitexture.config import FitConfig, load_config
    from mitexture.pipeline.fit import run_fit
    from mitexture.pipeline.result import load_result
    from mitexture.pipeline.synthetic import relit_psnr, write_fit_case
    from mitexture.render.camera import Camera, standard_views

    cell = work / f"{mesh_name}__{env_name}"
    cell.mkdir(parents=True, exist_ok=True)
    mesh_path = DATA / MESHES[mesh_name]
    mesh = load_mesh(mesh_path)
    gt = ground_truth()
    train_name, test_name = ENVS[env_name]
    envs = {}
    for tag, name in (("train", train_name), ("test", test_name)):
        envs[tag] = cell / f"{tag}.exr"
        if not envs[tag].is_file():
            save_envmap_exr(envs[tag], normalize_envmap(load_env(name)))
    views = cell / "views"
    if not (views / "transforms.json").is_file():
        write_fit_case(views, mesh, gt, load_envmap(envs["train"]), n_views=24, res=256, spp=128)
    cfg = load_config(FitConfig, None, overrides)
    t0 = time.perf_counter()
    metrics = run_fit(
        views, mesh_path, envs["train"], cell / "result", cfg, overwrite=True, progress=False
    )
    fit_s = time.perf_counter() - t0
    maps = load_result(cell / "result").maps()
    test_env, train_env = load_envmap(envs["test"]), load_envmap(envs["train"])
    unseen = list(standard_views(mesh.center, mesh.radius, res=256).values())
    v = load_views(views)
    picks = np.linspace(0, len(v.to_world) - 1, 4).astype(int)
    train_cams = [Camera(v.to_world[i], v.fov_x_deg, 256, 256) for i in picks]
    ceiling_maps = box(gt, cfg.texture.res)
    return {
        "mesh": mesh_name,
        "env": env_name,
        "relit_db": relit_psnr(mesh, gt, maps, test_env, unseen, spp=EVAL_SPP),
        "train_db": relit_psnr(mesh, gt, maps, train_env, train_cams, spp=EVAL_SPP),
        "ceiling_db": relit_psnr(mesh, gt, ceiling_maps, test_env, unseen, spp=EVAL_SPP),
        "fit_s": fit_s,
        "ms_per_step": metrics["timings"]["ms_per_step"],
        "detail_skip": metrics.get("detail_skip"),
        "texel_lod": metrics.get("texel_lod"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", default="spot,animal,evo_bowl")
    ap.add_argument("--envs", default="mud_road,st_fagans,warehouse,sun")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--work", type=Path)
    ap.add_argument("--tag", default="run")
    args = ap.parse_args(argv)
    if not (DATA / "meshes").is_dir():
        print(f"skipped: {DATA} not found (the shared benchmark data)")
        return 0
    work = args.work or Path(tempfile.mkdtemp(prefix="fit_grid_"))
    rows = []
    for m in args.meshes.split(","):
        for e in args.envs.split(","):
            row = run_cell(work, m, e, args.set)
            rows.append(row)
            print(
                f"{m:9s} {e:10s} relit {row['relit_db']:6.2f} dB  train {row['train_db']:6.2f} dB"
                f"  ceiling {row['ceiling_db']:6.2f} dB  fit {row['fit_s']:5.0f} s "
                f"({row['ms_per_step']:.0f} ms/step)  detail_skip {row['detail_skip']}"
                f" (mip level {row['texel_lod']:.2f})",
                flush=True,
            )
    print(f"\nmean relit {np.mean([r['relit_db'] for r in rows]):.2f} dB over {len(rows)} cells")
    (work / f"grid_{args.tag}.json").write_text(
        json.dumps({"set": args.set, "rows": rows}, indent=2)
    )
    print(f"(work folder: {work})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
