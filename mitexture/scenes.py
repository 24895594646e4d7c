"""The bundled sample in ``<repository>/scenes``: its files by name, the standard set-ups, and
a calibrated view set for ``fit`` rendered from them.

``scenes/`` (every file's source and licence in ``scenes/README.md``) holds two real photo
sets, three meshes, three HDR envmaps and a Mitsuba ``<setup>.xml`` per standard set-up. The
demo, the tests, the notebooks and the quick sweep all read it through this module. A set-up
is a mesh, its ground-truth material and an envmap; :func:`setup_maps` gives the material as
the arrays the project's renderer takes, :func:`write_setup_xml` the same as a Mitsuba scene
(what ``scripts/make_scenes.py`` ships), :func:`write_fit_views` calibrated views of it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import MitextureError

ROOT = Path(__file__).resolve().parents[1] / "scenes"
"""The repository's ``scenes/`` folder (it ships with a clone, not with a wheel)."""

PHOTO_SETS = ("bear_plushie", "colorful_sneaker")
"""Photo sets in ``scenes/photos`` (5 casual photos each, real backgrounds, no masks)."""
PHOTO_CREDIT = (
    "Photos: DreamBooth dataset (Ruiz, Li, Jampani, Pritch, Rubinstein, Aberman), photos by "
    "Nataniel Ruiz, CC BY 4.0 (creativecommons.org/licenses/by/4.0), downscaled to 768 px"
)
"""The attribution CC BY 4.0 asks for wherever the bundled photos are shown (the report,
the notebooks); sources in ``scenes/README.md``."""
MESHES = {
    "spot": "meshes/spot/spot.obj",
    "pitcher": "meshes/pitcher/pitcher.obj",
    "evo_bowl": "meshes/evo_bowl/evo_bowl.gltf",
}
"""Spot (closed, UVs, ground-truth albedo), a pitcher made by ``scripts/make_scenes.py`` (open,
three parts, no UVs, no normals: the xatlas path), the EVO bowl (glTF 2.0, UVs, metres)."""
ENVMAPS = {
    "mud_road_puresky": "envmaps/mud_road_puresky.hdr",
    "studio_small_03": "envmaps/studio_small_03.hdr",
    "st_fagans_interior": "envmaps/st_fagans_interior.hdr",
}
"""512 x 256 equirect HDRs: a soft overcast sky, a studio with two strong lamps, an interior
lit by a window."""


@dataclass(frozen=True)
class Setup:
    """A standard set-up: a bundled mesh with a known material under a bundled envmap."""

    name: str
    mesh: str
    """Key of :data:`MESHES`."""
    envmap: str
    """Key of :data:`ENVMAPS`."""
    albedo: str | tuple[float, float, float]
    """An sRGB texture file inside ``scenes/``, or a constant linear RGB colour."""
    roughness: float
    metallic: float
    about: str
    envmap_scale: float = 1.0
    """Radiance scale of the envmap (the studio's lamps make it 6x brighter than the sky)."""


SETUPS = {
    s.name: s
    for s in (
        Setup(
            "spot_sky",
            "spot",
            "mud_road_puresky",
            "meshes/spot/spot_texture.png",
            0.5,
            0.0,
            "Spot with its ground-truth albedo under the soft sky: the fit's set-up "
            "(write_fit_views renders its calibrated views)",
        ),
        Setup(
            "spot_studio",
            "spot",
            "studio_small_03",
            "meshes/spot/spot_texture.png",
            0.5,
            0.0,
            "the same Spot under studio lamps: the relighting set-up",
            envmap_scale=0.4,
        ),
        Setup(
            "pitcher_window",
            "pitcher",
            "st_fagans_interior",
            (0.80, 0.55, 0.20),
            0.3,
            1.0,
            "a brass pitcher (open, no UVs) by a window: metallic, seen inside its mouth",
        ),
    )
}
"""The standard set-ups; ``scenes/<name>.xml`` is each one's Mitsuba scene."""

XML_RES = 256
XML_SPP = 64


def path(rel: str | os.PathLike) -> Path:
    """``scenes/<rel>``; a MitextureError names the file when it is not there."""
    p = ROOT / rel
    if not p.exists():
        raise MitextureError(
            f"bundled sample file missing: {p} (scenes/ ships with a clone of the repository, "
            "not with an installed wheel: run the demo from a clone, e.g. scripts/demo.sh)"
        )
    return p


def photos(name: str) -> Path:
    """The folder of the bundled photo set ``name`` (one of :data:`PHOTO_SETS`)."""
    if name not in PHOTO_SETS:
        raise MitextureError(f"no bundled photo set {name!r} (have: {', '.join(PHOTO_SETS)})")
    return path(Path("photos") / name)


def mesh(name: str) -> Path:
    """The file of the bundled mesh ``name`` (a key of :data:`MESHES`)."""
    if name not in MESHES:
        raise MitextureError(f"no bundled mesh {name!r} (have: {', '.join(MESHES)})")
    return path(MESHES[name])


def envmap(name: str) -> Path:
    """The file of the bundled envmap ``name`` (a key of :data:`ENVMAPS`)."""
    if name not in ENVMAPS:
        raise MitextureError(f"no bundled envmap {name!r} (have: {', '.join(ENVMAPS)})")
    return path(ENVMAPS[name])


def setup(name: str) -> Setup:
    """The standard set-up ``name`` (a key of :data:`SETUPS`)."""
    if name not in SETUPS:
        raise MitextureError(f"no standard set-up {name!r} (have: {', '.join(SETUPS)})")
    return SETUPS[name]


def setup_maps(s: Setup | str, res: int | None = None) -> dict[str, np.ndarray]:
    """The set-up's material as linear float32 maps (albedo (H, W, 3), roughness and metallic
    (H, W, 1)), as the renderer and ``fit`` take them. A texture file keeps its own size
    unless ``res`` is given (box-filtered down to ``res`` x ``res``); constant maps are
    ``res`` (default 8) square."""
    from .assets.images import load_image

    s = setup(s) if isinstance(s, str) else s
    if isinstance(s.albedo, str):
        albedo = load_image(path(s.albedo))[..., :3]
        if res is not None and albedo.shape[:2] != (res, res):
            albedo = _box_resize(albedo, res)
    else:
        albedo = np.broadcast_to(np.float32(s.albedo), (res or 8, res or 8, 3))
    h, w = albedo.shape[:2]
    return {
        "albedo": np.ascontiguousarray(albedo, np.float32),
        "roughness": np.full((h, w, 1), s.roughness, np.float32),
        "metallic": np.full((h, w, 1), s.metallic, np.float32),
    }


def _box_resize(img: np.ndarray, res: int) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    from .tensors import to_numpy

    t = torch.from_numpy(np.ascontiguousarray(img, np.float32)).permute(2, 0, 1)[None]
    return to_numpy(F.interpolate(t, size=(res, res), mode="area")[0].permute(1, 2, 0))


def setup_camera(s: Setup | str, res: int = XML_RES):
    """The left-front standard view of the set-up's mesh (the camera of its scene file)."""
    from .assets.mesh import load_mesh
    from .render.camera import standard_views

    s = setup(s) if isinstance(s, str) else s
    m = load_mesh(mesh(s.mesh))
    return standard_views(m.center, m.radius, res=res)["left_front"]


def write_setup_xml(
    s: Setup | str, folder: str | os.PathLike = ROOT, *, res: int = XML_RES, spp: int = XML_SPP
) -> Path:
    """Write ``folder/<name>.xml``: the set-up as a Mitsuba scene that ``mi.load_file``
    renders as the project does (the result export's conventions: two-sided principled BSDF,
    prb direct light, hidden emitter, box filter, the left-front standard view), with paths
    relative to ``folder`` (which must hold the sample's ``meshes/`` and ``envmaps/``)."""
    from .export.mitsuba_xml import write_scene_xml

    s = setup(s) if isinstance(s, str) else s
    folder = Path(folder)
    cam = setup_camera(s, res)
    material: dict[str, str | float | tuple[float, float, float]] = {
        "albedo": s.albedo,
        "roughness": s.roughness,
        "metallic": s.metallic,
    }
    return write_scene_xml(
        folder / f"{s.name}.xml",
        MESHES[s.mesh],
        material,
        envmap_path=folder / ENVMAPS[s.envmap],
        envmap_scale=s.envmap_scale,
        to_world=cam.to_world,
        fov=cam.fov_x_deg,
        resolution=(res, res),
        spp=spp,
    )


def write_fit_views(
    folder: str | os.PathLike,
    s: Setup | str = "spot_sky",
    *,
    maps: dict[str, np.ndarray] | None = None,
    n_views: int = 12,
    res: int = 128,
    spp: int = 32,
    seed: int = 0,
    fmt: str = "exr",
) -> Path:
    """Render a calibrated view set of the set-up for ``mitexture fit``: ``folder`` gets
    ``transforms.json`` and ``n_views`` RGBA images (alpha = the object's mask) of the mesh
    with ``maps`` (default :func:`setup_maps` at 256 px) under the set-up's envmap (times its
    ``envmap_scale``: fit it with ``--set envmap.scale=...`` where that is not 1).

    Then: ``mitexture fit --views FOLDER --mesh scenes/meshes/spot/spot.obj
    --envmap scenes/envmaps/mud_road_puresky.hdr --out OUT``."""
    from .assets.envmap import load_envmap
    from .assets.mesh import load_mesh
    from .pipeline.synthetic import write_fit_case

    s = setup(s) if isinstance(s, str) else s
    maps = setup_maps(s, 256) if maps is None else maps
    return write_fit_case(
        Path(folder),
        load_mesh(mesh(s.mesh)),
        maps,
        load_envmap(envmap(s.envmap)) * np.float32(s.envmap_scale),
        n_views=n_views,
        res=res,
        spp=spp,
        seed=seed,
        fmt=fmt,
    )
