"""Rebuild ``scenes/`` (the bundled sample) from the shared data beside the repository.

    python scripts/make_scenes.py [--data ../shared/data]

What it writes, and why each file is small enough to ship (``scenes/README.md`` names every
file's source and licence):

* ``photos/<set>/NN.jpg``: the CC-BY-4.0 DreamBooth photos, longest side 768 px (Lanczos),
  JPEG quality 90, no metadata. The masks and the tiny prior work far below that size.
* ``meshes/``: Spot (its OBJ, MTL and ground-truth albedo, unchanged), the Utah teapot (no
  UVs, open; unchanged), the EVO bowl (glTF 2.0 + its buffer, unchanged, with its licence).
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
    "teapot": ("teapot_newell/teapot.obj",),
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
