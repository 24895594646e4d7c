"""Cost of one texture-optimisation step: fit's step vs a bare Mitsuba loop.

(a) fit's own step (``Trainer.run_step`` on its objective, as ``mitexture fit`` builds it):
    the Dr.Jit texture (``DrJitBitmapTexture``) -> ``Renderer.render_drjit`` -> the
    photometric loss -> ``dr.backward`` -> ``DrJitAdam``; as ``core`` (no priors, no moving
    average: the work the bare loop does) for levels 1 and 5, and with fit's defaults (TV
    priors, metallic prior, EMA) for levels 5; and the same defaults on the torch texture,
    its maps across the ``dr.wrap`` bridge into the same step (``torch L5``, the hash-grid
    field's path; fit's whole step was in torch before the Dr.Jit texture);
(b) bare: the Mitsuba tutorial loop on the same mesh, two-sided principled bitmap textures,
    envmap, prb integrator, max_depth 2: mi.ad.Adam over the three texture tensors,
    mi.render(scene, params, spp, seed) -> dr.mean(dr.abs(img - ref)) -> dr.backward ->
    opt.step() -> params.update(opt).

Each runs in a process of its own (as a fit does; see ``serve`` for what one process shared
between them distorted), the processes stepped in turn, one step each per round (the machine
may be shared), warm-up steps excluded, the step's scheduled work evaluated and
dr.sync_thread() before each timer read (Dr.Jit launches kernels asynchronously); the median
step time is reported, and each ratio to bare as the median over rounds of that round's
ratio (bare's step: the mean of its two processes). Prints ms/step per configuration, the
ratios, and the largest peak RSS of a configuration.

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
        from mitexture.config import FitRenderConfig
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

        # two-sided, as fit's scene is (scans and open meshes show back faces): the same
        # BSDF code in both loops' kernels
        bsdf = mi.load_dict(
            {
                "type": "twosided",
                "bsdf": {
                    "type": "principled",
                    "base_color": bitmap(3),
                    "roughness": bitmap(1),
                    "metallic": bitmap(1),
                },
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
                    # the fit's own sampler: the same settings, the loop's cost alone
                    "sampler": {"type": FitRenderConfig().sampler},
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


def reference_view(res: int, tex: int, threads: int) -> np.ndarray:
    """The table's target image: spot under the shared envmap at ``res`` px, 16 spp of
    constant maps (albedo 0.7, roughness 0.3, metallic 0.1), premultiplied RGBA."""
    from mitexture.render import init
    from mitexture.render.bridge import Renderer

    mi = init("llvm_ad_rgb", threads)
    env = np.array(mi.Bitmap(str(HDRI)), np.float32)[..., :3]
    renderer = Renderer(load_spot(), env, texture_res=tex)
    ref_maps = {
        "albedo": np.full((tex, tex, 3), 0.7, np.float32),
        "roughness": np.full((tex, tex, 1), 0.3, np.float32),
        "metallic": np.full((tex, tex, 1), 0.1, np.float32),
    }
    return renderer.render_image(ref_maps, camera(res), spp=16, seed=12345)


def camera(res: int):
    from mitexture.render.camera import framing_distance, orbit_camera

    return orbit_camera(30.0, 15.0, framing_distance(1.0, 40.0), width=res)


def build_runner(name: str, res: int, spp: int, tex: int, threads: int, ref: np.ndarray):
    """One configuration of the table in the calling process, with one Mitsuba scene (its
    own: a second scene in a process made the first one's renders 1.6-2x faster at 512 px /
    16 spp, the same kernels, measured; so no process here holds two)."""
    import torch

    from mitexture.render import init
    from mitexture.render.bridge import Renderer

    mi = init("llvm_ad_rgb", threads)
    mesh = load_spot()
    cam = camera(res)
    ref = torch.from_numpy(ref)
    if name == "bare":
        import drjit as dr

        return Bare(mi, dr, mesh, HDRI, cam, ref, tex, spp), dr
    env = np.array(mi.Bitmap(str(HDRI)), np.float32)[..., :3]
    renderer = Renderer(mesh, env, texture_res=tex)
    levels = 1 if name == "core L1" else 5
    backend = "torch" if name.startswith("torch") else "drjit"
    fit = Fit(renderer, cam, ref, tex, levels, spp, backend, core=name.startswith("core"))
    return fit, renderer.dr


# bare runs in two processes, its step the mean of theirs: two processes of one configuration
# differ by 3-7 % in step time (measured), the luck of where a process's memory lands
BARE = ("bare", "bare#2")


def serve(conn, name: str, res: int, spp: int, tex: int, threads: int, ref) -> None:
    """A configuration's own process (``name``: a configuration, ``#n`` a copy of it):
    build it, then time one step per request.

    Each configuration runs in a process of its own, as a fit does: in one process, Dr.Jit's
    symbolic calls trace every BSDF instance of every scene into each render kernel (the
    adjoint grew from 9479 to 12052 ops), and a render evaluates the other scenes' pending
    texture updates: bare's copy of its new albedo into the texture's padded storage (5-56
    ms at 2048^2) ran in whichever configuration stepped next. The processes take turns,
    the others blocked on their pipe, so load from elsewhere still hits all of them alike."""
    runner, dr = build_runner(name.split("#")[0], res, spp, tex, threads, ref)
    conn.send("ready")
    i = 0
    while True:
        cmd = conn.recv()
        if cmd == "step":
            dr.sync_thread()
            t0 = time.perf_counter()
            runner.step(i)
            dr.eval()  # whatever the step scheduled is its own work
            dr.sync_thread()
            conn.send(1000 * (time.perf_counter() - t0))
            i += 1
        elif cmd == "phases":
            conn.send(runner.phases() if hasattr(runner, "phases") else {})
        elif cmd == "rss":
            conn.send(peak_rss_mb())
        else:
            conn.close()
            return


def time_interleaved(names, size, warmup: int, steps: int, threads: int, profile: bool):
    """Step each configuration (each in its own process) in turn, one step each per round;
    returns (the timed rounds' ms per step by name, phases by name, largest peak RSS)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    # rendered in a process of its own too, so that no configuration's holds a second scene
    with ctx.Pool(1) as pool:
        ref = pool.apply(reference_view, (size[0], size[2], threads))
    procs, conns = {}, {}
    for name in names:
        parent, child = ctx.Pipe()
        procs[name] = ctx.Process(
            target=serve, args=(child, name, *size, threads, ref), daemon=True
        )
        procs[name].start()
        conns[name] = parent
    try:
        for name in names:
            if conns[name].recv() != "ready":
                raise RuntimeError(f"{name} did not start")
        times = {k: [] for k in names}
        for i in range(warmup + steps):
            # every other round in reverse order: a drift of the machine's speed within a
            # round then favours no configuration
            for name in names if i % 2 == 0 else names[::-1]:
                conns[name].send("step")
                ms = conns[name].recv()
                if i >= warmup:
                    times[name].append(ms)
        phases = {}
        if profile:
            for name in names:
                conns[name].send("phases")
                phases[name] = conns[name].recv()
        rss = 0.0
        for name in names:
            conns[name].send("rss")
            rss = max(rss, conns[name].recv())
        for name in names:
            conns[name].send("quit")
    finally:
        for name in names:
            procs[name].join(timeout=30)
            if procs[name].is_alive():
                procs[name].kill()
    return times, phases, rss


def ratio(steps, bare) -> float:
    """Median over rounds of a configuration's step time over bare's in the same round: the
    machine's speed drifts by tens of percent within minutes, a round by little."""
    return float(np.median(np.asarray(steps) / bare))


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

    steps = args.steps or (3 if args.quick else 9)
    if args.only:
        grid = [tuple(int(v) for v in args.only.split(","))]
    elif args.quick:
        grid = [(256, 4, 1024)]
    else:
        grid = list(itertools.product((256, 512), (4, 16), (1024, 2048)))

    rows = []
    print(
        f"spot, {HDRI.name}, prb max_depth 2; {args.warmup} warm-up + {steps} timed steps; "
        "each configuration in its own process, stepped in turn"
    )
    header = (
        f"{'px':>4} {'spp':>4} {'tex':>5} | {'core L1':>8} {'core L5':>8} {'fit L5':>8} "
        f"{'torch L5':>8} {'bare':>8} | {'L1/bare':>7} {'L5/bare':>7} {'fit/bare':>8} "
        f"{'torch/bare':>10} | {'peak RSS':>8}"
    )
    print(header)
    print("-" * len(header))
    names = ("core L1", "core L5", "fit L5", "torch L5")
    peak = 0.0
    for res, spp, tex in grid:
        times, phases, rss = time_interleaved(
            (*names, *BARE), (res, spp, tex), args.warmup, steps, args.threads, args.profile
        )
        peak = max(peak, rss)
        for name in names if args.profile else ():
            ph = phases[name]
            print(f"   {name} (ms/step): " + ", ".join(f"{k} {v:.1f}" for k, v in ph.items()))
        bare = np.mean([times[k] for k in BARE], axis=0)  # per round
        ms = {k: float(np.median(times[k])) for k in names} | {"bare": float(np.median(bare))}
        r = {n: ratio(times[n], bare) for n in names}
        rows.append((res, spp, tex, *(r[n] for n in names)))
        print(
            f"{res:>4} {spp:>4} {tex:>5} | "
            + " ".join(f"{ms[n]:>8.1f}" for n in names)
            + f" {ms['bare']:>8.1f} | {r['core L1']:>7.2f} {r['core L5']:>7.2f} "
            f"{r['fit L5']:>8.2f} {r['torch L5']:>10.2f} | {rss:>6.0f}MB",
            flush=True,
        )
    worst_core = max(max(r[3], r[4]) for r in rows)
    worst_fit = max(r[5] for r in rows)
    print(
        f"worst ratio to bare: core {worst_core:.2f} (bar <= 1.10), fit defaults {worst_fit:.2f}; "
        f"largest peak RSS of a configuration {peak:.0f} MB"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
