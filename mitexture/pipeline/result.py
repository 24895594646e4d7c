"""A finished (or checkpointed) result folder, read back as one typed object.

``relight``, ``export``, ``evaluate``, the previews and the sweeps all read results through
:func:`load_result`, so a run is always re-rendered the way it was made (its own mesh, maps,
envmap copy, envmap scale and rotation, path depth, variant) and no reader keeps defaults of
its own. :class:`~mitexture.pipeline.run_folder.RunFolder` is the writer of the same layout.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..assets import MeshData
from ..errors import MitextureError, one_line
from . import run_folder as F

__all__ = ["Result", "is_complete", "load_result"]

is_complete = F.is_complete


def _config_class(data: dict, command: str | None):
    from ..config import FitConfig, TransferConfig

    if command == "fit":
        return FitConfig
    if command == "transfer":
        return TransferConfig
    # a result from before run.json named its command: a transfer has distillation sections
    return TransferConfig if "guidance" in data else FitConfig


def _read_config(path: Path, command: str | None):
    import yaml

    from ..config import from_dict

    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise MitextureError(f"result config {path} is unreadable ({one_line(exc)})") from None
    if not isinstance(data, dict):
        raise MitextureError(f"result config {path} does not hold a configuration")
    try:
        cfg = from_dict(_config_class(data, command), data)
    except MitextureError as exc:
        raise MitextureError(f"result config {path}: {exc}") from None
    cfg.validate()
    return cfg


@dataclass
class Result:
    """One result folder: its configuration (typed), the mesh as used, its inputs, its maps."""

    path: Path
    command: str
    """fit or transfer."""
    config: object
    """The run's resolved FitConfig or TransferConfig."""
    mesh: MeshData
    """The mesh exactly as the run used it (uvs included), in the input's own coordinates."""
    inputs: dict = field(default_factory=dict)
    """checkpoints/run.json: the run's input paths."""
    _maps: dict | None = field(default=None, repr=False, compare=False)

    @property
    def complete(self) -> bool:
        """Whether the run finished (its metrics.json exists)."""
        return is_complete(self.path)

    @property
    def metrics(self) -> dict | None:
        """metrics.json, or None for a run that has not finished."""
        p = self.path / F.METRICS
        if not p.is_file():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise MitextureError(f"{p} is unreadable ({one_line(exc)})") from None

    # -- maps -------------------------------------------------------------------------------
    def maps(self, texture_res: int | None = None) -> dict[str, np.ndarray]:
        """The linear float32 maps (albedo, roughness, metallic): the written textures of a
        finished run; from the checkpoint for an unfinished one or at another
        ``texture_res`` (a bitmap resampled, a hash-grid field queried anew)."""
        if texture_res is None and (self.path / "textures" / "albedo.exr").is_file():
            return self._written_maps()
        return self.maps_from_checkpoint(texture_res)

    def _written_maps(self) -> dict[str, np.ndarray]:
        if self._maps is None:  # read once: previews render the same maps many times
            from ..export.textures import read_textures

            self._maps = read_textures(self.path / "textures")
        return self._maps

    def maps_from_checkpoint(self, texture_res: int | None = None) -> dict[str, np.ndarray]:
        """The maps held by ``checkpoints/state.pt``, baked at ``texture_res`` (default: the
        run's own resolution)."""
        from ..texture import make_texture
        from .trainer import load_final_texture

        state = F.load_state(self.path / F.CKPT / F.STATE)
        # built to the checkpoint's layout (a pyramid's measured detail_skip is the state's)
        tex = make_texture(self.config, mesh=self.mesh, checkpoint=state.get("texture") or {})
        try:
            load_final_texture(tex, state)
        except (KeyError, RuntimeError) as exc:
            raise MitextureError(
                f"checkpoint in {self.path / F.CKPT} does not match the run's configuration "
                f"({one_line(exc)})"
            ) from None
        return tex.bake(texture_res)

    # -- light ------------------------------------------------------------------------------
    @property
    def envmap_path(self) -> Path:
        """The envmap the run was lit by: the result's own copy (``envmap.hdr|exr``; while a
        transfer without ``--envmap`` runs, the studio light saved in its checkpoints)."""
        for folder in (self.path, self.path / F.CKPT):
            own = [
                p
                for p in sorted(folder.glob("envmap.*"))
                if p.suffix.lower() in F.ENVMAP_EXTS and not p.name.startswith(".")
            ]
            if own:
                return own[0]
        raise MitextureError(f"{self.path} holds no envmap.hdr/.exr: pass the envmap to use")

    def envmap(self) -> np.ndarray:
        """The run's envmap image (linear (H, W, 3)); scale and rotation are in the config."""
        from ..assets.envmap import load_envmap

        return load_envmap(self.envmap_path)

    def renderer(self, envmap: np.ndarray | None = None, *, texture_res=None, variant=None):
        """A Renderer of the mesh lit as the run was (its envmap scale and rotation, path
        depth and filter), under ``envmap`` (default: the run's own) and ``variant`` (default:
        the run's)."""
        import dataclasses

        from ..render.bridge import make_renderer

        cfg = self.config
        rc = cfg.render if variant is None else dataclasses.replace(cfg.render, variant=variant)
        if texture_res is None:
            texture_res = tuple(self.maps()["albedo"].shape[:2])
        return make_renderer(
            self.mesh,
            self.envmap() if envmap is None else envmap,
            rc,
            cfg.envmap,
            texture_res=texture_res,
        )


def load_result(path: str | Path) -> Result:
    """Read the result folder ``path`` (finished, or checkpointed by a run still going or
    killed). One-line errors name what is missing or unreadable."""
    path = Path(path)
    if not path.is_dir():
        raise MitextureError(f"result folder not found: {path}")
    ckpt = path / F.CKPT
    inputs = F.read_run_record(ckpt)
    command = inputs.pop("command", None)
    cfg_path = path / F.CONFIG
    if not cfg_path.is_file():
        cfg_path = ckpt / F.CONFIG
    if not cfg_path.is_file():
        raise MitextureError(f"{path} is not a mitexture result (no config.yaml)")
    cfg = _read_config(cfg_path, command)
    from ..config import TransferConfig

    command = command or ("transfer" if isinstance(cfg, TransferConfig) else "fit")
    mesh = F.load_mesh(ckpt / F.MESH)
    return Result(path=path, command=command, config=cfg, mesh=mesh, inputs=inputs)
