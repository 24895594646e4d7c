"""Rebuild ``scenes/`` (the bundled sample) from the shared data beside the repository.

    python scripts/make_scenes.py [--data ../shared/data]

What it writes, and why each file is small enough to ship (``scenes/README.md`` names every
file's source and licence):

* ``photos/<set>/NN.jpg``: the CC-BY-4.0 DreamBooth photos, longest side 768 px (Lanczos),
  JPEG quality 90, no metadata. The masks and the tiny prior work far below that size.
* ``meshes/``: Spot (its OBJ, MTL and ground-truth albedo, unchanged), the EVO bowl (glTF
  2.0 + its buffer, unchanged, with its licence), and a pitcher this script builds itself
  (:func:`pitcher_obj`: open, three parts, no UVs, no normals, for the xatlas path).
* ``envmaps/<name>.hdr``: the Poly Haven HDRIs box-filtered 2x2 to 512 x 256 (the mean
  radiance is kept exactly, a lamp's peak is averaged with its neighbours), Radiance RGBE
  with run-length encoding.
* ``<setup>.xml``: a Mitsuba scene per standard set-up (``mitexture.scenes.SETUPS``), as
  ``mitexture.export.mitsuba_xml`` writes a result's scene: two-sided principled BSDF, prb
  with max_depth 2, the envmap, a sensor at the left-front standard view.

The output is deterministic: running it again rewrites the same bytes.
"""

from __future__ import annotations

import argparse
import io
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PHOTO_SETS = ("bear_plushie", "colorful_sneaker")
PHOTO_SIDE = 768
JPEG_QUALITY = 90
MESH_FILES = {
    "spot": ("spot/spot.obj", "spot/spot.mtl", "spot/spot_texture.png", "spot/LICENSE.txt"),
    "evo_bowl": (
        "evo_bowl/evo_bowl.gltf",
        "evo_bowl/evo_bowl.bin",
        "evo_bowl/LICENSE",
        "evo_bowl/evo_bowl.README.txt",
    ),
}
ENVMAPS = {
    "mud_road_puresky": "mud_road_puresky_1k.hdr",
    "studio_small_03": "studio_small_03_1k.hdr",
    "st_fagans_interior": "st_fagans_interior_1k.hdr",
}


PITCHER_HEADER = (
    "# A pitcher: a body of revolution open at the top, a handle and a spout (tubes open at\n"
    "# both ends, pushed into the body); no UVs, no normals. Made by scripts/make_scenes.py\n"
    "# (mitexture, MIT licence).\n"
)
# Body profile, (radius, height) from the base up: a bulging belly, a narrow neck, a flared lip.
PITCHER_PROFILE = (
    (0.75, 0.0),
    (0.95, 0.3),
    (1.05, 0.8),
    (0.9, 1.3),
    (0.62, 1.7),
    (0.58, 2.0),
    (0.7, 2.2),
)


def _catmull_rom(points, n: int) -> np.ndarray:
    """``n + 1`` points evenly spaced in the parameter of the uniform Catmull-Rom spline
    through ``points`` (the ends extended by reflection, so the curve starts and ends on
    them)."""
    p = np.asarray(points, np.float64)
    p = np.vstack([2 * p[0] - p[1], p, 2 * p[-1] - p[-2]])
    segs = len(p) - 3
    out = np.empty((n + 1, p.shape[1]))
    for k in range(n + 1):
        i = min(k * segs // n, segs - 1)
        t = k * segs / n - i
        a, b, c, d = p[i : i + 4]
        out[k] = 0.5 * (
            2 * b
            + (c - a) * t
            + (2 * a - 5 * b + 4 * c - d) * t**2
            + (3 * b - a - 3 * c + d) * t**3
        )
    return out


def _tube(path: np.ndarray, radius: np.ndarray, n_ring: int) -> tuple[np.ndarray, np.ndarray]:
    """A tube open at both ends: a ring of ``n_ring`` vertices of radius ``radius[i]`` around
    each ``path[i]`` (a curve in a plane z = const), triangles wound so that their normals
    point away from the path."""
    t = np.gradient(path, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.cross([0.0, 0.0, 1.0], t)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    b = np.cross(t, n)  # (n, b, t) right-handed: d(ring)/d(angle) x d(path) points outwards
    angle = 2 * np.pi * np.arange(n_ring) / n_ring
    ring = np.cos(angle)[:, None, None] * n + np.sin(angle)[:, None, None] * b  # (ring, path, 3)
    v = path[:, None] + radius[:, None, None] * ring.transpose(1, 0, 2)
    i, j = np.meshgrid(np.arange(len(path) - 1), np.arange(n_ring), indexing="ij")
    a, a1 = i * n_ring + j, i * n_ring + (j + 1) % n_ring
    quads = np.stack(
        [np.stack([a, a1, a1 + n_ring], -1), np.stack([a, a1 + n_ring, a + n_ring], -1)], -2
    )
    return v.reshape(-1, 3), quads.reshape(-1, 3)


def pitcher_obj() -> str:
    """The bundled UV-less mesh, as OBJ text: a pitcher 2.2 high (y up), spout towards +x.

    What it is there for: it has no UVs and no normals (the loader computes normals and
    xatlas an atlas), it is open (the rim of its mouth and the ends of the handle and spout
    are boundary edges, the inside is seen through them: a two-sided BSDF's case) and it has
    three parts that cross without sharing vertices, as the meshes people model do. 6,080
    triangles; the output is the same bytes on every run."""
    parts = []
    # The body: a surface of revolution about +y (a straight "path" of varying radius) with a
    # fan closing the base and the mouth left open.
    prof = _catmull_rom(PITCHER_PROFILE, 36)
    path = np.zeros((len(prof), 3))
    path[:, 1] = prof[:, 1]
    v, f = _tube(path, prof[:, 0], 64)
    fan = np.stack([np.full(64, len(v)), (np.arange(64) + 1) % 64, np.arange(64)], -1)
    parts.append((np.vstack([v, [[0.0, 0.0, 0.0]]]), np.vstack([f, fan])))
    # The handle: a tube along an elliptic arc on the -x side, its ends inside the body.
    phi = np.linspace(0.5 * np.pi - 0.6, 1.5 * np.pi + 0.45, 33)
    path = np.stack([-0.95 + 0.72 * np.cos(phi), 1.05 + 0.58 * np.sin(phi), 0 * phi], -1)
    parts.append(_tube(path, np.full(len(path), 0.085), 12))
    # The spout: a tapering tube along a quadratic Bezier curve, from inside the belly up and
    # out to an open tip.
    s = np.linspace(0.0, 1.0, 21)[:, None]
    p0, p1, p2 = np.array([[0.55, 0.55, 0.0], [1.6, 0.7, 0.0], [1.8, 1.8, 0.0]])
    path = (1 - s) ** 2 * p0 + 2 * s * (1 - s) * p1 + s**2 * p2
    parts.append(_tube(path, 0.22 - 0.13 * s[:, 0], 16))

    lines, base = [PITCHER_HEADER.rstrip("\n")], 1
    for v, f in parts:
        v = np.round(v, 6) + 0.0  # + 0.0: no "-0.000000"
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
        lines += [f"f {a} {b} {c}" for a, b, c in f + base]
        base += len(v)
    return "\n".join(lines) + "\n"


def downscale_photo(src: Path, dst: Path) -> None:
    from PIL import Image, ImageOps

    with Image.open(src) as im:
        im = ImageOps.exif_transpose(im).convert("RGB")
        s = PHOTO_SIDE / max(im.size)
        size = (round(im.width * s), round(im.height * s))
        im = im.resize(size, Image.Resampling.LANCZOS)
        buf = io.BytesIO()
        im.save(buf, format="JPEG", quality=JPEG_QUALITY, optimize=True)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(buf.getvalue())


def _rgbe(rgb: np.ndarray) -> np.ndarray:
    """float (H, W, 3) -> RGBE bytes (H, W, 4) (Ward's shared-exponent encoding)."""
    m = rgb.max(-1)
    mant, e = np.frexp(m)
    ok = m > 1e-32
    scale = np.where(ok, mant * 256.0 / np.where(ok, m, 1.0), 0.0)
    out = np.zeros(rgb.shape[:2] + (4,), np.uint8)
    out[..., :3] = np.clip(np.floor(rgb * scale[..., None]), 0, 255).astype(np.uint8)
    out[..., 3] = np.where(ok, e + 128, 0)
    return out


def _rle(channel: bytes) -> bytes:
    """One channel of a scanline in Radiance's adaptive run-length encoding."""
    out, i, n = bytearray(), 0, len(channel)
    while i < n:
        j = i
        while j < n and j - i < 127 and channel[j] == channel[i]:
            j += 1
        if j - i >= 3:  # a run
            out += bytes([128 + j - i, channel[i]])
            i = j
            continue
        j = i  # literals up to the next run of 3
        while j < n and j - i < 128:
            if j + 2 < n and channel[j] == channel[j + 1] == channel[j + 2]:
                break
            j += 1
        out += bytes([j - i]) + channel[i:j]
        i = j
    return bytes(out)


def save_hdr(path: Path, rgb: np.ndarray) -> None:
    """Write a Radiance .hdr (RGBE, run-length encoded scanlines, top row first)."""
    q = _rgbe(np.asarray(rgb, np.float64))
    h, w = q.shape[:2]
    body = bytearray()
    for y in range(h):
        body += bytes([2, 2, w >> 8, w & 255])
        for c in range(4):
            body += _rle(q[y, :, c].tobytes())
    head = f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n".encode("ascii")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(head + bytes(body))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--out", type=Path, default=ROOT / "scenes")
    args = ap.parse_args(argv)
    data, out = args.data, args.out
    if not data.is_dir():
        print(f"no shared data at {data}", file=sys.stderr)
        return 1

    from mitexture.assets.envmap import load_envmap
    from mitexture.scenes import write_setup_xml

    for name in PHOTO_SETS:
        for src in sorted((data / "photos" / name).glob("*.jpg")):
            downscale_photo(src, out / "photos" / name / src.name)
    for name, files in MESH_FILES.items():
        for rel in files:
            dst = out / "meshes" / name / Path(rel).name
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(data / "meshes" / rel, dst)
    (out / "meshes" / "pitcher").mkdir(parents=True, exist_ok=True)
    (out / "meshes" / "pitcher" / "pitcher.obj").write_bytes(pitcher_obj().encode("ascii"))
    for name, src in ENVMAPS.items():
        env = load_envmap(data / "hdri" / src).astype(np.float64)
        h, w = env.shape[:2]
        small = env.reshape(h // 2, 2, w // 2, 2, 3).mean((1, 3))
        save_hdr(out / "envmaps" / f"{name}.hdr", small)
    from mitexture.scenes import SETUPS

    for setup in SETUPS:
        write_setup_xml(setup, out)
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"wrote {out} ({total / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
