"""One run of a sweep, as a worker executes it: transfer (fresh, resumed or skipped), then
evaluation, then its record. Never raises for a failing run: the error is the record.

Layout of a sweep folder::

    OUT/runs/<run_id>/      the run's result folder (the same as ``transfer`` writes)
    OUT/records/<run_id>.json  status (done | failed), error, seconds, scores
    OUT/logs/<run_id>.log   the run's output and, when it failed, the traceback
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import traceback
from pathlib import Path

from ..errors import one_line
from .grid import RunSpec

RUNS, RECORDS, LOGS = "runs", "records", "logs"


def run_dir(sweep_dir: Path, run_id: str) -> Path:
    return Path(sweep_dir) / RUNS / run_id


def record_path(sweep_dir: Path, run_id: str) -> Path:
    return Path(sweep_dir) / RECORDS / f"{run_id}.json"


def read_record(sweep_dir: Path, run_id: str) -> dict | None:
    """The run's record, or None when it has none (never run, or killed before the end)."""
    p = record_path(sweep_dir, run_id)
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def is_finished(sweep_dir: Path, run_id: str) -> bool:
    """Finished = recorded as done and its result folder complete (``--resume`` skips it)."""
    from ..pipeline.result import is_complete

    rec = read_record(sweep_dir, run_id)
    return bool(rec and rec.get("status") == "done" and is_complete(run_dir(sweep_dir, run_id)))


def new_record(spec: RunSpec, status: str, error: str = "", **extra) -> dict:
    """A run's record with its identifying fields; the one shape every writer and reader of
    ``records/`` and results.csv shares."""
    return {
        "run_id": spec.run_id,
        "photos": spec.photos,
        "photos_dir": spec.photos_dir,
        "mesh": spec.mesh,
        "envmap": spec.envmap,
        "preset": spec.preset,
        "seed": spec.seed,
        "status": status,
        "error": error,
        "seconds": 0.0,
        "scores": {},
        **extra,
    }


def execute_run(spec: dict, sweep_dir: str) -> dict:
    """Run ``spec`` (a :meth:`RunSpec.as_dict`) into ``sweep_dir`` and return its record.

    A complete result folder is only evaluated (a sweep killed during evaluation); a folder
    with a checkpoint resumes from it; anything else starts afresh. The record is written
    atomically last, so a record saying ``done`` always has its complete result beside it.
    """
    from ..files import write_json
    from ..pipeline.result import is_complete

    s = RunSpec.from_dict(spec)
    sweep_dir = Path(sweep_dir)
    out = run_dir(sweep_dir, s.run_id)
    log = sweep_dir / LOGS / f"{s.run_id}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    rec = new_record(
        s,
        "failed",
        stage="transfer",
        transfer_s=0.0,
        evaluate_s=0.0,
        resumed=False,
        out=str(out),
        host=os.uname().nodename if hasattr(os, "uname") else "",
    )
    t0 = time.perf_counter()
    with open(log, "a") as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
        print(f"== {s.run_id} ({time.strftime('%Y-%m-%d %H:%M:%S')})", flush=True)
        try:
            from ..pipeline.transfer import run_transfer
            from .grid import run_config

            if not is_complete(out):
                resume = (out / "checkpoints" / "state.pt").is_file()
                rec["resumed"] = resume
                cfg = run_config(s)
                metrics = run_transfer(
                    s.photos_dir,
                    s.mesh_path,
                    s.envmap_path,
                    out,
                    cfg,
                    masks_dir=s.masks_dir,
                    resume=resume,
                    overwrite=not resume,
                    progress=False,
                )
            else:
                metrics = json.loads((out / "metrics.json").read_text())
            rec["transfer_s"] = float((metrics.get("timings") or {}).get("total_s", 0.0))
            rec["stage"] = "evaluate"
            from ..evaluate.suite import evaluate_run, flat_scores

            te = time.perf_counter()
            ev = evaluate_run(
                out,
                s.photos_dir,
                masks_dir=s.masks_dir,
                envmaps=s.eval_envmaps,
                clip=s.eval_clip,
                res=s.eval_res,
                spp=s.eval_spp,
            )
            rec["evaluate_s"] = time.perf_counter() - te
            write_json(out / "evaluation.json", ev)
            rec["scores"] = flat_scores(ev)
            rec["notes"] = list(ev.get("notes") or [])
            rec["status"], rec["stage"] = "done", ""
        except Exception as exc:  # the run failed; the sweep goes on
            rec["error"] = one_line(exc)
            traceback.print_exc()
        rec["seconds"] = rec["transfer_s"] + rec["evaluate_s"] or time.perf_counter() - t0
        print(f"== {rec['status']} {rec['error']}", flush=True)
    write_json(record_path(sweep_dir, s.run_id), rec)
    return rec
