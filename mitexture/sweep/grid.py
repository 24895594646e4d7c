"""GRID.yaml: the axes of a sweep and the runs they expand to.

A grid names photo sets, meshes, envmaps, presets and seeds; the sweep is their product. Paths
are relative to the grid file's folder; data paths (photos, masks, meshes, envmaps) to
``root:`` instead when it is given (itself relative to the grid file). Everything that can be checked without running is checked at load time, each
combination's configuration included, so a typo fails the sweep in a second, not after hours::

    photos:            # a list of folders (named after the folder) or a mapping name: folder
      backpack: ../../../shared/data/photos/backpack
    masks:             # optional: photo set name -> folder of masks
      backpack: null
    meshes: [../../../shared/data/meshes/teddy/teddy.obj]
    envmaps: [studio]  # studio = the default soft studio light, else .hdr/.exr files
    base: ../quick.yaml          # preset under every run (optional)
    presets:           # name: preset file (null = the defaults); the paper's ablations
      vsd: null
      sds: ../tiny_sds.yaml
    set: ["optim.steps=12"]      # overrides applied to every run
    seeds: [0, 1]
    evaluate: {res: 256, spp: 32, clip: auto, envmaps: [../hdri/sunset.hdr]}
    resources: {cpus: 1, gpus: 0}  # per run: Ray's task resources, the pool's threads
    out: sweep_out
"""

from __future__ import annotations

import itertools
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import MitextureError, one_line

STUDIO = "studio"
"""The envmap name that stands for the default studio light of ``transfer``."""

KEYS = {
    "root",
    "photos",
    "masks",
    "meshes",
    "envmaps",
    "base",
    "presets",
    "set",
    "seeds",
    "evaluate",
    "resources",
    "out",
}
EVALUATE_KEYS = {"res", "spp", "clip", "envmaps"}
RESOURCE_KEYS = {"cpus", "gpus"}
_MESH_SUFFIXES = {".obj", ".ply", ".glb", ".gltf", ".stl", ".off"}
_ENV_SUFFIXES = {".hdr", ".exr"}


@dataclass(frozen=True)
class RunSpec:
    """One run of the sweep: everything a worker needs, as plain values (it crosses process
    and machine boundaries)."""

    run_id: str
    photos: str
    photos_dir: str
    masks_dir: str | None
    mesh: str
    mesh_path: str
    envmap: str
    envmap_path: str | None  # None: the studio light
    preset: str
    config_files: tuple[str, ...]  # base, then the preset
    overrides: tuple[str, ...]
    seed: int
    cpus: int
    gpus: float
    eval_res: int
    eval_spp: int
    eval_clip: str | None
    eval_envmaps: tuple[str, ...]

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RunSpec:
        d = dict(d)
        for k in ("config_files", "overrides", "eval_envmaps"):
            d[k] = tuple(d[k])
        return cls(**d)


@dataclass
class Grid:
    """A loaded, checked grid and its runs, in a fixed order (photos, mesh, envmap, preset,
    seed)."""

    path: Path
    runs: list[RunSpec]
    out: Path | None
    axes: dict = field(default_factory=dict)


def _slug(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("._")
    return s or "x"


def _named(value, key: str, base: Path, *, allow_special=()) -> dict[str, str | None]:
    """A list (names from the file/folder names) or a mapping name -> path, resolved against
    ``base``. ``allow_special`` values (e.g. studio, null) pass through unresolved."""
    if value is None:
        return {}
    if isinstance(value, (str, Path)):
        value = [value]
    if isinstance(value, list):
        items = []
        for v in value:
            if v is None or str(v) in allow_special:
                items.append((str(v) if v is not None else "default", v))
                continue
            p = Path(str(v))
            items.append((p.stem if p.suffix else p.name, v))
    elif isinstance(value, dict):
        items = [(str(k), v) for k, v in value.items()]
    else:
        raise MitextureError(f"grid key '{key}' must be a list or a mapping, not {value!r}")
    out: dict[str, str | None] = {}
    for name, v in items:
        name = _slug(name)
        if name in out:
            raise MitextureError(
                f"grid key '{key}': two entries are named {name!r}; use a mapping name: path"
            )
        if v is None or str(v) in allow_special:
            out[name] = None if v is None else str(v)
        else:
            out[name] = str((base / str(v)).resolve())
    return out


def _open_envmap(path, what: str) -> None:
    """Read the envmap now (corrupt, NaN, negative): every run would fail on it later."""
    from ..assets.envmap import load_envmap

    try:
        load_envmap(path)
    except MitextureError as exc:
        raise MitextureError(f"{what}: {exc}") from None


def _positive_int(value, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise MitextureError(f"grid key '{key}' must be a positive integer, not {value!r}")
    return value


def load_grid(path: str | Path) -> Grid:
    """Read and check GRID.yaml; expand it into its runs.

    Raises MitextureError (one line) for an unreadable file, an unknown key, a missing photo
    folder, mesh, envmap or preset, a preset or override the config rejects, or an empty axis.
    """
    import yaml

    from ..config import load_transfer_config

    path = Path(path)
    if not path.is_file():
        raise MitextureError(f"grid file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise MitextureError(f"grid {path} is not valid YAML ({one_line(exc)})") from None
    if not isinstance(data, dict):
        raise MitextureError(f"grid {path} must hold a mapping (photos:, meshes:, ...)")
    unknown = sorted(set(data) - KEYS)
    if unknown:
        raise MitextureError(
            f"unknown grid key '{unknown[0]}' in {path} (known: {', '.join(sorted(KEYS))})"
        )
    base = (path.parent / str(data.get("root") or ".")).resolve()

    photos = _named(data.get("photos"), "photos", base)
    if not photos:
        raise MitextureError(f"grid {path} names no photo sets (photos:)")
    from ..assets.photos import image_files

    for name, p in photos.items():
        if p is None or not Path(p).is_dir():
            raise MitextureError(f"grid photos '{name}': folder not found: {p}")
        if not image_files(Path(p)):
            raise MitextureError(f"grid photos '{name}': no images in {p}")
    masks = _named(data.get("masks") or {}, "masks", base)
    for name, p in masks.items():
        if name not in photos:
            raise MitextureError(f"grid masks '{name}' names no photo set of photos:")
        if p is not None and not Path(p).is_dir():
            raise MitextureError(f"grid masks '{name}': folder not found: {p}")

    meshes = _named(data.get("meshes"), "meshes", base)
    if not meshes:
        raise MitextureError(f"grid {path} names no meshes (meshes:)")
    for name, p in meshes.items():
        if p is None or not Path(p).is_file():
            raise MitextureError(f"grid meshes '{name}': file not found: {p}")
        if Path(p).suffix.lower() not in _MESH_SUFFIXES:
            raise MitextureError(f"grid meshes '{name}': not a mesh file (OBJ/PLY/glTF): {p}")

    envmaps = _named(data.get("envmaps") or [STUDIO], "envmaps", base, allow_special={STUDIO})
    for name, p in envmaps.items():
        if p is None:
            raise MitextureError(f"grid envmaps '{name}': give a file or '{STUDIO}'")
        if p != STUDIO and (not Path(p).is_file() or Path(p).suffix.lower() not in _ENV_SUFFIXES):
            raise MitextureError(f"grid envmaps '{name}': no .hdr/.exr file at {p}")
        if p != STUDIO:
            _open_envmap(p, f"grid envmaps '{name}'")

    here = path.parent.resolve()  # presets and out: relative to the grid file, not root
    base_preset = data.get("base")
    base_files: tuple[str, ...] = ()
    if base_preset is not None:
        bp = (here / str(base_preset)).resolve()
        if not bp.is_file():
            raise MitextureError(f"grid base preset not found: {bp}")
        base_files = (str(bp),)
    presets = _named(data.get("presets") or {"default": None}, "presets", here)
    for name, p in presets.items():
        if p is not None and not Path(p).is_file():
            raise MitextureError(f"grid presets '{name}': file not found: {p}")

    overrides = data.get("set") or []
    if isinstance(overrides, str):
        overrides = [overrides]
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise MitextureError("grid key 'set' must be a list of key=value strings")

    seeds = data.get("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = [seeds]
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        raise MitextureError(f"grid key 'seeds' must be a list of integers, not {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise MitextureError(f"grid key 'seeds' repeats a seed: {seeds}")

    ev = data.get("evaluate") or {}
    if not isinstance(ev, dict):
        raise MitextureError("grid key 'evaluate' must be a mapping (res, spp, clip, envmaps)")
    bad = sorted(set(ev) - EVALUATE_KEYS)
    if bad:
        raise MitextureError(
            f"unknown grid key 'evaluate.{bad[0]}' (known: {', '.join(sorted(EVALUATE_KEYS))})"
        )
    eval_res = _positive_int(ev.get("res", 256), "evaluate.res")
    eval_spp = _positive_int(ev.get("spp", 32), "evaluate.spp")
    clip = ev.get("clip", "auto")
    clip = None if clip in (None, "none", False) else str(clip)
    eval_env = _named(ev.get("envmaps") or [], "evaluate.envmaps", base)
    for name, p in eval_env.items():
        if p is None or not Path(p).is_file() or Path(p).suffix.lower() not in _ENV_SUFFIXES:
            raise MitextureError(f"grid evaluate.envmaps '{name}': no .hdr/.exr file at {p}")
        _open_envmap(p, f"grid evaluate.envmaps '{name}'")

    res = data.get("resources") or {}
    if not isinstance(res, dict):
        raise MitextureError("grid key 'resources' must be a mapping (cpus, gpus)")
    bad = sorted(set(res) - RESOURCE_KEYS)
    if bad:
        raise MitextureError(f"unknown grid key 'resources.{bad[0]}' (known: cpus, gpus)")
    cpus = _positive_int(res.get("cpus", 1), "resources.cpus")
    gpus_given = res.get("gpus")
    if gpus_given is not None and (
        isinstance(gpus_given, bool) or not isinstance(gpus_given, (int, float)) or gpus_given < 0
    ):
        raise MitextureError(f"grid key 'resources.gpus' must be a number >= 0, not {gpus_given}")

    # every combination's config is resolved now: an unknown key or a bad value in a preset
    # fails here, before any run starts
    resolved_gpus: dict[str, float] = {}
    for pname, pfile in presets.items():
        files = base_files + ((pfile,) if pfile else ())
        try:
            cfg = load_transfer_config(list(files), list(overrides))
        except MitextureError as exc:
            raise MitextureError(f"grid preset '{pname}': {exc}") from None
        wants_gpu = cfg.model.device == "cuda"
        resolved_gpus[pname] = float(gpus_given if gpus_given is not None else int(wants_gpu))

    out = data.get("out")
    out_path = (here / str(out)).resolve() if out else None

    runs = []
    for (ph, pdir), (me, mpath), (en, epath), (pr, pfile), seed in itertools.product(
        photos.items(), meshes.items(), envmaps.items(), presets.items(), seeds
    ):
        runs.append(
            RunSpec(
                run_id=f"{ph}-{me}-{en}-{pr}-s{seed}",
                photos=ph,
                photos_dir=pdir,
                masks_dir=masks.get(ph),
                mesh=me,
                mesh_path=mpath,
                envmap=en,
                envmap_path=None if epath == STUDIO else epath,
                preset=pr,
                config_files=base_files + ((pfile,) if pfile else ()),
                overrides=tuple(overrides),
                seed=seed,
                cpus=cpus,
                gpus=resolved_gpus[pr],
                eval_res=eval_res,
                eval_spp=eval_spp,
                eval_clip=clip,
                eval_envmaps=tuple(p for p in eval_env.values() if p),
            )
        )
    axes = {
        "photos": list(photos),
        "meshes": list(meshes),
        "envmaps": list(envmaps),
        "presets": list(presets),
        "seeds": seeds,
    }
    return Grid(path=path, runs=runs, out=out_path, axes=axes)


def run_config(spec: RunSpec):
    """The TransferConfig of a run: its presets, the grid's overrides, its seed, and Dr.Jit +
    torch threads capped at the run's declared CPUs (unless the presets set them)."""
    from ..config import load_transfer_config

    cfg = load_transfer_config(list(spec.config_files), [*spec.overrides, f"seed={spec.seed}"])
    if cfg.render.threads == 0:
        cfg.render.threads = spec.cpus
    return cfg
