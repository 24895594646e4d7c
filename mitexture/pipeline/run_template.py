"""The skeleton every optimisation command shares (``fit``, ``transfer``): one result folder
from its checks to its ``metrics.json``, with the loop in between.

A command is a :class:`RunTemplate` subclass that fills in what differs; the template does
the rest, in this order:

1. :meth:`RunFolder.check <mitexture.pipeline.run_folder.RunFolder.check>` (nothing written),
   then the configuration: the caller's, or with ``resume`` the run's own, else
   :meth:`~RunTemplate.default_config`;
2. :meth:`~RunTemplate.load_inputs`: every input read and checked, and their digests, before
   anything is written (``load_s``);
3. inside :meth:`RunFolder.writing <mitexture.pipeline.run_folder.RunFolder.writing>` (the
   lock; clean-up of a run that dies before its first checkpoint):
   :meth:`~RunTemplate.prepare_folder`, the run's inputs recorded or a resume checked
   (``run.start``), the renderer (``make_renderer``) and :func:`check_in_view`;
4. :meth:`~RunTemplate.build`: the texture, its Trainer and the objective; a resumed run
   loads the checkpoint into both (the objective when it has ``load_state_dict``);
5. ``trainer.run`` (``optimize_s``), checkpointing the Trainer's state, the objective's
   ``state_dict()`` when it has one, :meth:`~RunTemplate.checkpoint_extras`, the command and
   the configuration; Ctrl-C and SIGTERM checkpoint the step in flight (the Trainer);
6. the bake, :meth:`~RunTemplate.metrics`, and ``run.finalize`` (the result's files, then
   ``metrics.json`` last: a run that does not finish never leaves one).

A new loop fills it in like this (``FitRun`` in :mod:`mitexture.pipeline.fit` is the
smallest example, ``TransferRun`` in :mod:`mitexture.pipeline.transfer` adds a stage)::

    class MyRun(RunTemplate):
        command, desc, config_type = "mine", "optimise", MyConfig

        def load_inputs(self):       # -> (mesh, envmap, digests); keep the rest on self
            ...                      # self.cfg is resolved, self.inputs holds the paths
        def build(self, renderer, mesh):             # -> (trainer, objective)
            ...
        def metrics(self, renderer, trainer, maps):  # the command's own metrics.json keys
            ...

and its command is ``MyRun(out, cfg, {"photos": ..., "mesh": ..., "envmap": ...},
resume=..., overwrite=..., progress=...).execute()``: the named input paths are checked
against ``--out`` and recorded, resolved, in ``run.json`` (``envmap`` is the one the result
copies). A stage of its own before the loop goes into metrics.json's timings with ``with
self.timed("stage_s"): ...``. Everything a step draws must stay a function of (seed, step),
so that ``--resume`` continues exactly.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path


class RunTemplate:
    """One ``fit``-like command: a result folder around a Trainer loop (module docstring)."""

    command: str
    """The command's name: the result's ``run.json``, checkpoints and ``metrics.json``."""
    desc: str = "optimise"
    """The progress bar's label."""
    config_type: type
    """The configuration's class (a resumed run reads its own back as this)."""

    def __init__(
        self,
        out,
        cfg,
        inputs: dict,
        *,
        resume: bool = False,
        overwrite: bool = False,
        progress: bool = True,
    ):
        self.out, self.cfg, self.inputs = out, cfg, dict(inputs)
        self.resume, self.overwrite, self.progress = resume, overwrite, progress
        self.timings: dict = {}
        self.folder = None  # the RunFolder, once execute() made it

    # -- what a command fills in --------------------------------------------------------------
    def default_config(self):
        """The configuration of a run given none (and not resuming one)."""
        return self.config_type()

    def load_inputs(self):
        """Read and check every input (``self.cfg`` is resolved); nothing may be written
        yet. Returns (mesh, envmap, digests); keep whatever else the run needs on self."""
        raise NotImplementedError

    def prepare_folder(self, run, envmap) -> None:
        """Inside the writing block, before the inputs are recorded (default: nothing)."""

    def build(self, renderer, mesh):
        """(trainer, objective) for a fresh start; a resume's state is loaded afterwards."""
        raise NotImplementedError

    def checkpoint_extras(self) -> dict:
        """What a checkpoint holds besides the Trainer's and the objective's state."""
        return {}

    def metrics(self, renderer, trainer, maps) -> dict:
        """The command's keys of metrics.json, after ``command`` and before ``curve``."""
        return {}

    def view_exposure(self) -> float:
        """The camera exposure of the result's standard renders (``renders/``): the
        multiplier on their linear RGB (default 1: the envmap's brightness as given)."""
        return 1.0

    # -- the template ---------------------------------------------------------------------------
    @contextlib.contextmanager
    def timed(self, key: str):
        """Time the block into metrics.json's ``timings[key]`` (seconds)."""
        t0 = time.perf_counter()
        yield
        self.timings[key] = time.perf_counter() - t0

    def execute(self) -> dict:
        """Run the command; returns the metrics written to metrics.json."""
        from ..config import to_dict
        from ..render.bridge import make_renderer
        from .run_folder import RunFolder, check_in_view

        t_start = time.perf_counter()
        run = self.folder = RunFolder(self.out, self.command)
        run.check(resume=self.resume, overwrite=self.overwrite, inputs=list(self.inputs.values()))
        if self.cfg is None:
            saved = run.saved_config(self.config_type) if self.resume else None
            self.cfg = saved or self.default_config()
        cfg = self.cfg
        # every input is read and checked before anything is written
        mesh, envmap, digests = self.load_inputs()
        self.timings["load_s"] = time.perf_counter() - t_start

        with run.writing(overwrite=self.overwrite and not self.resume):
            self.prepare_folder(run, envmap)
            paths = {k: str(Path(p).resolve()) if p else None for k, p in self.inputs.items()}
            state = run.start(cfg, mesh, paths, digests, resume=self.resume)
            renderer = make_renderer(
                mesh, envmap, cfg.render, cfg.envmap, texture_res=cfg.texture.res
            )
            check_in_view(renderer, mesh)
            trainer, objective = self.build(renderer, mesh)
            if state is not None:
                trainer.load_state_dict(state)
                if hasattr(objective, "load_state_dict"):
                    objective.load_state_dict(state)

            def checkpoint():
                own = objective.state_dict() if hasattr(objective, "state_dict") else {}
                run.save_state(
                    {
                        **trainer.state_dict(),
                        "command": self.command,
                        **own,
                        **self.checkpoint_extras(),
                        "config": to_dict(cfg),
                    }
                )

            with self.timed("optimize_s"):
                trainer.run(
                    objective, on_checkpoint=checkpoint, progress=self.progress, desc=self.desc
                )
            maps = trainer.final_texture().bake()
            metrics = {
                "command": self.command,
                **self.metrics(renderer, trainer, maps),
                "curve": trainer.curve,
                "timings": {**self.timings, **trainer.timings.as_dict()},
            }
            envmap_path = self.inputs["envmap"]  # the result's own copy is made of it
            run.finalize(
                renderer,
                mesh,
                maps,
                cfg,
                metrics,
                envmap_path=envmap_path,
                t_start=t_start,
                exposure=self.view_exposure(),
            )
            return metrics
