"""The fit on Spot: one cell of ``fit_grid.py``, on ground truth the fit did not make.

Spot with its own albedo, the uv-striped roughness (0.25 / 0.80) and metallic 0, rendered by
``ground_truth.py`` (Mitsuba's ``path`` integrator with one bounce of interreflection, smooth
normals, 256 spp, exposed envmaps, 8-bit views with alpha) under st_fagans_interior and relit
under mud_road_puresky at 4 unseen views: the held-out protocol's own example case
(``../shared/protocol/README.md``), so its numbers compare with ``make_fit_case.py`` /
``score_fit.py``. Prints relit and train PSNR, roughness MAE, metallic, fit wall time, the
noise floor and the 512^2 / 1024^2 ceilings; ``fit_grid.py`` does the work.

    .venv/bin/python benchmarks/fit_spot.py [--steps N] [--set key=value ...]
        [--train-env st_fagans] [--test-env mud_road] [--out spot.json] [--inverse-crime]

``--inverse-crime`` runs fit_grid's sanity row for the same cell instead. ``spot_case`` below
is the previous benchmark's case (ground truth by the project's own Renderer at max_depth 2,
the fit's texture resolution: an inverse crime), kept for ``hashgrid.py``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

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
    """The previous, inverse-crime case (mitexture's own Renderer made it): write the training
    views; return (mesh path, envmap paths, gt maps)."""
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
    ap.add_argument(
        "--train-env", default="st_fagans", help="fit_grid key or shared/data/hdri file"
    )
    ap.add_argument("--test-env", default="mud_road", help="the relighting envmap")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--cases", type=Path)
    ap.add_argument("--inverse-crime", action="store_true", help="sanity only (old ground truth)")
    args = ap.parse_args(argv)
    import fit_grid

    cmd = ["--meshes", "spot", "--envs", args.train_env, "--relight-env", args.test_env]
    cmd += [f"--steps={args.steps}"] if args.steps else []
    cmd += [x for s in args.set for x in ("--set", s)]
    for flag, value in (("--out", args.out), ("--work", args.work), ("--cases", args.cases)):
        cmd += [flag, str(value)] if value else []
    cmd += ["--inverse-crime"] if args.inverse_crime else []
    return fit_grid.main(cmd)


if __name__ == "__main__":
    sys.exit(main())
