"""The SD + ControlNet loading layer, run on tiny random models saved in the hub's layout.

Everything is offline (HF_HUB_OFFLINE=1, an empty HF cache): local folders and a fake HF
cache go through the same ``resolve_model`` -> ``from_pretrained`` path real weights take.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import fake_cache_repo

from mitexture.errors import MitextureError
from mitexture.guidance.models import (
    encode_prompts,
    latent_dist_encode,
    load_diffusion_models,
    resolve_model,
)
from mitexture.testing.random_sd import (
    build_random_controlnet,
    save_random_sd,
    unet_config,
)

FAKE_COMMIT = "0123456789abcdef0123456789abcdef01234567"


# no hub, and an empty cache so the user's own HF cache cannot leak into a test
pytestmark = pytest.mark.usefixtures("hub_offline")


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> dict[str, Path]:
    return save_random_sd(tmp_path_factory.mktemp("tiny-sd"), "tiny", seed=0, tiny_vae=True)


@pytest.fixture(scope="module")
def models(saved):
    return load_diffusion_models(str(saved["model"]), str(saved["controlnet"]))


def _is_one_line(msg: str) -> bool:
    return "\n" not in msg and len(msg) < 400


def _copy_model(saved, tmp_path: Path) -> Path:
    dst = tmp_path / "model-copy"
    shutil.copytree(saved["model"], dst)
    return dst


# ----------------------------------------------------------------------------- loading
def test_properties_come_from_the_configs(models, saved):
    assert models.time_embed_dim == 128  # not SD's 1280: nothing may hard-code it
    assert models.vae_scale_factor == 2
    assert models.latent_channels == 4
    assert models.latent_size == 16
    assert models.image_size == 32
    assert models.cross_attention_dim == 32
    assert models.scaling_factor == pytest.approx(0.18215)
    assert models.prediction_type == "epsilon"
    assert type(models.scheduler).__name__ == "DDPMScheduler"
    assert models.scheduler.config.beta_schedule == "scaled_linear"
    assert models.model_path == saved["model"].resolve()
    assert models.controlnet_path == saved["controlnet"].resolve()
    assert models.device == torch.device("cpu") and models.dtype == torch.float32
    assert len(models.model_key) == 16


def test_loaded_models_are_frozen_and_in_eval_mode(models):
    for name in ("text_encoder", "vae", "unet", "controlnet"):
        model = getattr(models, name)
        assert not any(p.requires_grad for p in model.parameters()), name
        assert not any(m.training for m in model.modules()), name


def test_no_controlnet_and_bfloat16(saved):
    m = load_diffusion_models(str(saved["model"]), "none", dtype="bfloat16")
    assert m.controlnet is None and m.controlnet_path is None
    assert {p.dtype for p in m.unet.parameters()} == {torch.bfloat16}
    assert encode_prompts(m, ["a photo"]).dtype == torch.bfloat16


def test_float16_on_cpu_is_refused(saved):
    with pytest.raises(MitextureError, match="float16 needs a CUDA device"):
        load_diffusion_models(str(saved["model"]), None, dtype="float16")


def test_import_is_cheap():
    code = (
        "import sys, mitexture.guidance, mitexture.guidance.models;"
        "print(sorted(m for m in ('torch', 'diffusers', 'transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ----------------------------------------------------------------------------- errors
def test_uncached_hub_id_gives_one_line(saved):
    with pytest.raises(MitextureError) as info:
        load_diffusion_models("nobody/no-such-model", None)
    msg = str(info.value)
    assert _is_one_line(msg)
    assert "nobody/no-such-model" in msg and "--model" in msg
    with pytest.raises(MitextureError) as info:
        load_diffusion_models(str(saved["model"]), "nobody/no-such-controlnet")
    assert _is_one_line(str(info.value)) and "model.controlnet=" in str(info.value)


def test_folder_without_model_index(saved, tmp_path):
    folder = tmp_path / "not-a-pipeline"
    shutil.copytree(saved["model"] / "unet", folder / "unet")
    with pytest.raises(MitextureError) as info:
        resolve_model(str(folder), "model")
    msg = str(info.value)
    assert _is_one_line(msg) and "model_index.json" in msg and str(folder) in msg
    with pytest.raises(MitextureError, match="does not exist"):
        resolve_model(str(tmp_path / "missing"), "model")


def test_truncated_unet_weights_name_the_unet(saved, tmp_path):
    folder = _copy_model(saved, tmp_path)
    weights = folder / "unet" / "diffusion_pytorch_model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(MitextureError) as info:
        load_diffusion_models(str(folder), None)
    msg = str(info.value)
    assert _is_one_line(msg) and "UNet" in msg and str(folder / "unet") in msg


def test_missing_component_config_names_the_component(saved, tmp_path):
    folder = _copy_model(saved, tmp_path)
    (folder / "vae" / "config.json").unlink()
    with pytest.raises(MitextureError) as info:
        load_diffusion_models(str(folder), None)
    msg = str(info.value)
    assert _is_one_line(msg) and "VAE" in msg and "config.json" in msg


def test_controlnet_of_another_base_model_is_refused(saved, models, tmp_path):
    other = dict(models.unet.config)
    other["cross_attention_dim"] = 16
    build_random_controlnet(other, "tiny").save_pretrained(tmp_path / "cn16")
    with pytest.raises(MitextureError, match="does not fit"):
        load_diffusion_models(str(saved["model"]), str(tmp_path / "cn16"))


# ----------------------------------------------------------------------------- HF cache
@pytest.mark.parametrize("env", ["HF_HUB_CACHE", "HF_HOME"])
def test_hub_ids_load_from_the_cache_offline(saved, tmp_path, monkeypatch, env):
    hub = tmp_path / "hub"
    fake_cache_repo(hub, "org/name", saved["model"], FAKE_COMMIT)
    fake_cache_repo(hub, "org/controlnet", saved["controlnet"], FAKE_COMMIT)
    if env == "HF_HOME":
        monkeypatch.delenv("HF_HUB_CACHE")
        monkeypatch.setenv("HF_HOME", str(tmp_path))
    else:
        monkeypatch.setenv("HF_HUB_CACHE", str(hub))
    m = load_diffusion_models("org/name", "org/controlnet")
    assert m.model_path == hub / "models--org--name" / "snapshots" / FAKE_COMMIT
    assert m.controlnet_path.parent.name == "snapshots"
    assert m.time_embed_dim == 128 and m.controlnet is not None
    # the key of a cached snapshot comes from its blob names (content hashes)
    assert m.model_key == load_diffusion_models("org/name", None).model_key


def _damaged_message(spec) -> str:
    with pytest.raises(MitextureError) as info:
        load_diffusion_models(spec, None)
    msg = str(info.value)
    assert _is_one_line(msg), msg
    assert "cannot be downloaded" not in msg and "neither" not in msg, msg
    return msg


def test_damaged_cache_entries_are_named_not_called_missing(saved, tmp_path, monkeypatch):
    """A repo the HF cache holds but cannot serve is reported as damaged, with the folder to
    delete: a refs/main naming a missing snapshot, a link to a deleted blob, a truncated
    blob (found when it loads)."""
    hub = tmp_path / "hub"
    monkeypatch.setenv("HF_HUB_CACHE", str(hub))
    repo = hub / "models--org--name"

    snap = fake_cache_repo(hub, "org/name", saved["model"], FAKE_COMMIT)
    (repo / "refs" / "main").write_text("f" * 40)  # an interrupted or half-copied cache
    msg = _damaged_message("org/name")
    assert "damaged" in msg and f"delete {repo}" in msg and "ffffffffffff" in msg, msg

    (repo / "refs" / "main").write_text(FAKE_COMMIT)
    (snap / "model_index.json").resolve().unlink()  # the link now points nowhere
    msg = _damaged_message("org/name")
    assert "model_index.json is a broken link" in msg and f"delete {repo}" in msg, msg

    shutil.rmtree(repo)
    snap = fake_cache_repo(hub, "org/name", saved["model"], FAKE_COMMIT)
    blob = (snap / "unet" / "diffusion_pytorch_model.safetensors").resolve()
    blob.write_bytes(blob.read_bytes()[:1000])
    msg = _damaged_message("org/name")
    assert "UNet" in msg and f"entry {repo} is corrupt or unreadable" in msg, msg
    assert "delete that folder and download it again" in msg, msg


def test_a_damaged_cache_is_downloaded_again_when_the_hub_answers(saved, monkeypatch):
    import huggingface_hub

    import mitexture.hub as hub

    calls = []

    def fake_snapshot_download(repo_id, *, allow_patterns, local_files_only=False, **kw):
        calls.append(local_files_only)
        return str(saved["controlnet"] if local_files_only else saved["model"])  # no marker

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_snapshot_download)
    monkeypatch.setattr(hub, "hub_offline", lambda: False)
    monkeypatch.setattr(hub, "hub_reachable", lambda: True)
    assert resolve_model("org/half", "model") == saved["model"]
    assert calls == [True, False]


def test_download_asks_only_for_the_diffusers_files(saved, monkeypatch):
    """The online fallback (a stand-in hub here): cache first, then only the fp32
    safetensors, configs and tokenizer; a failed download is one line."""
    import huggingface_hub
    from huggingface_hub.errors import LocalEntryNotFoundError

    import mitexture.hub as hub

    calls = []

    def fake_snapshot_download(repo_id, *, allow_patterns, local_files_only=False, **kw):
        calls.append((repo_id, local_files_only, list(allow_patterns)))
        if local_files_only:
            raise LocalEntryNotFoundError("not cached")
        if repo_id == "org/broken":
            raise ConnectionError("connection reset\nby peer")
        return str(saved["model"])

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_snapshot_download)
    monkeypatch.setattr(hub, "hub_offline", lambda: False)
    monkeypatch.setattr(hub, "hub_reachable", lambda: True)
    assert resolve_model("org/online", "model") == saved["model"]
    assert [c[:2] for c in calls] == [("org/online", True), ("org/online", False)]
    patterns = calls[-1][2]
    assert "unet/diffusion_pytorch_model.safetensors" in patterns
    assert not any(p.endswith((".bin", ".ckpt")) or "fp16" in p or p == "*" for p in patterns)
    with pytest.raises(MitextureError) as info:
        resolve_model("org/broken", "model")
    assert _is_one_line(str(info.value)) and "org/broken" in str(info.value)


# ----------------------------------------------------------------------------- forward
def test_encode_prompts_shape(models):
    emb = encode_prompts(models, ["a photo of sks object, front view", "the back view"])
    assert emb.shape == (2, models.tokenizer.model_max_length, models.cross_attention_dim)
    assert emb.dtype == models.dtype and torch.isfinite(emb).all()
    assert not emb.requires_grad


def test_latent_dist_encode_is_differentiable(models):
    images = torch.rand(2, 3, 32, 32, requires_grad=True)
    latents = latent_dist_encode(models.vae, images * 2 - 1)
    assert latents.shape == (2, 4, 16, 16)
    latents.square().sum().backward()
    assert images.grad is not None and torch.isfinite(images.grad).all()
    assert images.grad.abs().sum() > 0


def test_tiny_vae_encodes_to_the_same_latent_grid(saved):
    m = load_diffusion_models(str(saved["model"]), None, tiny_vae=str(saved["tiny_vae"]))
    assert type(m.vae).__name__ == "AutoencoderTiny"
    assert m.vae_scale_factor == 2 and m.image_size == 32
    images = torch.rand(2, 3, 32, 32, requires_grad=True)
    latents = latent_dist_encode(m.vae, images * 2 - 1)
    assert latents.shape == (2, 4, 16, 16)
    latents.sum().backward()
    assert torch.isfinite(images.grad).all() and images.grad.abs().sum() > 0


def test_controlnet_residuals_fit_the_unet(models):
    b = 2
    latents = torch.randn(b, models.latent_channels, models.latent_size, models.latent_size)
    t = torch.tensor([20, 700])
    emb = encode_prompts(models, ["a photo"] * b)
    cond = torch.rand(b, 3, models.image_size, models.image_size)
    with torch.no_grad():
        down, mid = models.controlnet(
            latents, t, encoder_hidden_states=emb, controlnet_cond=cond, return_dict=False
        )
        eps = models.unet(
            latents,
            t,
            encoder_hidden_states=emb,
            down_block_additional_residuals=down,
            mid_block_additional_residual=mid,
        ).sample
        eps_plain = models.unet(latents, t, encoder_hidden_states=emb).sample
    assert eps.shape == latents.shape and torch.isfinite(eps).all()
    # the random ControlNet's residuals are not zero: the condition reaches the prediction
    assert (eps - eps_plain).abs().mean() > 1e-4


# ----------------------------------------------------------------------------- model key
def test_model_key_is_stable_and_follows_the_unet_weights(saved, tmp_path):
    folder = _copy_model(saved, tmp_path)
    first = load_diffusion_models(str(folder), None).model_key
    assert load_diffusion_models(str(folder), None).model_key == first
    weights = folder / "unet" / "diffusion_pytorch_model.safetensors"
    from diffusers import UNet2DConditionModel

    torch.manual_seed(1)
    UNet2DConditionModel(**unet_config("tiny")).save_pretrained(tmp_path / "other-unet")
    shutil.copyfile(tmp_path / "other-unet" / weights.name, weights)
    # same size, new content: a coarse-mtime filesystem could hide the copy, so age it
    st = weights.stat()
    os.utime(weights, ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000_000))
    assert load_diffusion_models(str(folder), None).model_key != first


@pytest.mark.parametrize(
    "part", ["scheduler/scheduler_config.json", "tokenizer/merges.txt", "text_encoder/config.json"]
)
def test_model_key_follows_the_scheduler_tokenizer_and_text_encoder(saved, tmp_path, part):
    import json

    from mitexture.guidance.models import model_key

    folder = _copy_model(saved, tmp_path)
    first = model_key(folder)
    assert model_key(folder) == first and model_key(folder, dtype=torch.float32) == first
    f = folder / part
    st = f.stat()
    if f.suffix == ".json":  # the mtime is put back below: the content is what counts
        cfg = json.loads(f.read_text())
        key = "beta_end" if "beta_end" in cfg else "layer_norm_eps"
        cfg[key] = float(cfg[key]) * 1.5
        f.write_text(json.dumps(cfg))
    else:
        f.write_text(f.read_text().replace("s k", "k s"))
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert model_key(folder) != first
