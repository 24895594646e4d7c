"""The result folder of a run while it is being written: the result contract in one place.

Layout (docs/conventions.md)::

    OUT/checkpoints/   config.yaml (resolved), mesh.npz (the mesh as used), run.json (inputs),
                       state.pt (resume state; tensors and plain data only)
    OUT/inputs/        what the run saw (masks, contact sheet), when the loop writes them
    OUT/config.yaml  textures/  model.glb  model.obj  model.mtl  scene.xml  mesh.ply
    OUT/envmap.hdr|exr  renders/  metrics.json (written last)

While a run is going, ``OUT`` holds only ``checkpoints/`` (and ``inputs/``); the final files
are written at the end, each atomically, and ``metrics.json`` last: a folder without it is
never a complete result. A run that fails before its first checkpoint leaves nothing behind
in a folder it created; a later failure keeps the last good checkpoint to resume from.

:class:`RunFolder` is the only writer of this layout; :mod:`mitexture.pipeline.result` is its
typed reader.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .. import files
from ..assets import MeshData
from ..errors import MitextureError, one_line

CKPT = "checkpoints"
"""The resume state's folder inside a result."""
STATE = "state.pt"
CONFIG = "config.yaml"
MESH = "mesh.npz"
RUN = "run.json"
METRICS = "metrics.json"
RENDERS = "renders"
INPUTS = "inputs"
ENVMAP_EXTS = (".hdr", ".exr")
LOCK = ".lock"
"""Held (an OS file lock) by the run writing the folder, for the run's life."""
OWNED = (
    CKPT, INPUTS, CONFIG, "textures", "model.glb", "model.obj", "model.mtl", "scene.xml",
    "mesh.ply", "envmap.hdr", "envmap.exr", RENDERS, METRICS, LOCK,
    # what the result commands derive beside the run's own files
    "relight", "exports", "evaluation.json", "evaluation_views",
)  # fmt: skip
"""What the result contract owns in ``OUT``: the only names ``--overwrite`` removes."""


def is_result_folder(path: str | Path) -> bool:
    """Whether ``path`` is recognisably a mitexture result (finished or not)."""
    path = Path(path)
    return (path / CKPT / RUN).is_file() or (
        (path / METRICS).is_file() and (path / CONFIG).is_file()
    )


def digest(*parts) -> str:
    """A short sha256 over arrays, strings and bytes (the identity of a run's inputs)."""
    import hashlib

    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(str((p.dtype.str, p.shape)).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        elif isinstance(p, bytes):
            h.update(p)
        else:
            h.update(str(p).encode())
        h.update(b"\0")
    return h.hexdigest()[:20]


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


RESUMABLE_CHANGES = ("optim.steps",)
"""Configuration keys a resumed run may change (explicitly, and recorded in run.json)."""


def is_complete(out: str | Path) -> bool:
    """A complete result has its metrics.json (written last)."""
    return (Path(out) / METRICS).is_file()


def save_mesh(path: Path, mesh: MeshData) -> None:
    """The exact mesh a run used (uvs included), so export/relight need not re-read inputs."""
    buf = io.BytesIO()
    np.savez(
        buf,
        vertices=mesh.vertices,
        faces=mesh.faces,
        uv=mesh.uv,
        normals=mesh.normals,
        source=np.array(mesh.source),
        key=np.array(mesh.key),
    )
    files.write_bytes(path, buf.getvalue())


def load_mesh(path: Path) -> MeshData:
    """Inverse of :func:`save_mesh`; one-line errors for a missing or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise MitextureError(f"result has no mesh state: {path} missing")
    try:
        with np.load(path) as d:
            return MeshData(
                d["vertices"], d["faces"], d["uv"], d["normals"], str(d["source"]), str(d["key"])
            )
    except Exception as exc:
        raise MitextureError(f"mesh state {path} is unreadable ({one_line(exc)})") from None


def load_state(path: Path) -> dict:
    """A checkpoint's state: tensors and plain data only (``weights_only``: a checkpoint is
    never a way to run code)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise MitextureError(f"no checkpoint: {path} missing")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise MitextureError(
            f"checkpoint {path} is unreadable ({one_line(exc)}); start the run again "
            "with --overwrite"
        ) from None


def check_in_view(renderer, mesh: MeshData) -> None:
    """Refuse a mesh that the standard views do not show (rather than optimise nothing and
    report four blank renders as a result)."""
    from ..render.camera import standard_views

    for cam in standard_views(mesh.center, mesh.radius, res=48).values():
        if renderer.render_aov(cam, spp=1)["mask"].max() > 0.5:
            return
    raise MitextureError(
        f"the mesh does not show in its renders (bounding radius {mesh.radius:.3g} around "
        f"{np.round(mesh.center, 3).tolist()}): check its units and faces"
    )


class RunFolder:
    """``OUT`` of one ``fit`` or ``transfer`` run, from its checks to its ``metrics.json``.

    Use (the commands do it once, in :class:`~mitexture.pipeline.run_template.RunTemplate`)::

        run = RunFolder(out, "fit")
        run.check(resume=..., overwrite=..., inputs=[...])  # nothing written yet
        saved = run.saved_config(FitConfig)     # a resumed run keeps its own config
        ... read and check every input, compute their digests ...
        with run.writing(overwrite=...):        # the lock, the clearing, clean-up on failure
            run.record_inputs(cfg, mesh, paths, digests)   # or run.check_resume(...)
            ... optimise, run.save_state(state) at each checkpoint ...
            run.finalize(renderer, mesh, maps, cfg, metrics, envmap_path=..., t_start=...)

    Guarantees: ``--overwrite`` removes only what the contract owns (:data:`OWNED`), in a
    folder that is a mitexture result or empty, and never a folder that holds the run's
    inputs; one writer at a time (:data:`LOCK`, released by the OS however the writer
    dies); ``--resume`` continues only the same run (same inputs, same configuration but
    for :data:`RESUMABLE_CHANGES`).
    """

    def __init__(self, path: str | Path, command: str):
        self.path = Path(path)
        self.command = command
        self.ckpt = self.path / CKPT
        self._created = False

    @property
    def state_path(self) -> Path:
        return self.ckpt / STATE

    def has_checkpoint(self) -> bool:
        return self.state_path.is_file()

    def is_complete(self) -> bool:
        return is_complete(self.path)

    # -- before anything is written -----------------------------------------------------------
    def check(self, *, resume: bool, overwrite: bool, inputs=()) -> None:
        """Refuse what cannot go on: a folder that holds an input of the run, nothing to
        resume, a folder that is not ours to fill or replace, a run already writing it."""
        out = self.path.resolve()
        for p in inputs:
            if p is None:
                continue
            p = Path(p).resolve()
            if p == out or out in p.parents:
                raise MitextureError(
                    f"output folder {self.path} holds the run's input {p}: choose another --out"
                )
        if self.path.exists() and not self.path.is_dir():
            raise MitextureError(f"output {self.path} exists and is not a folder")
        if resume:
            if not is_result_folder(self.path):
                raise MitextureError(f"--resume: {self.path} is not a mitexture result")
            if self.is_complete() and not self.has_checkpoint():
                raise MitextureError(f"{self.path} holds a finished result; nothing to resume")
            self.check_unlocked()
            return
        if not (self.path.is_dir() and any(self.path.iterdir())):
            return
        if not is_result_folder(self.path):
            raise MitextureError(
                f"output folder {self.path} is not empty and not a mitexture result: "
                "choose an empty or new --out (--overwrite only replaces results)"
            )
        if not overwrite:
            how = "--resume to continue it, " if not self.is_complete() else ""
            raise MitextureError(
                f"output folder {self.path} holds a result; use {how}--overwrite to replace it"
            )
        self.check_unlocked()

    def check_unlocked(self) -> None:
        """Refuse at once when another run is writing the folder (cheap; writing() locks)."""
        if (self.path / LOCK).is_file():
            with self._lock():
                pass

    @contextlib.contextmanager
    def _lock(self):
        try:
            with files.lock(self.path / LOCK, wait=False):
                yield
        except files.Locked as exc:
            raise MitextureError(
                f"another mitexture run ({exc.holder}) is writing {self.path}: wait for it to "
                "finish, or stop it, or choose another --out"
            ) from None

    def saved_config(self, cls):
        """The configuration a run was started with (None when there is none)."""
        from ..config import load_saved_config

        saved = self.ckpt / CONFIG
        return load_saved_config(cls, saved) if saved.is_file() else None

    def saved_inputs(self) -> dict:
        """checkpoints/run.json (empty when there is none)."""
        return read_run_record(self.ckpt)

    def load_state(self) -> dict | None:
        """The checkpoint's state (see :func:`load_state`); None for a run killed before its
        first checkpoint (it starts again from step 0 with its recorded configuration)."""
        return load_state(self.state_path) if self.has_checkpoint() else None

    # -- while the run goes -------------------------------------------------------------------
    @contextlib.contextmanager
    def writing(self, *, overwrite: bool = False) -> Iterator[RunFolder]:
        """The block that writes the run, holding the folder's lock throughout. An
        ``overwrite`` first removes what the contract owns (anything else stays). On any
        failure (errors, Ctrl-C) a folder this run created and that holds no checkpoint is
        removed; otherwise the last checkpoint stays for ``--resume``."""
        self._created = not self.path.exists()
        self.path.mkdir(parents=True, exist_ok=True)
        try:
            with self._lock():
                if overwrite:
                    for name in OWNED:
                        target = self.path / name
                        if name == LOCK or not (target.exists() or target.is_symlink()):
                            continue
                        if target.is_dir() and not target.is_symlink():
                            shutil.rmtree(target)
                        else:
                            target.unlink()
                self.ckpt.mkdir(parents=True, exist_ok=True)
                yield self
        except BaseException:
            if self._created and not self.has_checkpoint():
                shutil.rmtree(self.path, ignore_errors=True)
            raise

    def record_inputs(self, cfg, mesh: MeshData, paths: dict, digests: dict) -> None:
        """The resolved config, the mesh as used and the run's inputs (paths and digests),
        in ``checkpoints/``."""
        from ..config import save_config, to_dict

        save_config(cfg, self.ckpt / CONFIG)
        save_mesh(self.ckpt / MESH, mesh)
        files.write_json(
            self.ckpt / RUN,
            {
                "command": self.command,
                **paths,
                "digests": digests,
                "config_digest": digest(sorted(_flat(to_dict(cfg)).items())),
                "changes": [],
            },
        )

    def check_resume(self, saved_cfg, cfg, digests: dict) -> None:
        """Refuse to continue another run: inputs whose digests differ from the recorded
        ones, configuration keys other than :data:`RESUMABLE_CHANGES` that differ from the
        run's. Allowed changes are recorded in run.json (with the step they took effect)."""
        from ..config import save_config, to_dict

        run = self.saved_inputs()
        recorded = run.get("digests") or {}
        differ = [k for k, v in digests.items() if k in recorded and recorded[k] != v]
        if differ:
            what = ", ".join(
                f"{k} ({Path(run.get(k) or '').name or k} was recorded)" for k in differ
            )
            raise MitextureError(
                f"--resume with other inputs than the run's: {what}; start a new run instead"
            )
        a, b = _flat(to_dict(saved_cfg)), _flat(to_dict(cfg))
        changed = sorted(k for k in a if a[k] != b.get(k))
        refused = [k for k in changed if k not in RESUMABLE_CHANGES]
        if refused:
            what = ", ".join(f"{k} {a[k]!r} -> {b.get(k)!r}" for k in refused[:4])
            raise MitextureError(
                f"--resume with another configuration than the run's: {what}; "
                "resume without the change or start a new run"
            )
        if self.is_complete():
            if not changed:
                raise MitextureError(
                    f"{self.path} holds a finished result; nothing to resume "
                    "(--resume --steps N trains it further)"
                )
            (self.path / METRICS).unlink()  # no longer the final result: it will be again
        if changed:
            state = self.load_state()
            at = int(state["step"]) if state else 0
            run.setdefault("changes", []).extend(
                {"key": k, "from": a[k], "to": b[k], "at_step": at} for k in changed
            )
            run["config_digest"] = digest(sorted(b.items()))
            save_config(cfg, self.ckpt / CONFIG)
            files.write_json(self.ckpt / RUN, run)

    def start(self, cfg, mesh: MeshData, paths: dict, digests: dict, *, resume: bool):
        """Inside :meth:`writing`: record a new run's inputs, or check that a resumed run is
        the same run (:meth:`check_resume`). Returns the checkpoint state to continue from
        (None: from step 0, also for a run killed before its first checkpoint)."""
        if not resume:
            self.record_inputs(cfg, mesh, paths, digests)
            return None
        self.check_resume(self.saved_config(type(cfg)), cfg, digests)
        return self.load_state()

    def save_state(self, state: dict) -> None:
        """A checkpoint, atomically (a kill mid-write keeps the previous one)."""
        files.save_torch(self.state_path, state)

    # -- the end ------------------------------------------------------------------------------
    def finalize(
        self,
        renderer,
        mesh: MeshData,
        maps: dict,
        cfg,
        metrics: dict,
        *,
        envmap_path,
        t_start,
        exposure: float = 1.0,
    ) -> None:
        """Write textures, exports, standard renders (their linear RGB times ``exposure``,
        the camera's; the exports keep the envmap as given) and config, then (last)
        metrics.json."""
        from ..config import save_config
        from ..display import save_render_png
        from ..export import export_all
        from ..render.camera import standard_views
        from ..render.exposure import expose
        from ..texture.dilate import chart_mask

        t0 = time.perf_counter()
        out = self.path
        # the result carries its own envmap so scene.xml and relighting need nothing outside it
        env_copy = out / ("envmap" + Path(envmap_path).suffix.lower())
        files.write_bytes(env_copy, Path(envmap_path).read_bytes())
        export_all(
            out,
            mesh,
            maps,
            envmap_path=str(env_copy),
            envmap_scale=cfg.envmap.scale,
            envmap_rotation_deg=cfg.envmap.rotation_deg,
            max_depth=cfg.render.max_depth,
            dilate_coverage=chart_mask(mesh, cfg.texture.res),
        )
        rc = cfg.render
        views = {
            name: renderer.render_image(maps, cam, spp=rc.views_spp, seed=1)
            for name, cam in standard_views(mesh.center, mesh.radius, res=rc.views_res).items()
        }
        if not any((img[..., 3] > 0.5).any() for img in views.values()):
            raise MitextureError("the result's renders show no object: no result is written")
        for name, img in views.items():
            save_render_png(out / RENDERS / f"{name}.png", expose(img, exposure))
        save_config(cfg, out / CONFIG)
        metrics.setdefault("timings", {})["export_s"] = time.perf_counter() - t0
        metrics["timings"]["total_s"] = time.perf_counter() - t_start
        files.write_json(out / METRICS, metrics)


def read_run_record(ckpt: Path) -> dict:
    """``ckpt/run.json``, the run's inputs and changes (empty when there is none); a damaged
    one is a one-line error."""
    import json

    p = Path(ckpt) / RUN
    if not p.is_file():
        return {}
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise MitextureError(f"{p} is unreadable ({one_line(exc)})") from None
    if not isinstance(data, dict):
        raise MitextureError(f"{p} does not describe a run")
    return data
