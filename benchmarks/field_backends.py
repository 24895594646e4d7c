"""Neural BRDF field, path (B): evaluated inside Mitsuba at the shading points (si.p).

Measures, in one process on spot under mud_road_puresky_1k.hdr (prb, max_depth 2):

1. per optimisation step at 256x256, 4 spp: render forward + dr.backward of a mean squared
   error to a fixed target image, for
   - B: the field-textured scene (`benchmarks/field_surface.py`), hash table and MLP
     weights receiving gradients;
   - bitmap: the existing `Renderer` with 1024^2 bitmaps (torch tensors through dr.wrap,
     torch loss and backward), the baseline;
   - (--ablations) B with 1 field slot, B without the shared-evaluation cache, B with the
     stock HashGridEncoding (ReduceMode Auto for the table's scatter-add), B with gradients
     to the table only / the weights only.
   Variants are stepped round-robin (load from other processes hits each alike), the first
   step (tracing + kernel compilation, with an empty Dr.Jit kernel cache unless
   --warm-cache) is reported apart, --warmup further steps are dropped, the median of the
   rest is reported, each step ends with dr.sync_thread().
2. the Dr.Jit field alone at N surface points (N = chart texels of spot at 512/1024/2048):
   forward (5 outputs evaluated) and forward + backward (fixed random output adjoints, to the
   table and the weights), median of --reps.
3. peak RSS of the process (ru_maxrss, cumulative: it can only grow) after each section.
4. --check: gradients of B against central finite differences on a 32x32 view (linear loss
   sum(img * W), same primal seed for the +/- renders so their noise correlates).

    .venv/bin/python benchmarks/field_backends.py
    .venv/bin/python benchmarks/field_backends.py --ablations --steps 6
    .venv/bin/python benchmarks/field_backends.py --check           # + finite differences
    .venv/bin/python benchmarks/field_backends.py --check --no-render --no-field
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"
SPOT = DATA / "meshes/spot/spot.obj"
HDRI = DATA / "hdri/mud_road_puresky_1k.hdr"
TEXEL_COUNTS = {512: 135464, 1024: 528494, 2048: 2087300}


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def loadavg() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def surface_points(mesh, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) area-uniform random points on the mesh (stand-ins for the baked texel points)."""
    rng = np.random.default_rng(seed)
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    return (a[tri] + u[:, None] * (b[tri] - a[tri]) + w[:, None] * (c[tri] - a[tri])).astype(
        np.float32
    )


# ---------------------------------------------------------------------------------------------
# 1. per-step cost in the renderer
# ---------------------------------------------------------------------------------------------
class FieldStep:
    """One (B) step: render -> mean squared error -> dr.backward -> grads evaluated."""

    def __init__(self, mi, mesh, env, cam, target_dr, *, slots, cache, reduce_mode, grads, spp):
        import drjit as dr
        from field_surface import NeuralBRDFField, build_field_scene, set_camera

        self.mi, self.dr, self.spp, self.target = mi, dr, spp, target_dr
        self.field = NeuralBRDFField(mesh.bbox, cache=cache, reduce_mode=reduce_mode)
        self.scene = build_field_scene(mi, mesh, env, self.field, slots=slots)
        set_camera(mi, self.scene, cam)
        self.grads = grads
        self.norms = (float("nan"), float("nan"))

    def __call__(self, it: int) -> None:
        from field_surface import render_field

        dr, f = self.dr, self.field
        if "table" not in self.grads:
            dr.disable_grad(f.table)
        if "weights" not in self.grads:
            dr.disable_grad(f.weights)
        img = render_field(self.mi, self.scene, f, spp=self.spp, seed=it)
        loss = dr.mean(dr.square(img - self.target), axis=None)
        dr.backward(loss)
        gt, gw = dr.grad(f.table), dr.grad(f.weights)
        dr.eval(gt, gw)
        dr.sync_thread()
        self.norms = (float(dr.norm(gt)[0]), float(dr.norm(gw)[0]))
        dr.clear_grad(f.table)
        dr.clear_grad(f.weights)


class BitmapStep:
    """The baseline: Renderer (1024^2 bitmaps as torch tensors) -> torch MSE -> backward."""

    def __init__(self, mi, mesh, env, cam, target_torch, *, spp, texture_res=1024):
        import torch

        from mitexture.render.bridge import Renderer

        self.dr = __import__("drjit")
        self.r = Renderer(mesh, env, texture_res=texture_res)
        self.cam, self.spp, self.target = cam, spp, target_torch
        g = torch.Generator().manual_seed(0)
        self.maps = {
            k: torch.rand(texture_res, texture_res, c, generator=g).requires_grad_(True)
            for k, c in (("albedo", 3), ("roughness", 1), ("metallic", 1))
        }
        self.norms = (float("nan"), float("nan"))

    def __call__(self, it: int) -> None:
        for t in self.maps.values():
            t.grad = None
        img = self.r.render(self.maps, self.cam, spp=self.spp, seed=it)
        loss = ((img - self.target) ** 2).mean()
        loss.backward()
        self.dr.sync_thread()
        self.norms = (
            float(self.maps["albedo"].grad.norm()),
            float(self.maps["roughness"].grad.norm()),
        )


FULL = ("albedo", "roughness", "metallic")
BASELINE = "bitmap 1024 (baseline)"
VARIANTS = {
    "B field (3 slots)": dict(
        slots=FULL, cache=True, reduce_mode="expand", grads=("table", "weights")
    ),
    BASELINE: None,
}
ABLATIONS = {
    "B 1 slot (albedo)": dict(
        slots=("albedo",), cache=True, reduce_mode="expand", grads=("table", "weights")
    ),
    "B 3 slots, no cache": dict(
        slots=FULL, cache=False, reduce_mode="expand", grads=("table", "weights")
    ),
    "B stock ReduceMode": dict(
        slots=FULL, cache=True, reduce_mode=None, grads=("table", "weights")
    ),
    "B grad table only": dict(slots=FULL, cache=True, reduce_mode="expand", grads=("table",)),
    "B grad weights only": dict(slots=FULL, cache=True, reduce_mode="expand", grads=("weights",)),
}


def make_target(mi, mesh, env, cam):
    """Fixed target: a bitmap-textured render (smooth albedo ramp) at 64 spp, as torch."""
    import torch

    from mitexture.render.bridge import Renderer

    r = Renderer(mesh, env, texture_res=256)
    yy, xx = np.mgrid[0:256, 0:256] / 255.0
    maps = {
        "albedo": torch.tensor(
            np.stack([0.2 + 0.6 * xx, 0.3 + 0.4 * yy, 0.5 + 0 * xx], -1), dtype=torch.float32
        ),
        "roughness": torch.full((256, 256, 1), 0.4),
        "metallic": torch.full((256, 256, 1), 0.1),
    }
    with torch.no_grad():
        return r.render(maps, cam, spp=64, seed=12345).detach().clone()


def render_worker(mi, mesh, env, args) -> None:
    """One variant in its own process (a second scene alive in the process would put its
    BSDF into every symbolic BSDF call of the first: Dr.Jit traces a vcall for every
    registered instance), printing one JSON line."""
    import json

    import torch

    from mitexture.render import standard_views

    name = args.worker
    cam = standard_views(mesh.center, mesh.radius, res=args.res)["left_front"]
    if name == "__target__":
        np.save(args.target, make_target(mi, mesh, env, cam).numpy())
        return
    cfg = {**VARIANTS, **ABLATIONS}[name]
    target_t = torch.from_numpy(np.load(args.target))
    t0 = time.perf_counter()
    if cfg is None:
        step = BitmapStep(mi, mesh, env, cam, target_t, spp=args.spp)
    else:
        step = FieldStep(mi, mesh, env, cam, mi.TensorXf(target_t.numpy()), spp=args.spp, **cfg)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    step(0)
    first = time.perf_counter() - t0
    times = []
    for it in range(1, args.warmup + args.steps + 1):
        t0 = time.perf_counter()
        step(it)
        if it > args.warmup:
            times.append(time.perf_counter() - t0)
    print(
        "RESULT "
        + json.dumps(
            dict(
                name=name,
                build=build,
                first=first,
                times=times,
                norms=step.norms,
                rss=rss_mb(),
                load=loadavg(),
            )
        )
    )


def bench_render(args) -> None:
    """Each variant in a fresh process with an empty kernel cache (unless --warm-cache),
    the variants taking turns for --rounds rounds (load from other processes hits each
    alike)."""
    import json
    import subprocess

    names = list(VARIANTS) + (list(ABLATIONS) if args.ablations else [])
    res = {n: [] for n in names}
    target = os.path.join(tempfile.mkdtemp(prefix="field_bench_"), "target.npy")
    common = [
        "--res",
        str(args.res),
        "--spp",
        str(args.spp),
        "--steps",
        str(args.steps),
        "--warmup",
        str(args.warmup),
        "--threads",
        str(args.threads),
        "--target",
        target,
    ]
    out = subprocess.run(
        [sys.executable, __file__, "--worker", "__target__", *common],
        capture_output=True,
        text=True,
    )
    if out.returncode or not os.path.exists(target):
        print(f"target render failed\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}")
        return
    for r in range(args.rounds):
        for n in names:
            cmd = [sys.executable, __file__, "--worker", n, *common]
            env = dict(os.environ)
            if not args.warm_cache:
                env["DRJIT_CACHE_DIR"] = tempfile.mkdtemp(prefix="drjit_cache_")
            out = subprocess.run(cmd, capture_output=True, text=True, env=env)
            line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
            if out.returncode or not line:
                print(
                    f"  {n}: worker failed (rc {out.returncode})\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
                )
                continue
            d = json.loads(line[0][7:])
            res[n].append(d)
            print(
                f"  round {r + 1}: {n}: median {np.median(d['times']) * 1e3:.0f} ms/step, first step "
                f"{d['first']:.1f} s, peak RSS {d['rss']:.0f} MB, load {d['load']}",
                flush=True,
            )
    print(
        f"\n## per step: {args.res}x{args.res}, {args.spp} spp, render fwd + backward "
        f"(each variant: {args.rounds} processes x {args.steps} timed steps after 1+{args.warmup} dropped)"
    )
    print(
        "| variant | ms/step (median) | per-round medians | x bitmap | first step s (compile) | peak RSS MB | |grad| table / albedo | |grad| weights / roughness |"
    )
    print("|---|---|---|---|---|---|---|---|")
    base = (
        np.median([t for d in res[BASELINE] for t in d["times"]]) if res[BASELINE] else float("nan")
    )
    for n in names:
        if not res[n]:
            continue
        t = np.array([t for d in res[n] for t in d["times"]]) * 1e3
        rounds = " / ".join(f"{np.median(d['times']) * 1e3:.0f}" for d in res[n])
        firsts = " / ".join(f"{d['first']:.1f}" for d in res[n])
        rss = max(d["rss"] for d in res[n])
        gt, gw = res[n][-1]["norms"]
        print(
            f"| {n} | {np.median(t):.0f} | {rounds} | {np.median(t) / 1e3 / base:.2f} | {firsts} | {rss:.0f} | {gt:.3g} | {gw:.3g} |"
        )
        cfg = {**VARIANTS, **ABLATIONS}[n]
        if cfg is not None:
            ok_t = np.isfinite(gt) and (gt > 0 or "table" not in cfg["grads"])
            ok_w = np.isfinite(gw) and (gw > 0 or "weights" not in cfg["grads"])
            if not (ok_t and ok_w):
                print(f"WARNING: {n}: gradient norms table={gt} weights={gw}")


# ---------------------------------------------------------------------------------------------
# 2. field alone at N points
# ---------------------------------------------------------------------------------------------
def bench_field(mi, mesh, args) -> None:
    import drjit as dr
    from field_surface import NeuralBRDFField

    field = NeuralBRDFField(mesh.bbox)
    print(
        f"\n## Dr.Jit field alone at N surface points (median of {args.reps}, load avg {loadavg()})"
    )
    print(
        "| texture res | N | forward ms | fwd+bwd ms | ns/point fwd | ns/point fwd+bwd | first fwd+bwd (s) | peak RSS MB |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for res, n in TEXEL_COUNTS.items():
        pts = surface_points(mesh, n, seed=res)
        p = mi.Point3f(np.ascontiguousarray(pts.T))
        rng = np.random.default_rng(1)
        adj = [mi.Float(rng.standard_normal(n).astype(np.float32)) for _ in range(5)]
        dr.eval(p, adj)

        def fwd(p=p):
            out = field.eval_points(p)
            o = [*out["albedo"], out["roughness"], out["metallic"]]
            dr.eval(o)
            dr.sync_thread()

        def fwd_bwd(p=p, adj=adj):
            out = field.eval_points(p)
            o = [*out["albedo"], out["roughness"], out["metallic"]]
            loss = dr.sum(sum(a * b for a, b in zip(o, adj, strict=True)))
            dr.backward(loss)
            g = (dr.grad(field.table), dr.grad(field.weights))
            dr.eval(g)
            dr.sync_thread()
            norms = float(dr.norm(g[0])[0]), float(dr.norm(g[1])[0])
            dr.clear_grad(field.table)
            dr.clear_grad(field.weights)
            return norms

        t0 = time.perf_counter()
        norms = fwd_bwd()
        first = time.perf_counter() - t0
        fwd()  # compile
        tf, tb = [], []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            fwd()
            tf.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            norms = fwd_bwd()
            tb.append(time.perf_counter() - t0)
        f_ms, b_ms = np.median(tf) * 1e3, np.median(tb) * 1e3
        print(
            f"| {res} | {n} | {f_ms:.0f} | {b_ms:.0f} | {f_ms * 1e6 / n:.0f} | {b_ms * 1e6 / n:.0f} "
            f"| {first:.1f} | {rss_mb():.0f} |",
            flush=True,
        )
        if not all(np.isfinite(x) and x > 0 for x in norms):
            print(f"WARNING: field-alone gradient norms {norms}")


# ---------------------------------------------------------------------------------------------
# 4. finite-difference check
# ---------------------------------------------------------------------------------------------
def check_gradients(mi, mesh, env, args) -> None:
    import drjit as dr
    from field_surface import (
        NeuralBRDFField,
        build_field_scene,
        render_field,
        set_camera,
    )

    from mitexture.render import standard_views

    res, spp = args.check_res, args.check_spp
    cam = standard_views(mesh.center, mesh.radius, res=res)["left_front"]
    field = NeuralBRDFField(mesh.bbox)
    rng = np.random.default_rng(7)
    st = field.state_numpy()
    # a non-trivial field: table entries O(0.3), so the image varies over the surface
    table0 = (rng.uniform(-0.3, 0.3, st["table"].shape)).astype(np.float32)
    weights0 = (st["weights"] * 3.0).astype(np.float32)
    field.set_params(table0, weights0)
    scene = build_field_scene(mi, mesh, env, field)
    set_camera(mi, scene, cam)
    W = mi.TensorXf(
        rng.random((res, res, 4)).astype(np.float32) * np.array([1, 1, 1, 0], np.float32)
    )

    def loss_of(img):
        return dr.sum((img * W).array) / (res * res)

    seed = 4321
    ad = []
    for k in range(args.check_ad_seeds):
        field.set_params(table0, weights0)
        img = render_field(mi, scene, field, spp=spp, seed=seed + 1000 * k)
        dr.backward(loss_of(img))
        ad.append((np.array(dr.grad(field.table)), np.array(dr.grad(field.weights))))
    gt = np.mean([a[0] for a in ad], 0)
    gw = np.mean([a[1] for a in ad], 0)
    lvl = field.encoding.level_offset
    k = args.check_n

    def top(g, lo, hi, n):
        idx = np.arange(lo, hi)
        return [int(i) for i in idx[np.argsort(-np.abs(g[lo:hi]))[:n]]]

    # table: coarse levels 0-5 and mid levels 6-10 (finer cells are hit by too few of the
    # 32x32 pixels' samples for a same-seed FD to see them); weights: each packed block
    picks = [("table", i) for i in top(gt, 0, 2 * lvl(6), k)]
    picks += [("table", i) for i in top(gt, 2 * lvl(6), 2 * lvl(11), max(1, k // 2))]
    from drjit import nn as _nn

    for layer in field.net.layers:
        if isinstance(layer, _nn.Linear):
            for view in (layer.weights, layer.bias):
                picks += [
                    ("weights", i)
                    for i in top(gw, view.offset, view.offset + view.size, max(1, k // 2))
                ]
    print(
        f"\n## gradient check: {res}x{res}, {spp} spp, loss = mean(img * W) (W fixed random), "
        f"AD = mean of {args.check_ad_seeds} seeds, FD central, same primal seed for +/- "
        f"(load avg {loadavg()})"
    )
    print("| param | index | level / block | value | h | AD | AD seed spread | FD | rel. err |")
    print("|---|---|---|---|---|---|---|---|---|")
    errs = []
    blocks = [
        v.offset
        for ly in field.net.layers
        if isinstance(ly, _nn.Linear)
        for v in (ly.weights, ly.bias)
    ]
    for which, i in picks:
        base_t, base_w = table0.copy(), weights0.copy()
        arr = base_t if which == "table" else base_w
        h = args.check_h * max(1.0, abs(float(arr[i])))
        vals = []
        for sgn in (+1, -1):
            a_t, a_w = base_t.copy(), base_w.copy()
            (a_t if which == "table" else a_w)[i] += sgn * h
            field.set_params(a_t, a_w)
            with dr.suspend_grad():
                vals.append(loss_of(render_field(mi, scene, field, spp=spp, seed=seed))[0])
        fd = (vals[0] - vals[1]) / (2 * h)
        g_all = [a[0 if which == "table" else 1][i] for a in ad]
        g = float(np.mean(g_all))
        spread = float(np.std(g_all)) if len(g_all) > 1 else float("nan")
        level = (
            "W1 b1 W2 b2".split()[int(np.searchsorted(blocks, i, side="right")) - 1]
            if which == "weights"
            else ""
        )
        if which == "table":
            v = i // 2
            level = str(max(j for j in range(16) if lvl(j) <= v))
        rel = abs(g - fd) / max(abs(fd), 1e-30)
        errs.append(rel)
        print(
            f"| {which} | {i} | {level} | {float(arr[i]):+.3g} | {h:.2g} | {g:+.4e} | {spread:.2e} | {fd:+.4e} | {rel:.1%} |",
            flush=True,
        )
    print(f"median rel. err {np.median(errs):.1%}, max {np.max(errs):.1%}")
    field.set_params(table0, weights0)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--steps", type=int, default=5, help="timed steps per variant")
    ap.add_argument("--warmup", type=int, default=1, help="steps dropped after the first")
    ap.add_argument("--reps", type=int, default=3, help="repetitions of the field-alone timings")
    ap.add_argument(
        "--ablations",
        action="store_true",
        help="also 1 slot / no cache / stock encoding / per-parameter grads",
    )
    ap.add_argument("--no-render", action="store_true")
    ap.add_argument("--no-field", action="store_true")
    ap.add_argument("--check", action="store_true", help="finite-difference check of B's gradients")
    ap.add_argument("--check-res", type=int, default=32)
    ap.add_argument("--check-spp", type=int, default=1024)
    ap.add_argument("--check-n", type=int, default=4, help="entries of each parameter to check")
    ap.add_argument("--check-h", type=float, default=1e-2)
    ap.add_argument("--check-ad-seeds", type=int, default=4)
    ap.add_argument(
        "--rounds", type=int, default=2, help="processes per render variant, taking turns"
    )
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--target", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument(
        "--warm-cache",
        action="store_true",
        help="use the user's Dr.Jit kernel cache (default: an empty one, so first-step times include compilation)",
    )
    args = ap.parse_args()

    missing = [p for p in (SPOT, HDRI) if not p.exists()]
    if missing:
        print(f"skipped: shared data missing ({', '.join(map(str, missing))})")
        return 0
    if not args.warm_cache and not args.worker:
        os.environ["DRJIT_CACHE_DIR"] = tempfile.mkdtemp(prefix="drjit_cache_")
    if not args.worker:
        print(f"load avg at start {loadavg()}")
        if not args.no_render:
            bench_render(args)  # subprocesses, before this process imports mitsuba

    import mitexture  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before drjit is imported)
    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.mesh import load_mesh
    from mitexture.render import init

    mi = init("llvm_ad_rgb", args.threads)
    import drjit as dr

    mesh = load_mesh(SPOT)
    env = load_envmap(HDRI)
    if args.worker:
        render_worker(mi, mesh, env, args)
        return 0
    print(
        f"mitsuba {mi.__version__}, drjit {dr.__version__}, {dr.thread_count()} Dr.Jit threads, "
        f"{os.cpu_count()} cpus, kernel cache {'user' if args.warm_cache else 'empty (cold)'}, load avg {loadavg()}"
    )
    print(
        f"spot: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces; RSS at start {rss_mb():.0f} MB"
    )
    if not args.no_field:
        bench_field(mi, mesh, args)
    if args.check:
        check_gradients(mi, mesh, env, args)
    print(f"\npeak RSS {rss_mb():.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
