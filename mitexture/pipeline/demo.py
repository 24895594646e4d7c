"""``mitexture demo``: the bundled real photos onto a bundled mesh, relit, scored, reported.

Everything it reads ships in ``scenes/`` (:mod:`mitexture.scenes`): the photos are copied to
``OUT/inputs/photos``, the transfer runs with the tiny backend's defaults into
``OUT/result`` (only the step counts are the demo's own, to keep a cold run inside its time
budget, see :data:`DEMO`), the result is relit under a second envmap with a turntable, scored
with the appearance metric and both baselines under the run's envmap and relit under the
second one, and ``OUT/report.html`` shows it all.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import MitextureError

OWNED = {"inputs", "result", "report.html"}
"""What a demo writes into its folder: running it again replaces exactly these."""


@dataclass(frozen=True)
class DemoSettings:
    """The demo's choice of inputs from ``scenes/`` and the few settings that are its own."""

    photos: str = "bear_plushie"
    """Photo set (``scenes/photos/<name>``)."""
    mesh: str = "spot"
    """Target mesh (a key of :data:`mitexture.scenes.MESHES`)."""
    envmap: str = "mud_road_puresky"
    """The run's envmap: the soft sky."""
    relight_envmap: str = "studio_small_03"
    """The second envmap, for relighting: studio lamps (scaled to the run's mean luminance)."""
    overrides: tuple[str, ...] = ()
    """``--set`` overrides on top of the defaults (the step counts for the time budget)."""
    turntable: int = 24
    """Frames of the relit turntable GIF."""
    relight_res: int = 256
    relight_spp: int = 32
    eval_res: int = 192
    eval_spp: int = 16


DEMO = DemoSettings(overrides=("optim.steps=250",))
"""What ``mitexture demo`` runs. The demo's bar is 5 minutes for everything from a cold cache
on 2 cores, so it distils for 250 steps instead of the default's 400; the prior trains as by
default (750 steps; measurements in ``benchmarks/README.md``)."""


def prepare_out(out: Path) -> None:
    """Make ``out`` ready for a demo: an earlier demo's output there is replaced (only what a
    demo writes); any other non-empty folder is refused."""
    if out.exists() and not out.is_dir():
        raise MitextureError(f"--out {out} is a file: choose a folder")
    if out.is_dir() and any(out.iterdir()):
        if not {p.name for p in out.iterdir()} <= OWNED:
            raise MitextureError(
                f"output folder {out} is not empty and not a demo's output: choose an empty "
                "or new --out"
            )
        for name in OWNED:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()


def copy_photos(settings: DemoSettings, folder: Path) -> Path:
    """Copy the bundled photo set into ``folder`` (the report shows them from there)."""
    from ..assets.photos import image_files
    from ..scenes import photos

    folder.mkdir(parents=True, exist_ok=True)
    for p in image_files(photos(settings.photos)):
        shutil.copyfile(p, folder / p.name)
    return folder


def run_demo(
    out: str | Path,
    settings: DemoSettings = DEMO,
    *,
    steps: int | None = None,
    progress: bool = True,
) -> dict:
    """Run the demo into ``out``; returns {'report', 'result', 'metrics', 'evaluation',
    'scores', 'seconds'}: ``evaluation`` is ``evaluate_run``'s dict (the metric under the
    run's envmap and relit under the second one), ``scores`` its ``appearance`` (both None
    when the metric failed: the report is written without it)."""
    from ..assets.envmap import envmap_mean_luminance, load_envmap
    from ..config import load_transfer_config
    from ..scenes import MESHES, PHOTO_CREDIT, envmap, mesh
    from .relight import relight
    from .report import write_report
    from .transfer import run_transfer

    t0 = time.perf_counter()
    out = Path(out)
    prepare_out(out)
    overrides = list(settings.overrides) + ([f"optim.steps={steps}"] if steps else [])
    cfg = load_transfer_config(None, overrides)  # checked before anything is written
    env_path, relight_path = envmap(settings.envmap), envmap(settings.relight_envmap)
    photos = copy_photos(settings, out / "inputs" / "photos")
    res = out / "result"
    metrics = run_transfer(photos, mesh(settings.mesh), env_path, res, cfg, progress=progress)
    # the second light at the run's brightness: the studio's lamps are 6x the sky's
    scale = envmap_mean_luminance(load_envmap(env_path)) / envmap_mean_luminance(
        load_envmap(relight_path)
    )
    t1 = time.perf_counter()
    relit = relight(
        res,
        [relight_path],
        res=settings.relight_res,
        spp=settings.relight_spp,
        scale=scale,
        turntable=settings.turntable,
        progress=progress,
    )
    t2 = time.perf_counter()
    evaluation = None
    try:
        from ..evaluate.suite import evaluate_run

        evaluation = evaluate_run(
            res,
            photos,
            masks_dir=res / "inputs" / "masks",
            relight_envmap=relight_path,  # the second light, at any brightness: exposed
            clip=None,  # the report shows the offline metric only
            res=settings.eval_res,
            spp=settings.eval_spp,
            views_dir=res / "evaluation_views",
        )
    except MitextureError as exc:  # the report is still useful without the metric
        print(f"(appearance metric skipped: {exc})")
    t3 = time.perf_counter()
    # the transfer's own phases come from metrics.json; the demo adds its last two and the
    # whole (the report itself takes well under a second)
    timings = {"relight_s": t2 - t1, "evaluate_s": t3 - t2, "demo_s": t3 - t0}
    notes = {
        "photos": f"scenes/photos/{settings.photos}",
        "mesh": f"scenes/{MESHES[settings.mesh]}",
        "envmap": env_path.name,
        "relight_envmap": f"{relight_path.name} (scale {scale:.3g})",
        "settings": ", ".join(overrides) or "(defaults)",
    }
    report = write_report(
        out, res, photos, relit, metrics, evaluation, extra_timings=timings, about=notes,
        credit=PHOTO_CREDIT,
    )  # fmt: skip
    return {
        "report": report,
        "result": res,
        "metrics": metrics,
        "evaluation": evaluation,
        "scores": evaluation["appearance"] if evaluation else None,
        "seconds": time.perf_counter() - t0,
    }
