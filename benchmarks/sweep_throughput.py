"""Throughput of ``mitexture sweep``: 4 quick runs with 1 worker (2 threads per run) against
2 workers (1 thread each), on the local pool and on a local Ray cluster.

Each configuration runs the same grid (2 shared photo sets x Spot x 2 seeds, the quick preset)
into its own folder with an empty prior cache, so every run trains its prior, renders,
distils and is evaluated. Prints wall time, runs per minute and the speed-up over the first
configuration measured in the same invocation.

    .venv/bin/python benchmarks/sweep_throughput.py [--executors local,ray] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--executors", default="local,ray")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "mitexture_sweep_bench"))
    ap.add_argument("--sets", default="backpack,teapot")
    args = ap.parse_args()
    if not (DATA / "photos").is_dir():
        print(f"skipped: {DATA / 'photos'} not found")
        return 0
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    results = []
    for executor in [e for e in args.executors.split(",") if e]:
        for workers, cpus in ((1, 2), (2, 1)):
            name = f"{executor}_w{workers}"
            grid = {
                "photos": {s: str(DATA / "photos" / s) for s in args.sets.split(",")},
                "meshes": {"spot": str(DATA / "meshes" / "spot" / "spot.obj")},
                "base": str(ROOT / "configs" / "quick.yaml"),
                "seeds": [0, 1],
                "evaluate": {"res": 96, "spp": 8, "clip": "none"},
                "resources": {"cpus": cpus},
            }
            gpath = work / f"{name}.yaml"
            gpath.write_text(yaml.safe_dump(grid, sort_keys=False))
            out = work / name
            subprocess.run(["rm", "-rf", str(out), str(work / f"cache_{name}")], check=True)
            env = dict(os.environ, MITEXTURE_CACHE=str(work / f"cache_{name}"))
            cmd = [sys.executable, "-m", "mitexture", "sweep", str(gpath), "--quiet"]
            cmd += ["--executor", executor, "--workers", str(workers), "--out", str(out)]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                print(proc.stdout[-2000:], proc.stderr[-2000:])
                return 1
            results.append((name, workers, cpus, wall))
            print(f"{name}: {wall:.1f} s, {4 / wall * 60:.2f} runs/min", flush=True)
    base = results[0][3]
    print("\n| executor | workers | threads per run | wall s | runs / min | speed-up |")
    print("|---|---|---|---|---|---|")
    for name, w, c, wall in results:
        print(
            f"| {name.split('_')[0]} | {w} | {c} | {wall:.1f} | {4 / wall * 60:.2f} | "
            f"{base / wall:.2f}x |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
