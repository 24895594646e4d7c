"""The result folder of a run while it is being written: the result contract in one place.

Layout (DESIGN.md)::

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


class RunFolder:
    """``OUT`` of one ``fit`` or ``transfer`` run, from its checks to its ``metrics.json``.

    Use::

        run = RunFolder(out, "fit")
        run.check(resume=..., overwrite=...)   # before any input is read: nothing written
        cfg = run.saved_config(FitConfig) or cfg   # a resumed run keeps its own config
        ... read and check every input ...
        with run.writing(overwrite=...):       # clears an --overwrite target, cleans up on failure
            run.record_inputs(cfg, mesh, {...})
            ... optimise, run.save_state(state) at each checkpoint ...
            run.finalize(renderer, mesh, maps, cfg, metrics, envmap_path=..., t_start=...)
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
    def check(self, *, resume: bool, overwrite: bool) -> None:
        """Refuse what cannot go on (nothing to resume, a folder that is not ours to fill)."""
        if resume:
            if not self.has_checkpoint():
                if self.is_complete():
                    raise MitextureError(f"{self.path} holds a finished result; nothing to resume")
                raise MitextureError(f"--resume: no checkpoint in {self.ckpt}")
            return
        if self.path.exists() and not self.path.is_dir():
            raise MitextureError(f"output {self.path} exists and is not a folder")
        if self.path.is_dir() and any(self.path.iterdir()) and not overwrite:
            raise MitextureError(
                f"output folder {self.path} is not empty; use --overwrite to replace it or --resume"
            )

    def saved_config(self, cls):
        """The configuration a checkpointed run was started with (None when there is none)."""
        from ..config import load_config

        saved = self.ckpt / CONFIG
        return load_config(cls, saved) if saved.is_file() else None

    def load_state(self) -> dict:
        """The checkpoint's state (see :func:`load_state`)."""
        return load_state(self.state_path)

    # -- while the run goes -------------------------------------------------------------------
    @contextlib.contextmanager
    def writing(self, *, overwrite: bool = False) -> Iterator[RunFolder]:
        """The block that writes the run. An ``overwrite`` clears the folder first. On any
        failure (errors, Ctrl-C) a folder this run created and that holds no checkpoint is
        removed; otherwise the last checkpoint stays for ``--resume``."""
        if overwrite and self.path.is_dir():
            shutil.rmtree(self.path)
        self._created = not self.path.exists()
        self.ckpt.mkdir(parents=True, exist_ok=True)
        try:
            yield self
        except BaseException:
            if self._created and not self.has_checkpoint():
                shutil.rmtree(self.path, ignore_errors=True)
            raise

    def record_inputs(self, cfg, mesh: MeshData, inputs: dict) -> None:
        """The resolved config, the mesh as used and the run's inputs, in ``checkpoints/``."""
        from ..config import save_config

        save_config(cfg, self.ckpt / CONFIG)
        save_mesh(self.ckpt / MESH, mesh)
        files.write_json(self.ckpt / RUN, {"command": self.command, **inputs})

    def save_state(self, state: dict) -> None:
        """A checkpoint, atomically (a kill mid-write keeps the previous one)."""
        files.save_torch(self.state_path, state)

    # -- the end ------------------------------------------------------------------------------
    def finalize(
        self, renderer, mesh: MeshData, maps: dict, cfg, metrics: dict, *, envmap_path, t_start
    ) -> None:
        """Write textures, exports, standard renders and config, then (last) metrics.json."""
        from ..config import save_config
        from ..display import save_render_png
        from ..export import export_all
        from ..render.camera import standard_views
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
        for name, cam in standard_views(mesh.center, mesh.radius, res=rc.views_res).items():
            img = renderer.render_image(maps, cam, spp=rc.views_spp, seed=1)
            save_render_png(out / RENDERS / f"{name}.png", img)
        save_config(cfg, out / CONFIG)
        metrics.setdefault("timings", {})["export_s"] = time.perf_counter() - t0
        metrics["timings"]["total_s"] = time.perf_counter() - t_start
        files.write_json(out / METRICS, metrics)
