"""The fit on ground truth it did not make: meshes x training envmaps, relit under another.

Each cell is a case made the way photos are made (``ground_truth.py``: Mitsuba's ``path``
integrator with interreflection, the mesh's smooth normals, 256 spp, the albedo at its own
resolution, a uv-striped roughness 0.25 / 0.80, metallic 0, every envmap exposed as a camera
would, 8-bit sRGB views with alpha); ``mitexture fit`` runs on its views and exposed envmap
in a process of its own (``--set`` / ``--steps`` passed to it), and its ``model.glb`` is
relit by that same independent renderer:

* relit: 4 unseen views under the relight envmap (foreground PSNR, sRGB over white);
* train: 4 of the 24 training cameras under the training envmap, against the 8-bit views;
* roughness MAE over the uv charts against the stripes, and a constant map's (the fit's
  median); the mean metallic;
* the case's noise floor (its ground truth re-rendered with other seeds), a mean-albedo
  baseline and the ceilings (the ground-truth maps area-averaged to 512^2 / 1024^2 texels).

Meshes: spot (its own 1024^2 albedo), animal (its uvs tile, so the case cuts its own atlas
and gives the fit that mesh as an OBJ) and evo_bowl (no texture: a procedural 2048^2 albedo
with detail finer than 1024^2 texels, painted in its uv space). Training envmaps: st_fagans
(window-lit interior), warehouse (ceiling lamps), studio (small studio lights), sun
(mud_road_puresky with a 0.5-degree sun disc holding 70 % of the power, added here: the 1k
file's sky has no sun left), mud_road (the plain soft sky); each relit under another
(``RELIGHT``, or ``--relight-env`` for every cell).

    .venv/bin/python benchmarks/fit_grid.py [--meshes spot,animal,evo_bowl]
        [--envs st_fagans,warehouse,studio,sun] [--relight-env NAME] [--steps N]
        [--set key=value ...] [--out results.json] [--cases DIR] [--work DIR]
    .venv/bin/python benchmarks/fit_grid.py --inverse-crime ...   # the old sanity numbers

Cases are cached in ``--cases`` (default ``benchmarks/results/cases``, not committed), keyed
by their inputs: the first run renders them (several minutes a cell), later runs only fit
and score. ``--inverse-crime`` runs the previous benchmark instead, whose ground truth is
rendered by the project's own Renderer at max_depth 2 and the fit's texture resolution: a
sanity check only, labelled so. Skips with a message when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ground_truth as gt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CASES = ROOT / "benchmarks" / "results" / "cases"
MESHES = {  # name -> (mesh file, albedo: an image file or procedural:RES:SEED)
    "spot": ("meshes/spot/spot.obj", "meshes/spot/spot_texture.png"),
    "animal": ("meshes/animal/animal.obj", "procedural:2048:1"),
    "evo_bowl": ("meshes/evo_bowl/evo_bowl.gltf", "procedural:2048:2"),
}
ENVS = {
    "st_fagans": "st_fagans_interior_1k.hdr",
    "warehouse": "empty_warehouse_01_1k.hdr",
    "studio": "studio_small_03_1k.hdr",
    "mud_road": "mud_road_puresky_1k.hdr",
    "sun": "mud_road_puresky_1k.hdr+sun",
}
RELIGHT = {  # training envmap -> the one its unseen views are relit under
    "st_fagans": "mud_road",
    "warehouse": "studio",
    "studio": "st_fagans",
    "sun": "warehouse",
    "mud_road": "studio",
}


def env_file(name: str, cases: Path) -> Path:
    """An envmap by key (``ENVS``) or file name in shared/data/hdri; ``+sun`` ones are made
    once into ``cases/envs`` (deterministic, so the case keys stay put)."""
    spec = ENVS.get(name, name)
    if not spec.endswith("+sun"):
        path = DATA / "hdri" / spec
        if not path.is_file():
            raise SystemExit(f"unknown envmap {name!r} (keys: {', '.join(ENVS)}; or a file "
                             f"in {DATA / 'hdri'})")  # fmt: skip
        return path
    out = cases / "envs" / (Path(spec[: -len("+sun")]).stem + "_sun.exr")
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(f".{os.getpid()}.exr")
        gt.save_exr(tmp, gt.add_sun(gt.load_envmap(DATA / "hdri" / spec[: -len("+sun")])))
        tmp.rename(out)
    return out


def run_fit(case: Path, mesh: Path, out: Path, overrides: list[str]) -> tuple[dict, float]:
    """``mitexture fit`` on the case in a process of its own; (metrics.json, wall seconds)."""
    cmd = [sys.executable, "-m", "mitexture", "fit", "--views", str(case / "views"),
           "--mesh", str(mesh), "--envmap", str(case / "train_envmap.exr"), "--out", str(out),
           "--overwrite", "--quiet"]  # fmt: skip
    for o in overrides:
        cmd += ["--set", o]
    path = [str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(path))
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    (out.parent / "fit.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr).strip().splitlines()[-5:]
        raise SystemExit(f"fit failed ({out.parent / 'fit.log'}):\n" + "\n".join(tail))
    return json.loads((out / "metrics.json").read_text()), wall


def run_cell(mesh_name: str, env_name: str, relight: str, args) -> dict:
    """Case (cached), fit, score: one row."""
    mesh_rel, albedo = MESHES[mesh_name]
    mesh_path = DATA / mesh_rel
    albedo = albedo if albedo.startswith("procedural") else str(DATA / albedo)
    name = f"{mesh_name}__{env_name}__{relight}"
    case = gt.ensure_case(args.cases, name, mesh_path, albedo, env_file(env_name, args.cases),
                          env_file(relight, args.cases), max_depth=args.gt_depth,
                          spp=args.gt_spp)  # fmt: skip
    info = json.loads((case / "case.json").read_text())
    fit_mesh = case / info["fit_mesh"] if info["fit_mesh"] else mesh_path
    overrides = ([f"optim.steps={args.steps}"] if args.steps else []) + args.set
    metrics, fit_s = run_fit(case, fit_mesh, args.work / name / "result", overrides)
    t0 = time.perf_counter()
    score = gt.score_result(case, args.work / name / "result", mesh=mesh_path,
                            sheet=args.work / name / "relit.png")  # fmt: skip
    db = info["db"]
    return {
        "kind": "ground truth by path tracing",
        "mesh": mesh_name,
        "env": env_name,
        "relight": relight,
        **score,
        "noise_floor_db": db["noise_floor"],
        "mean_albedo_db": db["mean_albedo"],
        "ceiling_512_db": db["ceiling_512"],
        "ceiling_1024_db": db["ceiling_1024"],
        "below_ceiling_1024_db": db["ceiling_1024"] - score["relit_db"],
        "fit_s": fit_s,
        "optimize_s": metrics["timings"].get("optimize_s"),
        "export_s": metrics["timings"].get("export_s"),
        "ms_per_step": metrics["timings"]["ms_per_step"],
        "steps": metrics["timings"].get("steps"),
        "detail_skip": metrics.get("detail_skip"),
        "texel_lod": metrics.get("texel_lod"),
        "fit_train_psnr_db": metrics.get("train_psnr_db"),
        "clipped_fraction": info["clipped_fraction"],
        "score_s": time.perf_counter() - t0,
        "case": str(case),
    }


# --------------------------------------------------------------- the old benchmark (sanity)
EVAL_SPP = 512


def _inverse_crime_env(name: str, cases: Path) -> np.ndarray:
    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.sky import procedural_sky

    if name == "procedural_sun":
        return procedural_sky(1024, sun_radiance=4.0e4, sun_radius_deg=0.5)
    return load_envmap(env_file(name, cases))


def run_cell_inverse_crime(mesh_name: str, env_name: str, relight: str, args) -> dict:
    """The previous benchmark, kept as a sanity check: ground truth rendered by mitexture's
    own Renderer (max_depth 2, the fit's texture resolution, normalised envmaps, EXR views),
    spot's albedo on every mesh's atlas, relit at the 4 standard views (512 spp)."""
    from mitexture.assets.envmap import load_envmap, normalize_envmap, save_envmap_exr
    from mitexture.assets.images import load_image
    from mitexture.assets.mesh import load_mesh
    from mitexture.assets.views import load_views
    from mitexture.config import FitConfig, load_config
    from mitexture.pipeline.fit import run_fit as fit
    from mitexture.pipeline.result import load_result
    from mitexture.pipeline.synthetic import relit_psnr, striped_roughness, write_fit_case
    from mitexture.render.camera import Camera, standard_views

    cell = args.work / f"inverse_crime__{mesh_name}__{env_name}__{relight}"
    cell.mkdir(parents=True, exist_ok=True)
    mesh_path = DATA / MESHES[mesh_name][0]
    mesh = load_mesh(mesh_path)
    albedo = load_image(DATA / "meshes" / "spot" / "spot_texture.png")[..., :3]
    t = albedo.shape[0]
    truth = {"albedo": albedo.astype(np.float32), "roughness": striped_roughness(t),
             "metallic": np.zeros((t, t, 1), np.float32)}  # fmt: skip
    envs = {}
    for tag, name in (("train", env_name), ("test", relight)):
        envs[tag] = cell / f"{tag}.exr"
        if not envs[tag].is_file():
            save_envmap_exr(envs[tag], normalize_envmap(_inverse_crime_env(name, args.cases)))
    views = cell / "views"
    if not (views / "transforms.json").is_file():
        write_fit_case(views, mesh, truth, load_envmap(envs["train"]), n_views=24, res=256,
                       spp=128)  # fmt: skip
    overrides = ([f"optim.steps={args.steps}"] if args.steps else []) + args.set
    cfg = load_config(FitConfig, None, overrides)
    t0 = time.perf_counter()
    metrics = fit(views, mesh_path, envs["train"], cell / "result", cfg, overwrite=True,
                  progress=False)  # fmt: skip
    fit_s = time.perf_counter() - t0
    maps = load_result(cell / "result").maps()
    test_env, train_env = load_envmap(envs["test"]), load_envmap(envs["train"])
    unseen = list(standard_views(mesh.center, mesh.radius, res=256).values())
    v = load_views(views)
    picks = np.linspace(0, len(v.to_world) - 1, 4).astype(int)
    train_cams = [Camera(v.to_world[i], v.fov_x_deg, 256, 256) for i in picks]
    ceiling = {k: gt.area_resize(a, cfg.texture.res) for k, a in truth.items()}
    return {
        "kind": "sanity (inverse crime)",
        "mesh": mesh_name,
        "env": env_name,
        "relight": relight,
        "relit_db": relit_psnr(mesh, truth, maps, test_env, unseen, spp=EVAL_SPP),
        "train_db": relit_psnr(mesh, truth, maps, train_env, train_cams, spp=EVAL_SPP),
        "ceiling_1024_db": relit_psnr(mesh, truth, ceiling, test_env, unseen, spp=EVAL_SPP),
        "fit_s": fit_s,
        "ms_per_step": metrics["timings"]["ms_per_step"],
        "detail_skip": metrics.get("detail_skip"),
        "texel_lod": metrics.get("texel_lod"),
    }


# ------------------------------------------------------------------------------ output
def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def markdown(rows: list[dict], sets: list[str]) -> str:
    head = f"fit settings: {' '.join(sets) if sets else 'defaults'}\n\n"
    real = [r for r in rows if r["kind"] != "sanity (inverse crime)"]
    crime = [r for r in rows if r["kind"] == "sanity (inverse crime)"]
    out = [head]
    if real:
        out += [
            "| mesh | train -> relit envmap | relit dB | train dB | noise floor | ceiling "
            "512^2 | ceiling 1024^2 | below 1024^2 | roughness MAE (constant) | metallic | "
            "fit wall | ms/step | detail_skip |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in real:
            out.append(
                f"| {r['mesh']} | {r['env']} -> {r['relight']} | **{r['relit_db']:.2f}** | "
                f"{r['train_db']:.2f} | {r['noise_floor_db']:.2f} | {r['ceiling_512_db']:.2f} "
                f"| {r['ceiling_1024_db']:.2f} | {r['below_ceiling_1024_db']:.2f} | "
                f"{_f(r['roughness_mae'], '{:.3f}')} ({_f(r['roughness_mae_constant'], '{:.3f}')})"
                f" | {_f(r['metallic_mean'], '{:.3f}')} | {r['fit_s']:.0f} s | "
                f"{r['ms_per_step']:.0f} | {r['detail_skip']} |"
            )
        out.append(
            f"\nmean over {len(real)} cells: relit {np.mean([r['relit_db'] for r in real]):.2f}"
            f" dB, below the 1024^2 ceiling by "
            f"{np.mean([r['below_ceiling_1024_db'] for r in real]):.2f} dB"
        )
    if crime:
        out += [
            "\n**sanity (inverse crime)**: ground truth by the project's own Renderer "
            "(max_depth 2, the fit's texture resolution); not a quality measure\n",
            "| mesh | train -> relit envmap | relit dB | train dB | ceiling dB | fit wall | "
            "ms/step | detail_skip |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in crime:
            out.append(
                f"| {r['mesh']} | {r['env']} -> {r['relight']} | {r['relit_db']:.2f} | "
                f"{r['train_db']:.2f} | {r['ceiling_1024_db']:.2f} | {r['fit_s']:.0f} s | "
                f"{r['ms_per_step']:.0f} | {r['detail_skip']} |"
            )
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", default="spot,animal,evo_bowl")
    ap.add_argument("--envs", default="st_fagans,warehouse,studio,sun")
    ap.add_argument("--relight-env", help="relight every cell under this envmap (key or file)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="fit config override (repeatable)")  # fmt: skip
    ap.add_argument("--steps", type=int, help="optim.steps of the fit")
    ap.add_argument("--out", type=Path, help="write the rows as JSON here (and .md beside it)")
    ap.add_argument("--cases", type=Path, default=CASES, help="ground-truth cache")
    ap.add_argument("--work", type=Path, help="fit results (default: a temporary folder)")
    ap.add_argument("--gt-spp", type=int, default=256, help="ground truth samples per pixel")
    ap.add_argument("--gt-depth", type=int, default=3, help="ground truth path depth (>= 3)")
    ap.add_argument("--inverse-crime", action="store_true",
                    help="the old benchmark (ground truth by mitexture itself): sanity only")  # fmt: skip
    args = ap.parse_args(argv)
    if not (DATA / "meshes").is_dir() or not (DATA / "hdri").is_dir():
        print(f"skipped: {DATA} not found (the shared benchmark data beside the repository)")
        return 0
    meshes, envs = args.meshes.split(","), args.envs.split(",")
    for m in meshes:
        if m not in MESHES:
            raise SystemExit(f"unknown mesh {m!r} (known: {', '.join(MESHES)})")
    args.cases = args.cases.resolve()
    args.work = (args.work or Path(tempfile.mkdtemp(prefix="fit_grid_"))).resolve()
    cell = run_cell_inverse_crime if args.inverse_crime else run_cell
    rows = []
    for m in meshes:
        for e in envs:
            relight = args.relight_env or RELIGHT.get(e, "mud_road")
            row = cell(m, e, relight, args)
            rows.append(row)
            extra = (
                f"  rough {_f(row.get('roughness_mae'), '{:.3f}')} (const "
                f"{_f(row.get('roughness_mae_constant'), '{:.3f}')})  metal "
                f"{_f(row.get('metallic_mean'), '{:.3f}')}  floor {row['noise_floor_db']:.2f}"
                f"  ceil512 {row['ceiling_512_db']:.2f}"
                if "noise_floor_db" in row
                else "  (inverse crime)"
            )
            print(
                f"{m:9s} {e:10s}->{relight:10s} relit {row['relit_db']:6.2f}  train "
                f"{row['train_db']:6.2f}  ceil1024 {row['ceiling_1024_db']:6.2f}{extra}  fit "
                f"{row['fit_s']:4.0f} s ({row['ms_per_step']:.0f} ms/step)",
                flush=True,
            )
    table = markdown(rows, args.set + ([f"optim.steps={args.steps}"] if args.steps else []))
    print("\n" + table)
    payload = {"set": args.set, "steps": args.steps, "rows": rows}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(payload, indent=2))
        args.out.with_suffix(".md").write_text(table)
    (args.work / "grid.json").write_text(json.dumps(payload, indent=2))
    print(f"(fit results: {args.work}; cases: {args.cases})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
