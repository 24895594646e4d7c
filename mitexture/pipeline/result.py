"""The result folder of a run (layout in DESIGN.md) and its lifecycle.

While a run is going, ``DIR`` holds only ``checkpoints/`` (resume state, the resolved config,
the mesh and run inputs). Final files are written at the end, each atomically, and
``metrics.json`` last: a folder without ``metrics.json`` is never a complete result.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..assets import MeshData
from ..errors import MitextureError

CKPT = "checkpoints"


def is_complete(out: Path) -> bool:
    """A complete result has its metrics.json (written last)."""
    return (Path(out) / "metrics.json").is_file()


def prepare_out(out: Path, *, resume: bool, overwrite: bool) -> bool:
    """Check/create the output folder. Returns True when a resumable state exists."""
    out = Path(out)
    has_ckpt = (out / CKPT / "state.pt").is_file()
    if resume:
        if not has_ckpt:
            if is_complete(out):
                raise MitextureError(f"{out} holds a finished result; nothing to resume")
            raise MitextureError(f"--resume: no checkpoint in {out / CKPT}")
        return True
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise MitextureError(
                f"output folder {out} is not empty; use --overwrite to replace it or --resume"
            )
        shutil.rmtree(out)
    return False


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file + rename."""
    from ..export.textures import write_bytes_atomic

    write_bytes_atomic(path, data)


def atomic_write_json(path: Path, obj) -> None:
    """JSON through a temp file + rename. NaN and infinities become null: strict JSON readers
    (JavaScript, jq) reject Python's bare NaN."""
    text = json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False)
    atomic_write_bytes(path, (text + "\n").encode())


def _finite(o):
    if isinstance(o, float | np.floating):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    if isinstance(o, np.ndarray) and o.dtype.kind == "f":
        return _finite(o.tolist())
    return o


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def save_torch(path: Path, obj) -> None:
    """torch.save through a temp file, so a kill mid-write keeps the previous checkpoint."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def save_mesh(path: Path, mesh: MeshData) -> None:
    """The exact mesh a run used (uvs included), so export/relight need not re-read inputs."""
    import io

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
    atomic_write_bytes(path, buf.getvalue())


def load_mesh_npz(path: Path) -> MeshData:
    """Inverse of ``save_mesh``."""
    if not Path(path).is_file():
        raise MitextureError(f"result has no mesh state: {path} missing")
    d = np.load(path)
    return MeshData(
        d["vertices"], d["faces"], d["uv"], d["normals"], str(d["source"]), str(d["key"])
    )
