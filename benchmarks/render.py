"""Cost of one texture-optimisation step: fit's step vs a bare Mitsuba loop.

(a) fit's own step (``Trainer.run_step`` on its objective, as ``mitexture fit`` builds it):
    the Dr.Jit texture (``DrJitBitmapTexture``) -> ``Renderer.render_drjit`` -> the
    photometric loss -> ``dr.backward`` -> ``DrJitAdam``; as ``core`` (no priors, no moving
    average: the work the bare loop does) for levels 1 and 5, and with fit's defaults (TV
    priors, metallic prior, EMA) for levels 5; and the same defaults on the torch texture
    through the ``dr.wrap`` bridge (``torch L5``, what fit ran before);
(b) bare: the Mitsuba tutorial loop on the same mesh, principled bitmap textures, envmap,
    prb integrator, max_depth 2: mi.ad.Adam over the three texture tensors,
    mi.render(scene, params, spp, seed) -> dr.mean(dr.abs(img - ref)) -> dr.backward ->
    opt.step() -> params.update(opt).

All run in the same process, stepped round-robin (the machine may be shared), warm-up steps
excluded, dr.sync_thread() before each timer read (Dr.Jit launches kernels asynchronously);
the median step time is reported. Prints ms/step per configuration, the ratios to bare, and
the peak RSS.

    .venv/bin/python benchmarks/render.py            # 256/512 px x 4/16 spp x 1024/2048 tex
    .venv/bin/python benchmarks/render.py --quick    # 256 px, 4 spp, 1024 tex, fewer steps
    .venv/bin/python benchmarks/render.py --profile  # + where fit's step time goes
"""

from __future__ import annotations

import argparse
import itertools
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"  # the shared data beside the repository
SPOT = DATA / "meshes/spot/spot.obj"
HDRI = DATA / "hdri/mud_road_puresky_1k.hdr"
LR = 0.01


def load_spot():
    """Spot as MeshData: trimesh (process=False keeps the uv seams split), v flipped to
    Mitsuba's top-left rule, centred and scaled to a bounding radius ~1."""
    import trimesh

    from mitexture.assets import MeshData

    m = trimesh.load(SPOT, process=False, force="mesh")
    v = np.asarray(m.vertices, np.float32)
    v = (v - (v.min(0) + v.max(0)) / 2) / np.linalg.norm(v.max(0) - v.min(0)) * 2
    uv = np.asarray(m.visual.uv, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    return MeshData(
        v,
        np.asarray(m.faces, np.int32),
        uv,
        np.asarray(m.vertex_normals, np.float32),
        source=str(SPOT),
    )


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KB on Linux


class Fit:
    """fit's own step (``Trainer.run_step`` on its objective) for a texture backend: the
    photometric loss, the roughness/metallic priors, Adam and the moving average, with
    every setting at fit's defaults except the sizes of the table."""

    def __init__(self, renderer, camera, ref, tex_res, levels, spp, backend="drjit", core=False):
        from mitexture.config import FitConfig, load_config
        from mitexture.pipeline.fit import make_objective, make_trainer
        from mitexture.texture import make_texture

        cfg = load_config(
            FitConfig,
            overrides=[
                f"texture.res={tex_res}",
                f"texture.levels={levels}",
                "texture.detail_skip=0",  # the table's texture size is the pyramid's
                f"render.spp={spp}",
                "render.spp_grad=0",  # the bare loop's adjoint has the image's samples
                "optim.steps=100000",
            ]
            # core: the work the bare loop does too (no priors, no moving average)
            + (
                [
                    "optim.tv_roughness=0",
                    "optim.tv_metallic=0",
                    "optim.metallic_prior=0",
                    "optim.ema=0",
                ]
                if core
                else []
            ),
        )
        self.dr = renderer.dr
        tex = make_texture(cfg, renderer.device, backend=backend)
        self.trainer = make_trainer(cfg, tex)
        self.objective = make_objective(cfg, renderer, tex, [camera], ref[None])

    def step(self, i: int, profile: bool = False) -> None:
        self.trainer.run_step(self.objective)

    def phases(self) -> dict[str, float]:
        """ms per step of each phase so far (Dr.Jit work lands where it is evaluated)."""
        t = self.trainer.timings
        return {k: 1000 * v / max(t.steps, 1) for k, v in t.seconds.items()}


class Bare:
    """The Mitsuba tutorial loop (its own scene, same mesh/maps/envmap/integrator)."""

    def __init__(self, mi, dr, mesh, env_path, camera, ref, tex_res, spp):
        from mitexture.render.scene import mitsuba_mesh

        self.mi, self.dr, self.spp = mi, dr, spp

        def bitmap(c):
            return {
                "type": "bitmap",
                "data": mi.TensorXf(np.full((tex_res, tex_res, c), 0.5, np.float32)),
                "raw": True,
                "filter_type": "bilinear",
                "wrap_mode": "clamp",
            }

        bsdf = mi.load_dict(
            {
                "type": "principled",
                "base_color": bitmap(3),
                "roughness": bitmap(1),
                "metallic": bitmap(1),
            }
        )
        self.scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "prb", "max_depth": 2, "hide_emitters": True},
                "emitter": {"type": "envmap", "filename": str(env_path)},
                "mesh": mitsuba_mesh(mi, mesh, bsdf),
                "sensor": {
                    "type": "perspective",
                    "fov": camera.fov_x_deg,
                    "fov_axis": "x",
                    "to_world": mi.ScalarTransform4f(np.asarray(camera.to_world).tolist()),
                    "film": {
                        "type": "hdrfilm",
                        "width": camera.width,
                        "height": camera.height,
                        "pixel_format": "rgba",
                        "rfilter": {"type": "box"},
                    },
                    "sampler": {"type": "independent"},
                },
            }
        )
        self.params = mi.traverse(self.scene)
        self.keys = [
            k
            for k in self.params.keys()
            if k.endswith(("base_color.data", "roughness.data", "metallic.data"))
        ]
        assert len(self.keys) == 3, self.keys
        self.opt = mi.ad.Adam(lr=LR)
        for k in self.keys:
            self.opt[k] = self.params[k]
        self.params.update(self.opt)
        self.ref = mi.TensorXf(ref.numpy())

    def step(self, i: int, profile: bool = False) -> None:
        dr, mi = self.dr, self.mi
        img = mi.render(self.scene, self.params, spp=self.spp, seed=i)
        loss = dr.mean(dr.abs(img - self.ref))
        dr.backward(loss)
        self.opt.step()
        self.params.update(self.opt)


def time_interleaved(runners: dict, warmup: int, steps: int, dr) -> dict[str, float]:
    """Median ms per step of each runner, stepping them round-robin (one step each per round)
    so that load from other processes hits every variant alike; each step ends with
    dr.sync_thread() so no kernel is still running when the timer is read."""
    times = {k: [] for k in runners}
    for i in range(warmup + steps):
        for name, runner in runners.items():
            dr.sync_thread()
            t0 = time.perf_counter()
            runner.step(i)
            # a step's scheduled (not yet evaluated) work is its own: run it before the timer
            # stops, not in the next runner's step
            dr.eval()
            dr.sync_thread()
            if i >= warmup:
                times[name].append(1000 * (time.perf_counter() - t0))
    return {k: float(np.median(v)) for k, v in times.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small configuration, fewer steps")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per configuration")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps per configuration")
    ap.add_argument("--only", default="", help="one configuration, PX,SPP,TEX (e.g. 256,4,2048)")
    ap.add_argument("--profile", action="store_true", help="phase breakdown of our step")
    ap.add_argument("--threads", type=int, default=0, help="cap Dr.Jit and torch threads")
    args = ap.parse_args(argv)

    missing = [p for p in (SPOT, HDRI) if not p.exists()]
    if missing:
        print("skipped: shared data missing: " + ", ".join(map(str, missing)))
        return 0

    import torch

    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import framing_distance, orbit_camera

    steps = args.steps or (3 if args.quick else 5)
    if args.only:
        grid = [tuple(int(v) for v in args.only.split(","))]
    elif args.quick:
        grid = [(256, 4, 1024)]
    else:
        grid = list(itertools.product((256, 512), (4, 16), (1024, 2048)))

    from mitexture.render import init

    mi = init("llvm_ad_rgb", args.threads)
    mesh = load_spot()
    env = np.array(mi.Bitmap(str(HDRI)), np.float32)[..., :3]
    renderer = Renderer(mesh, env, texture_res=grid[0][2])
    dr = renderer.dr
    rows = []
    print(
        f"spot ({len(mesh.faces)} faces), {HDRI.name}, prb max_depth 2; "
        f"{args.warmup} warm-up + {steps} timed steps; torch threads {torch.get_num_threads()}"
    )
    header = (
        f"{'px':>4} {'spp':>4} {'tex':>5} | {'core L1':>8} {'core L5':>8} {'fit L5':>8} "
        f"{'torch L5':>8} {'bare':>8} | {'L1/bare':>7} {'L5/bare':>7} {'fit/bare':>8} "
        f"{'torch/bare':>10} | {'peak RSS':>8}"
    )
    print(header)
    print("-" * len(header))
    names = ("core L1", "core L5", "fit L5", "torch L5")
    for res, spp, tex in grid:
        cam = orbit_camera(30.0, 15.0, framing_distance(1.0, 40.0), width=res)
        ref_maps = {
            "albedo": np.full((tex, tex, 3), 0.7, np.float32),
            "roughness": np.full((tex, tex, 1), 0.3, np.float32),
            "metallic": np.full((tex, tex, 1), 0.1, np.float32),
        }
        ref = renderer.render(ref_maps, cam, spp=16, seed=12345).detach()
        runners = {
            "core L1": Fit(renderer, cam, ref, tex, 1, spp, core=True),
            "core L5": Fit(renderer, cam, ref, tex, 5, spp, core=True),
            "fit L5": Fit(renderer, cam, ref, tex, 5, spp),
            "torch L5": Fit(renderer, cam, ref, tex, 5, spp, backend="torch"),
            "bare": Bare(mi, dr, mesh, HDRI, cam, ref, tex, spp),
        }
        ms = time_interleaved(runners, args.warmup, steps, dr)
        if args.profile:
            for name in names:
                ph = runners[name].phases()
                print(f"   {name} (ms/step): " + ", ".join(f"{k} {v:.1f}" for k, v in ph.items()))
        del runners
        b = ms["bare"]
        rows.append((res, spp, tex, *(ms[n] / b for n in names)))
        print(
            f"{res:>4} {spp:>4} {tex:>5} | "
            + " ".join(f"{ms[n]:>8.1f}" for n in names)
            + f" {b:>8.1f} | {ms['core L1'] / b:>7.2f} {ms['core L5'] / b:>7.2f} "
            f"{ms['fit L5'] / b:>8.2f} {ms['torch L5'] / b:>10.2f} | {peak_rss_mb():>6.0f}MB",
            flush=True,
        )
    worst_core = max(max(r[3], r[4]) for r in rows)
    worst_fit = max(r[5] for r in rows)
    print(
        f"worst ratio to bare: core {worst_core:.2f} (bar <= 1.10), fit defaults {worst_fit:.2f}; "
        f"peak RSS {peak_rss_mb():.0f} MB"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
