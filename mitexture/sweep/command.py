"""``mitexture sweep GRID.yaml``: run a grid's transfers on Ray or a local pool, then collect
their results."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..errors import MitextureError
from ..files import write_bytes
from .grid import Grid, load_grid
from .run import LOGS, RECORDS, RUNS, is_finished, new_record, read_record


def all_records(grid: Grid, out: Path) -> list[dict]:
    """Every run of the grid, in grid order: its record, or a pending placeholder."""
    return [read_record(out, s.run_id) or new_record(s, "pending", out="") for s in grid.runs]


def _check_out(out: Path, resume: bool) -> None:
    used = [d for d in (RUNS, RECORDS, LOGS) if (out / d).exists()]
    if used and not resume:
        raise MitextureError(
            f"sweep folder {out} already holds runs; use --resume to continue it or pick "
            "another --out"
        )
    if out.exists() and not out.is_dir():
        raise MitextureError(f"--out {out} is a file, not a folder")


def _line(rec: dict) -> str:
    s = rec.get("scores") or {}
    if rec.get("status") == "done":
        parts = [f"colour {s['colour_ratio']:.2f}"] if "colour_ratio" in s else []
        if "patch_ratio" in s:
            parts.append(f"patch {s['patch_ratio']:.2f}")
        if "chroma_detail_ratio" in s:
            parts.append(
                f"detail {s['luminance_detail_ratio']:.2f} / {s['chroma_detail_ratio']:.2f}"
            )
        if "clip_similarity" in s:
            parts.append(f"clip {s['clip_similarity']:.3f}")
        return f"done   {rec['run_id']}: {', '.join(parts)} ({rec.get('seconds', 0):.0f} s)"
    return f"FAILED {rec['run_id']}: {rec.get('error')}"


DRY_RUN_COLUMNS = ("backend", "eps_phi", "rho", "cfg_psi", "cfg_phi", "condition", "texture")
"""What ``--dry-run`` shows of each run's configuration (``TransferConfig.summary``)."""


def dry_run_table(grid: Grid, todo: list) -> list[str]:
    """One aligned line per run: to do or finished, its id, and what it computes (backend,
    eps_phi, rho, the guidance scales of eps_psi and eps_phi, condition, texture), after a
    header line."""
    from .grid import run_config

    summaries: dict = {}
    rows = [("status", "run", *DRY_RUN_COLUMNS)]
    for s in grid.runs:
        key = (s.config_files, s.overrides)  # the seed changes none of the columns
        if key not in summaries:
            summaries[key] = run_config(s).summary()
        info = summaries[key]
        rows.append(
            ("todo" if s in todo else "finished", s.run_id, *(info[c] for c in DRY_RUN_COLUMNS))
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]


def run_sweep(args) -> int:
    """The command: check the grid, run what is not finished, write the summaries. Exits 1
    when any run failed (each failure is in results.csv and ``logs/``), else 0."""
    from tqdm import tqdm

    from .collect import collect, write_results_csv
    from .executors import make_executor

    grid = load_grid(args.grid)
    out = Path(args.out or grid.out or "sweep_out").resolve()
    _check_out(out, args.resume)
    todo = [s for s in grid.runs if not (args.resume and is_finished(out, s.run_id))]
    if args.dry_run:
        for line in dry_run_table(grid, todo):
            print(line)
        print(f"{len(grid.runs)} runs, {len(todo)} to do -> {out}")
        return 0
    executor = make_executor(args.executor, address=args.address, workers=args.workers, runs=todo)
    out.mkdir(parents=True, exist_ok=True)
    for d in (RUNS, RECORDS, LOGS):
        (out / d).mkdir(exist_ok=True)
    write_bytes(out / "grid.yaml", Path(grid.path).read_bytes())  # what produced these results
    n_done = len(grid.runs) - len(todo)
    print(
        f"sweep: {len(grid.runs)} runs ({len(todo)} to do, {n_done} finished) on "
        f"{executor.describe()} -> {out}",
        flush=True,
    )
    failed = 0
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), desc="sweep", unit="run", disable=args.quiet or not todo)
    try:
        if todo:
            for rec in executor.run(todo, str(out)):
                failed += rec.get("status") != "done"
                bar.update(1)
                bar.set_postfix(failed=failed)
                bar.write(_line(rec), file=sys.stdout)
                # the table is current after every run: a long sweep can be read while it goes
                write_results_csv(out / "results.csv", all_records(grid, out))
    finally:
        bar.close()
        records = all_records(grid, out)
        paths = collect(out, records)
    total_failed = sum(r.get("status") != "done" for r in records)
    print(
        f"{len(records) - total_failed} of {len(records)} runs done, {total_failed} failed, "
        f"{time.perf_counter() - t0:.0f} s; wrote {paths['csv']}, {paths['md'].name}, "
        f"{paths['sheet'].name}"
    )
    if total_failed:
        print(f"failed runs: see the error column of results.csv and {out / LOGS}/")
        return 1
    return 0
