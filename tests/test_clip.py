"""CLIP image-feature similarity, run on a tiny random CLIP saved in the hub's layout.

Everything is offline (HF_HUB_OFFLINE=1, an empty HF cache): local folders and a fake HF
cache go through the same resolve -> from_pretrained path real weights take.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import fake_cache_repo

from mitexture.errors import MitextureError
from mitexture.evaluate.clip import (
    DEFAULT_CLIP,
    ClipPreprocess,
    clip_on_disk,
    clip_similarity,
    frame_for_clip,
    load_clip,
    resolve_clip,
)
from mitexture.testing.random_clip import save_random_clip

FAKE_COMMIT = "89abcdef0123456789abcdef0123456789abcdef"


# no hub, and an empty cache so the user's own HF cache cannot leak into a test
pytestmark = pytest.mark.usefixtures("hub_offline")


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory) -> Path:
    return save_random_clip(tmp_path_factory.mktemp("tiny-clip"), seed=0)


@pytest.fixture(scope="module")
def emb(clip_dir):
    return load_clip(str(clip_dir))


def disc(colour, size=(60, 80), centre=(0.5, 0.5), radius=0.35, background=1.0):
    """An (image, mask) pair: a disc of ``colour`` (radius relative to the image's shorter
    side) with a darker stripe through its centre, on ``background``."""
    h, w = size
    r = radius * min(h, w)
    yy, xx = np.mgrid[0:h, 0:w]
    mask = (np.hypot(yy - centre[0] * h, xx - centre[1] * w) < r).astype(np.float32)
    image = np.full((h, w, 3), background, np.float32)
    image[mask > 0] = colour
    stripe = (mask > 0) & (np.abs(yy - centre[0] * h) < 0.25 * r)
    image[stripe] = np.asarray(colour, np.float32) * 0.4
    return image, mask


def _reference_processor(folder):
    """transformers' own CLIP preprocessing without torchvision (the PIL backend)."""
    import transformers

    cls = getattr(transformers, "CLIPImageProcessorPil", None) or transformers.CLIPImageProcessor
    return cls if folder is None else cls.from_pretrained(folder)


def _one_line(msg: str) -> bool:
    return "\n" not in msg and len(msg) < 400


# --------------------------------------------------------------------------- the folder
def test_random_clip_folder_has_the_hub_layout(clip_dir, emb):
    for name in ("config.json", "model.safetensors", "preprocessor_config.json", "vocab.json"):
        assert (clip_dir / name).is_file(), name
    assert json.loads((clip_dir / "config.json").read_text())["model_type"] == "clip"
    assert emb.embed_dim == 32 and emb.preprocess.crop == (32, 32)
    # the same seed gives the same weights
    again = save_random_clip(clip_dir.parent / "again", seed=0)
    assert (again / "model.safetensors").read_bytes() == (
        clip_dir / "model.safetensors"
    ).read_bytes()


# --------------------------------------------------------------------------- preprocessing
@pytest.mark.parametrize(
    "cfg",
    [
        None,  # the random CLIP's own preprocessor_config.json
        {"size": {"shortest_edge": 40}, "crop_size": {"height": 32, "width": 32}},
        {"size": 40, "crop_size": 32},  # the older spelling (openai's repos use it)
        {"size": {"shortest_edge": 40}, "crop_size": {"height": 48, "width": 44}},  # padding
        {"size": {"height": 30, "width": 50}, "crop_size": {"height": 24, "width": 24}},
        {"size": 37, "crop_size": 37, "image_mean": [0.5, 0.4, 0.3], "resample": 2},
    ],
)
def test_preprocessing_matches_clip_image_processor(clip_dir, cfg):
    if cfg is None:
        ref = _reference_processor(clip_dir)
        mine = ClipPreprocess.from_config(
            json.loads((clip_dir / "preprocessor_config.json").read_text())
        )
    else:
        ref = _reference_processor(None)(**cfg)
        mine = ClipPreprocess.from_config(cfg)
    rng = np.random.default_rng(0)
    for shape in [(45, 70), (91, 33), (40, 40), (17, 23)]:
        u8 = (rng.random((*shape, 3)) * 255).astype(np.uint8)
        expected = ref(images=[u8], return_tensors="np")["pixel_values"][0]
        got = mine(u8)
        assert got.shape == expected.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, expected, atol=1e-5)
        # a float image is its 8-bit quantisation
        np.testing.assert_array_equal(mine(u8 / 255.0), got)


def test_preprocessing_defaults_without_a_config():
    pre = ClipPreprocess.from_config(None, image_size=224)
    assert pre.size == {"shortest_edge": 224} and pre.crop == (224, 224)
    assert pre.mean == pytest.approx((0.48145466, 0.4578275, 0.40821073))
    with pytest.raises(MitextureError, match="RGB"):
        pre(np.zeros((8, 8, 4), np.uint8))


# --------------------------------------------------------------------------- framing
def test_frame_for_clip_centres_the_foreground_on_white():
    image, mask = disc([0.8, 0.2, 0.1], size=(120, 160), centre=(0.3, 0.7), radius=0.2)
    framed = frame_for_clip(image, mask, size=64, margin=0.1)
    assert framed.shape == (64, 64, 3) and framed.dtype == np.float32
    obj = (framed < 0.99).any(-1)
    rows, cols = np.flatnonzero(obj.any(1)), np.flatnonzero(obj.any(0))
    # the disc's bounding box is 64 * 0.8 px wide and centred (off-centre in the photo)
    assert rows[-1] - rows[0] + 1 == pytest.approx(51, abs=1)
    assert cols[-1] - cols[0] + 1 == pytest.approx(51, abs=1)
    assert (rows[0] + rows[-1]) / 2 == pytest.approx(31.5, abs=1)
    assert (cols[0] + cols[-1]) / 2 == pytest.approx(31.5, abs=1)
    np.testing.assert_allclose(framed[~obj], 1.0)
    # the same object photographed from twice as far frames (nearly) the same
    far_image, far_mask = disc([0.8, 0.2, 0.1], size=(120, 160), centre=(0.6, 0.4), radius=0.1)
    far = frame_for_clip(far_image, far_mask, size=64, margin=0.1)
    assert np.abs(far - framed).mean() < 0.02


# --------------------------------------------------------------------------- the similarity
def test_similarity_of_an_image_with_itself_is_one(emb):
    red, blue = disc([0.8, 0.1, 0.1])[0], disc([0.1, 0.2, 0.8], centre=(0.4, 0.6))[0]
    same = clip_similarity([red], [red], emb)
    assert same["similarity"] == pytest.approx(1.0, abs=1e-6)
    other = clip_similarity([red], [red, blue], emb)
    assert other["per_view"][0] == pytest.approx(1.0, abs=1e-6)
    assert other["per_view"][1] < 1.0 - 1e-4
    assert other["similarity"] == pytest.approx(np.mean(other["per_view"]))
    assert clip_similarity([blue], [red], emb)["similarity"] == pytest.approx(
        clip_similarity([red], [blue], emb)["similarity"], abs=1e-9
    )


def test_similarity_equals_a_direct_transformers_computation(clip_dir, emb):
    """Embed with transformers' CLIPModel and processor directly, normalise, average the
    cosine matrix: the metric must give the same numbers."""
    import torch
    from transformers import CLIPModel

    rng = np.random.default_rng(1)
    photos = [(rng.random((50 + 7 * i, 64, 3)) * 255).astype(np.uint8) for i in range(3)]
    views = [(disc(rng.random(3), size=(48, 48))[0] * 255).astype(np.uint8) for _ in range(4)]
    got = clip_similarity(photos, views, str(clip_dir))  # by folder: load_clip inside

    model = CLIPModel.from_pretrained(clip_dir).eval()
    proc = _reference_processor(clip_dir)

    def embed(images):
        pixels = torch.from_numpy(proc(images=images, return_tensors="np")["pixel_values"])
        with torch.no_grad():
            f = model.get_image_features(pixel_values=pixels)
        f = f if torch.is_tensor(f) else f.pooler_output  # transformers 5 returns an output
        f = f.double().numpy()
        return f / np.linalg.norm(f, axis=1, keepdims=True)

    cos = embed(photos) @ embed(views).T
    assert got["similarity"] == pytest.approx(cos.mean(), abs=1e-6)
    np.testing.assert_allclose(got["per_view"], cos.mean(0), atol=1e-6)
    np.testing.assert_allclose(got["per_photo"], cos.mean(1), atol=1e-6)
    assert len(got["per_view"]) == 4 and len(got["per_photo"]) == 3


def test_pairs_are_framed_over_white(emb):
    """(image, mask) pairs are composited over white: what lies outside the mask, and
    where the object sits in the photo, do not change the score."""
    white = disc([0.7, 0.5, 0.1], background=1.0)
    black = disc([0.7, 0.5, 0.1], background=0.0)
    moved = disc([0.7, 0.5, 0.1], size=(90, 70), centre=(0.6, 0.4))
    view = disc([0.2, 0.6, 0.3])
    ref = clip_similarity([white], [view], emb)["similarity"]
    assert clip_similarity([black], [view], emb)["similarity"] == pytest.approx(ref, abs=1e-6)
    assert clip_similarity([moved], [view], emb)["similarity"] == pytest.approx(ref, abs=1e-3)
    # the pair is the same as its framed RGB image given directly
    framed = [emb.frame(*white)]
    assert clip_similarity(framed, [emb.frame(*view)], emb)["similarity"] == pytest.approx(
        ref, abs=1e-9
    )
    # unframed, the black background is seen: a different score
    assert abs(clip_similarity([black[0]], [view], emb)["similarity"] - ref) > 1e-4


def test_vision_only_checkpoints_load_too(clip_dir, emb, tmp_path):
    """A CLIPVisionModelWithProjection folder (IP-Adapter's image encoders) embeds the same."""
    import torch
    from transformers import CLIPModel, CLIPVisionConfig, CLIPVisionModelWithProjection

    full = CLIPModel.from_pretrained(clip_dir)
    vcfg = CLIPVisionConfig(**{**full.config.vision_config.to_dict(), "projection_dim": 32})
    vision = CLIPVisionModelWithProjection(vcfg)
    with torch.no_grad():
        vision.vision_model.load_state_dict(full.vision_model.state_dict())
        vision.visual_projection.load_state_dict(full.visual_projection.state_dict())
    vision.save_pretrained(tmp_path / "vision")
    (tmp_path / "vision" / "preprocessor_config.json").write_bytes(
        (clip_dir / "preprocessor_config.json").read_bytes()
    )
    images = [disc([0.8, 0.3, 0.1])[0], disc([0.1, 0.4, 0.7])[0]]
    np.testing.assert_allclose(
        load_clip(str(tmp_path / "vision")).embed(images), emb.embed(images), atol=1e-6
    )


# --------------------------------------------------------------------------- finding weights
def test_missing_weights_give_one_line(tmp_path, clip_dir):
    assert clip_on_disk(DEFAULT_CLIP) is None
    with pytest.raises(MitextureError) as e:
        resolve_clip(DEFAULT_CLIP)
    assert _one_line(str(e.value)) and f"hf download {DEFAULT_CLIP}" in str(e.value)
    with pytest.raises(MitextureError, match="on disk") as e:
        resolve_clip(DEFAULT_CLIP, download=False)
    with pytest.raises(MitextureError, match="does not exist") as e:
        resolve_clip(str(tmp_path / "no-such-clip"))
    assert _one_line(str(e.value)) and "--clip DIR" in str(e.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.json").write_text((clip_dir / "config.json").read_text())
    with pytest.raises(MitextureError, match="no weights"):
        resolve_clip(str(empty))
    assert clip_on_disk(str(empty)) is None
    bert = tmp_path / "bert"
    bert.mkdir()
    (bert / "config.json").write_text(json.dumps({"model_type": "bert"}))
    (bert / "model.safetensors").write_bytes(b"")
    with pytest.raises(MitextureError, match="not a CLIP model"):
        load_clip(str(bert))


def test_hub_id_loads_from_the_cache_offline(tmp_path, monkeypatch, clip_dir, emb):
    hub = tmp_path / "hub"
    fake_cache_repo(hub, DEFAULT_CLIP, clip_dir, FAKE_COMMIT)
    monkeypatch.setenv("HF_HUB_CACHE", str(hub))
    folder = clip_on_disk(DEFAULT_CLIP)
    assert folder == hub / "models--openai--clip-vit-base-patch32" / "snapshots" / FAKE_COMMIT
    cached = load_clip(DEFAULT_CLIP, download=False)
    assert cached.name == DEFAULT_CLIP and cached.folder == folder
    image = [disc([0.3, 0.6, 0.2])[0]]
    np.testing.assert_allclose(cached.embed(image), emb.embed(image), atol=1e-9)


def test_a_damaged_cache_is_named_not_called_missing(tmp_path, monkeypatch, clip_dir):
    """A CLIP the HF cache holds but cannot serve: the weights' blob deleted (a broken link),
    then truncated (found when it loads). Each is one line naming the entry to delete."""
    hub = tmp_path / "hub"
    monkeypatch.setenv("HF_HUB_CACHE", str(hub))
    repo = hub / "models--openai--clip-vit-base-patch32"
    snap = fake_cache_repo(hub, DEFAULT_CLIP, clip_dir, FAKE_COMMIT)
    blob = (snap / "model.safetensors").resolve()
    data = blob.read_bytes()
    blob.unlink()
    assert clip_on_disk(DEFAULT_CLIP) == repo  # on disk, if broken: loading says what is wrong
    for download in (False, True):
        with pytest.raises(MitextureError) as e:
            load_clip(DEFAULT_CLIP, download=download)
        msg = str(e.value)
        assert _one_line(msg) and "damaged" in msg and f"delete {repo}" in msg, msg
        assert "model.safetensors is a broken link" in msg and "on disk" not in msg, msg
    blob.write_bytes(data[:1000])
    with pytest.raises(MitextureError) as e:
        load_clip(DEFAULT_CLIP, download=False)
    msg = str(e.value)
    assert _one_line(msg) and f"entry {repo} is corrupt or unreadable" in msg, msg
    assert "delete that folder" in msg, msg


def test_import_is_light():
    code = (
        "import sys, mitexture.evaluate.clip, mitexture.evaluate.suite, "
        "mitexture.evaluate.command; print(sorted(m for m in ('torch', 'transformers', "
        "'mitsuba', 'drjit', 'huggingface_hub') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "[]", r.stderr
