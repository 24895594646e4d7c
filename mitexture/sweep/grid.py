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
from operator import attrgetter
from pathlib import Path

from ..errors import MitextureError

STUDIO = "studio"
"""The envmap name that stands for the default studio light of ``transfer``."""

Named = list[str | None] | dict[str, str | None] | str | None
"""An axis: a list of paths (named after the file or folder) or a mapping name: path."""


@dataclass
class EvaluateSpec:
    """``evaluate:``: how each run is scored."""

    res: int = 256
    spp: int = 32
    clip: str | bool | None = "auto"
    envmaps: Named = None


@dataclass
class ResourcesSpec:
    """``resources:``: per run, Ray's task resources and the pool's threads."""

    cpus: int = 1
    gpus: float | None = None  # None: 1 where the run's config puts the model on cuda


@dataclass
class GridSpec:
    """GRID.yaml's keys and their types (the module's docstring shows them in use); read by
    the configs' own coercion, so an unknown key or a wrong type is one line naming it."""

    root: str | None = None
    photos: Named = None
    masks: Named = None
    meshes: Named = None
    envmaps: Named = None
    base: str | None = None
    presets: Named = None
    set: list[str] | str = field(default_factory=list)
    seeds: list[int] | int = field(default_factory=lambda: [0])
    evaluate: EvaluateSpec = field(default_factory=EvaluateSpec)
    resources: ResourcesSpec = field(default_factory=ResourcesSpec)
    out: str | None = None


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
        from ..config import from_dict

        return from_dict(cls, d, what="run key")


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
    if isinstance(value, (str, list)):
        value = [value] if isinstance(value, str) else value
        special = (None, *allow_special)
        value = [(v or "default" if v in special else Path(v).stem, v) for v in value]
    out: dict[str, str | None] = {}
    for name, v in value.items() if isinstance(value, dict) else value or ():
        name = _slug(str(name))
        if name in out:
            raise MitextureError(
                f"grid key '{key}': two entries are named {name!r}; use a mapping name: path"
            )
        out[name] = v if v is None or v in allow_special else str((base / v).resolve())
    return out


def _open_envmap(path, what: str) -> None:
    """Read the envmap now (corrupt, NaN, negative): every run would fail on it later."""
    from ..assets.envmap import load_envmap

    try:
        load_envmap(path)
    except MitextureError as exc:
        raise MitextureError(f"{what}: {exc}") from None


def load_grid(path: str | Path) -> Grid:
    """Read and check GRID.yaml; expand it into its runs.

    Raises MitextureError (one line) for an unreadable file, an unknown key, a missing photo
    folder, mesh, envmap or preset, a preset or override the config rejects, or an empty axis.
    """
    from ..config import from_dict, load_transfer_config, read_yaml

    path = Path(path)
    g = from_dict(GridSpec, read_yaml(path, "grid file"), what="grid key")
    for key in ("evaluate.res", "evaluate.spp", "resources.cpus"):
        if attrgetter(key)(g) <= 0:
            raise MitextureError(
                f"grid key '{key}' must be a positive integer, not {attrgetter(key)(g)}"
            )
    if g.resources.gpus is not None and g.resources.gpus < 0:
        raise MitextureError(f"grid key 'resources.gpus' must be >= 0, not {g.resources.gpus}")
    base = (path.parent / (g.root or ".")).resolve()

    photos = _named(g.photos, "photos", base)
    if not photos:
        raise MitextureError(f"grid {path} names no photo sets (photos:)")
    from ..assets.photos import image_files

    for name, p in photos.items():
        if p is None or not Path(p).is_dir():
            raise MitextureError(f"grid photos '{name}': folder not found: {p}")
        if not image_files(Path(p)):
            raise MitextureError(f"grid photos '{name}': no images in {p}")
    masks = _named(g.masks, "masks", base)
    for name, p in masks.items():
        if name not in photos:
            raise MitextureError(f"grid masks '{name}' names no photo set of photos:")
        if p is not None and not Path(p).is_dir():
            raise MitextureError(f"grid masks '{name}': folder not found: {p}")

    meshes = _named(g.meshes, "meshes", base)
    if not meshes:
        raise MitextureError(f"grid {path} names no meshes (meshes:)")
    for name, p in meshes.items():
        if p is None or not Path(p).is_file():
            raise MitextureError(f"grid meshes '{name}': file not found: {p}")
        if Path(p).suffix.lower() not in _MESH_SUFFIXES:
            raise MitextureError(f"grid meshes '{name}': not a mesh file (OBJ/PLY/glTF): {p}")

    envmaps = _named(g.envmaps or [STUDIO], "envmaps", base, allow_special={STUDIO})
    for name, p in envmaps.items():
        if p is None:
            raise MitextureError(f"grid envmaps '{name}': give a file or '{STUDIO}'")
        if p != STUDIO and (not Path(p).is_file() or Path(p).suffix.lower() not in _ENV_SUFFIXES):
            raise MitextureError(f"grid envmaps '{name}': no .hdr/.exr file at {p}")
        if p != STUDIO:
            _open_envmap(p, f"grid envmaps '{name}'")

    here = path.parent.resolve()  # presets and out: relative to the grid file, not root
    base_files: tuple[str, ...] = ()
    if g.base is not None:
        bp = (here / g.base).resolve()
        if not bp.is_file():
            raise MitextureError(f"grid base preset not found: {bp}")
        base_files = (str(bp),)
    presets = _named(g.presets or {"default": None}, "presets", here)
    for name, p in presets.items():
        if p is not None and not Path(p).is_file():
            raise MitextureError(f"grid presets '{name}': file not found: {p}")

    overrides = [g.set] if isinstance(g.set, str) else g.set
    seeds = [g.seeds] if isinstance(g.seeds, int) else g.seeds
    if not seeds:
        raise MitextureError("grid key 'seeds' must be a list of integers, not []")
    if len(set(seeds)) != len(seeds):
        raise MitextureError(f"grid key 'seeds' repeats a seed: {seeds}")

    ev = g.evaluate
    clip = None if ev.clip in (None, "none", False) else str(ev.clip)
    eval_env = _named(ev.envmaps, "evaluate.envmaps", base)
    for name, p in eval_env.items():
        if p is None or not Path(p).is_file() or Path(p).suffix.lower() not in _ENV_SUFFIXES:
            raise MitextureError(f"grid evaluate.envmaps '{name}': no .hdr/.exr file at {p}")
        _open_envmap(p, f"grid evaluate.envmaps '{name}'")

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
        resolved_gpus[pname] = float(wants_gpu if g.resources.gpus is None else g.resources.gpus)

    out_path = (here / g.out).resolve() if g.out else None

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
                cpus=g.resources.cpus,
                gpus=resolved_gpus[pr],
                eval_res=ev.res,
                eval_spp=ev.spp,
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
