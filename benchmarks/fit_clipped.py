"""The fit on photos whose sunlit side clips: saturated channels as lower bounds or not.

Builds a known-answer case the way ``../shared/protocol/make_fit_case.py`` does (Mitsuba's own
``path`` integrator with one bounce, the mesh's smooth normals, the albedo at its own
resolution, a striped roughness 0.25 / 0.80, 24 views at 256 px, 8-bit sRGB PNG with alpha,
4 unseen views relit under another envmap exposed as the protocol exposes it), except that
the training envmap is exposed brighter: so that ``--clip`` of the object's pixels have a
channel at 255 (a camera metering for the shadows). Then runs ``fit`` once per
``optim.clipped`` mode and scores each result:

* relit PSNR: ``score_fit.py`` of the protocol (the 4 unseen views under the normally
  exposed relight envmap; roughness MAE and metallic as it reports them);
* the sunlit region's albedo: the texels that a clipped pixel of some training view sees
  (Mitsuba's uv AOV at the views' cameras), their mean fitted linear albedo against the
  ground truth's (per channel, and the luminance ratio fit / truth: below 1 is an albedo
  pulled down by the clipped values); the texels seen only unclipped, as a control.

    .venv/bin/python benchmarks/fit_clipped.py [--clip 0.5] [--modes lower_bound,target]
        [--set optim.steps=300 ...] [--work DIR] [--mesh spot] [--train-env FILE]
        [--relight-env FILE] [--spp 256]

The case is made once per WORK folder (reused when its views exist). Skips with a message
when ../shared/data or ../shared/protocol is absent. Writes WORK/clipped_<modes>.json.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATA, PROTOCOL = SHARED / "data", SHARED / "protocol"
MESHES = {
    "spot": ("meshes/spot/spot.obj", "meshes/spot/spot_texture.png"),
}
MASK_RES = 256
"""Texel grid of the sunlit-region masks (a 256 px view sees about a texel of it per pixel)."""


def ref():
    """The protocol's independent renderer (Mitsuba's plugins and trimesh, no mitexture)."""
    if str(PROTOCOL) not in sys.path:
        sys.path.insert(0, str(PROTOCOL))
    import mtx_ref

    return mtx_ref


def _camera(R, c2w, fov, res, spp):
    import mitsuba as mi

    return mi.load_dict(
        {
            "type": "perspective",
            "fov": fov,
            "fov_axis": "x",
            "to_world": mi.ScalarTransform4f(np.asarray(c2w) @ R.GL_TO_MI),
            "film": {
                "type": "hdrfilm",
                "width": res,
                "height": res,
                "pixel_format": "rgba",
                "rfilter": {"type": "box"},
            },
            "sampler": {"type": "independent", "sample_count": spp},
        }
    )


def uv_images(R, t, c2ws, fov, res) -> list[np.ndarray]:
    """(res, res, 2) uv of the surface at each pixel's centre region (1 sample: a seam is
    never averaged across), 0 off the object."""
    import mitsuba as mi

    scene = mi.load_dict(
        {"type": "scene", "integrator": {"type": "aov", "aovs": "uv:uv"}, "obj": R.make_mesh(t)}
    )
    return [
        np.array(mi.render(scene, sensor=_camera(R, m, fov, res, 1), spp=1, seed=3), np.float32)
        for m in c2ws
    ]


def make_case(case: Path, mesh: str, train_env: Path, relight_env: Path, clip: float, spp: int):
    """The clipped case in the protocol's layout (``score_fit.py`` reads it); returns its
    facts (exposures, the clipped shares of the 8-bit views)."""
    import cv2

    R = ref()
    mesh_path, albedo_path = (DATA / p for p in MESHES[mesh])
    t = R.load_obj_with_texture(mesh_path, albedo_path, 0.5, 0.0)
    n = 512
    u = (np.arange(n) + 0.5) / n
    stripes = 0.25 + 0.55 * (np.floor(u * 8) % 2)
    t.roughness = (stripes[None, :, None] * np.ones((n, 1, 1))).astype(np.float32)
    c, r = R.bounds_frame(t.V)
    fov = 40.0
    dist = r / math.sin(math.radians(fov / 2)) * 1.05
    c2ws = R.orbit(12, dist, 5.0, 0.0, c) + R.orbit(12, dist, 40.0, 15.0, c)
    novel = R.orbit(4, dist, 25.0, 22.5, c)

    def pre(env, cams):
        shots = R.render(t, env, cams[::3], fov_x_deg=fov, res=128, spp=32, seed=9)
        return np.concatenate([rgb.max(-1)[al > 0.5] for rgb, al in shots])

    # the protocol's exposure for the relight envmap (brightest 0.5 % of pixels at 0.9);
    # the training one so that `clip` of the object's pixels reach 1 in some channel
    env_r = R.load_envmap(relight_env)
    env_novel = (env_r * (0.9 / float(np.percentile(pre(env_r, novel), 99.5)))).astype(np.float32)
    env_t = R.load_envmap(train_env)
    scale = 1.0 / float(np.percentile(pre(env_t, c2ws), 100.0 * (1.0 - clip)))
    env_train = (env_t * scale).astype(np.float32)
    protocol_scale = 0.9 / float(np.percentile(pre(env_t, c2ws), 99.5))
    case.mkdir(parents=True, exist_ok=True)
    np.save(case / "gt_roughness.npy", t.roughness)
    R.save_exr(case / "train_envmap.exr", env_train)
    R.save_exr(case / "novel_envmap.exr", env_novel)
    views = R.render(t, env_train, c2ws, fov_x_deg=fov, res=256, spp=spp)
    R.write_transforms(case / "views", c2ws, fov, 256, views)
    gt = R.render(t, env_novel, novel, fov_x_deg=fov, res=256, spp=spp, seed=100)
    np.savez_compressed(
        case / "gt_novel.npz",
        c2w=np.stack(novel),
        rgb=np.stack([g[0] for g in gt]),
        alpha=np.stack([g[1] for g in gt]),
    )
    (case / "frame.json").write_text(
        json.dumps({"fov_x_deg": fov, "dist": dist, "center": c.tolist()})
    )

    # which texels the clipped pixels see, from the 8-bit files themselves
    from PIL import Image

    seen = np.zeros((MASK_RES, MASK_RES), np.int32)
    clipped = np.zeros((MASK_RES, MASK_RES), np.int32)
    pixel_share, channel_share = [], []
    for i, uv in enumerate(uv_images(R, t, c2ws, fov, 256)):
        codes = np.asarray(Image.open(case / "views" / "images" / f"{i:03d}.png"))
        inside = codes[..., 3] == 255
        sat = (codes[..., :3] == 255) & inside[..., None]
        pixel_share.append(sat.any(-1)[inside].mean())
        channel_share.append(sat[inside].mean())
        tex = np.clip((uv * MASK_RES).astype(np.int32), 0, MASK_RES - 1)
        np.add.at(seen, (tex[inside][:, 1], tex[inside][:, 0]), 1)
        hit = sat.any(-1)
        np.add.at(clipped, (tex[hit][:, 1], tex[hit][:, 0]), 1)
    np.savez_compressed(case / "sunlit.npz", seen=seen, clipped=clipped)

    z = np.zeros((4, 4, 1), np.float32)
    low = R.Textured(
        t.V,
        t.F,
        t.UV,
        cv2.resize(t.albedo, (1024, 1024), interpolation=cv2.INTER_AREA),
        cv2.resize(t.roughness[..., 0], (1024, 1024), interpolation=cv2.INTER_AREA)[..., None],
        z,
        N=t.N,
    )
    rs = R.render(low, env_novel, novel, fov_x_deg=fov, res=256, spp=spp, seed=400)
    ceiling = float(
        np.mean(
            [
                R.psnr(R.composite_white(*x), R.composite_white(*y), y[1] > 0.5)
                for x, y in zip(rs, gt, strict=True)
            ]
        )
    )
    facts = {
        "mesh": mesh,
        "train_env": train_env.name,
        "relight_env": relight_env.name,
        "clip_asked": clip,
        "exposure_vs_protocol": scale / protocol_scale,
        "clipped_pixels": float(np.mean(pixel_share)),
        "clipped_pixels_range": [float(np.min(pixel_share)), float(np.max(pixel_share))],
        "clipped_channels": float(np.mean(channel_share)),
        "ceiling_1024_db": ceiling,
        "spp": spp,
    }
    (case / "facts.json").write_text(json.dumps(facts, indent=2))
    return facts


def sunlit_albedo(case: Path, result: Path) -> dict:
    """Mean linear albedo, fit against truth, over the texels seen clipped in some view
    (sunlit) and over those seen only unclipped (control)."""
    import cv2

    R = ref()
    masks = np.load(case / "sunlit.npz")
    sunlit = masks["clipped"] > 0
    control = (masks["seen"] > 0) & ~sunlit
    fit = R.load_gltf(result / "model.glb").albedo
    truth = R.srgb_to_linear(R.load_image(DATA / MESHES["spot"][1])[..., :3])
    lum = np.array([0.2126, 0.7152, 0.0722], np.float32)
    out = {}
    for name, m in (("sunlit", sunlit), ("control", control)):
        f = cv2.resize(fit, (MASK_RES, MASK_RES), interpolation=cv2.INTER_AREA)[m].mean(0)
        g = cv2.resize(truth, (MASK_RES, MASK_RES), interpolation=cv2.INTER_AREA)[m].mean(0)
        out[name] = {
            "texels": int(m.sum()),
            "fit_rgb": [round(float(v), 4) for v in f],
            "truth_rgb": [round(float(v), 4) for v in g],
            "luminance_ratio": float(f @ lum / (g @ lum)),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", type=float, default=0.5, help="share of object pixels to clip")
    ap.add_argument("--modes", default="lower_bound,target")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--work", type=Path)
    ap.add_argument("--mesh", default="spot", choices=sorted(MESHES))
    ap.add_argument("--train-env", type=Path, default=DATA / "hdri" / "mud_road_puresky_1k.hdr")
    ap.add_argument("--relight-env", type=Path, default=DATA / "hdri" / "st_fagans_interior_1k.hdr")
    ap.add_argument("--spp", type=int, default=256, help="samples of the case's renders")
    args = ap.parse_args(argv)
    if not (DATA / "meshes").is_dir() or not (PROTOCOL / "mtx_ref.py").is_file():
        print(f"skipped: {DATA} or {PROTOCOL} not found (the shared data and protocol)")
        return 0
    if not 0.0 < args.clip < 1.0:
        print("--clip must be in (0, 1)")
        return 2
    work = args.work or Path(tempfile.mkdtemp(prefix="fit_clipped_"))
    case = work / "case"
    if (case / "facts.json").is_file():
        facts = json.loads((case / "facts.json").read_text())
    else:
        t0 = time.perf_counter()
        facts = make_case(case, args.mesh, args.train_env, args.relight_env, args.clip, args.spp)
        facts["case_s"] = time.perf_counter() - t0
    print(
        f"case: {facts['mesh']} under {facts['train_env']} at {facts['exposure_vs_protocol']:.2f}x "
        f"the protocol's exposure: {100 * facts['clipped_pixels']:.0f} % of object pixels "
        f"clipped (views {100 * facts['clipped_pixels_range'][0]:.0f}-"
        f"{100 * facts['clipped_pixels_range'][1]:.0f} %), {100 * facts['clipped_channels']:.0f} %"
        f" of channels; relit under {facts['relight_env']}, ceiling (truth at 1024^2) "
        f"{facts['ceiling_1024_db']:.2f} dB",
        flush=True,
    )

    from mitexture.config import FitConfig, load_config
    from mitexture.pipeline.fit import run_fit

    rows = []
    for mode in args.modes.split(","):
        cfg = load_config(FitConfig, None, [*args.set, f"optim.clipped={mode}"])
        result = work / f"fit_{mode}"
        t0 = time.perf_counter()
        metrics = run_fit(
            case / "views", DATA / MESHES[args.mesh][0], case / "train_envmap.exr", result, cfg,
            overwrite=True, progress=False,
        )  # fmt: skip
        fit_s = time.perf_counter() - t0
        scored = subprocess.run(
            [sys.executable, str(PROTOCOL / "score_fit.py"), str(case), str(result)],
            check=True,
            capture_output=True,
            text=True,
        )
        score = json.loads(scored.stdout.strip().splitlines()[-1])
        row = {
            "mode": mode,
            "fit_s": fit_s,
            "train_psnr_db": metrics.get("train_psnr_db"),
            "clipped_share": metrics.get("clipped_share"),
            **score,
            **sunlit_albedo(case, result),
        }
        rows.append(row)
        print(
            f"{mode:12s} relit {row['relit_psnr']:6.2f} dB  train {row['train_psnr_db']:6.2f} dB"
            f"  sunlit albedo fit/truth {row['sunlit']['luminance_ratio']:.3f}"
            f" (control {row['control']['luminance_ratio']:.3f})  roughness MAE "
            f"{row.get('roughness_mae', float('nan')):.3f}  fit {fit_s:.0f} s (shared machine)",
            flush=True,
        )
    out = work / f"clipped_{'_'.join(args.modes.split(','))}.json"
    out.write_text(json.dumps({"set": args.set, "case": facts, "rows": rows}, indent=2))
    print(f"(work folder: {work})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
