"""The command line as a user meets it: help, bad input, a small fit end to end, resume,
export and relight."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from mitexture.cli import main

FAST = ["--steps", "6", "--texture-res", "32", "--spp", "1", "--quiet", "--set", "texture.levels=2"]
FAST += ["--set", "render.views_res=64", "--set", "render.views_spp=4"]


def fit_args(fit_sample, out, *extra):
    return [
        "fit",
        "--views",
        str(fit_sample["views"]),
        "--mesh",
        str(fit_sample["mesh"]),
        "--envmap",
        str(fit_sample["envmap"]),
        "--out",
        str(out),
        *FAST,
        *extra,
    ]


def run_cli(args, capsys):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.err


def test_help_is_fast():
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "mitexture", "--help"], capture_output=True, text=True
    )
    dt = time.perf_counter() - t0
    assert r.returncode == 0 and "fit" in r.stdout and "relight" in r.stdout
    assert dt < 3.0, f"--help took {dt:.2f} s"
    # importing the package must not pull in the heavy libraries
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, mitexture, mitexture.cli; "
            "print(sorted(m for m in ('torch', 'mitsuba', 'drjit', 'trimesh') "
            "if m in sys.modules))",
        ],
        capture_output=True,
        text=True,
    )
    assert r.stdout.strip() == "[]"


def _break(fit_sample, tmp_path, what):
    """Copy the sample and damage one input; returns (views, mesh, envmap) paths."""
    views = tmp_path / "views"
    shutil.copytree(fit_sample["views"], views)
    mesh, env = Path(fit_sample["mesh"]), Path(fit_sample["envmap"])
    tj = views / "transforms.json"
    if what == "missing_mesh":
        mesh = tmp_path / "nope.obj"
    elif what == "mesh_without_faces":
        mesh = tmp_path / "points.obj"
        mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    elif what == "nan_vertices":
        mesh = tmp_path / "nan.obj"
        mesh.write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    elif what == "envmap_not_image":
        env = tmp_path / "env.hdr"
        env.write_text("this is not an image\n")
    elif what == "missing_envmap":
        env = tmp_path / "none.exr"
    elif what == "truncated_json":
        tj.write_text(tj.read_text()[: len(tj.read_text()) // 2])
    elif what == "frame_without_matrix":
        meta = json.loads(tj.read_text())
        del meta["frames"][1]["transform_matrix"]
        tj.write_text(json.dumps(meta))
    elif what == "corrupt_image":
        img = sorted(views.glob("*.png"))[0]
        img.write_bytes(img.read_bytes()[:100])
    elif what == "different_sizes":
        from PIL import Image

        img = sorted(views.glob("*.png"))[0]
        Image.new("RGBA", (20, 20)).save(img)
    elif what == "missing_views":
        shutil.rmtree(views)
    return views, mesh, env


BAD = {
    "missing_mesh": "nope.obj",
    "mesh_without_faces": "face",
    "nan_vertices": "NaN",
    "envmap_not_image": "env.hdr",
    "missing_envmap": "none.exr",
    "truncated_json": "transforms.json",
    "frame_without_matrix": "transform_matrix",
    "corrupt_image": ".png",
    "different_sizes": "size",
    "missing_views": "views",
}


@pytest.mark.parametrize("what", sorted(BAD))
def test_bad_input_one_line_no_result(fit_sample, tmp_path, capsys, what):
    views, mesh, env = _break(fit_sample, tmp_path, what)
    out = tmp_path / "out"
    code, err = run_cli(
        ["fit", "--views", views, "--mesh", mesh, "--envmap", env, "--out", out, *FAST], capsys
    )
    assert code != 0
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mitexture: error:"), err
    assert "Traceback" not in err
    assert BAD[what].lower() in lines[0].lower(), lines[0]
    assert not out.exists(), "a failed run must not leave a result folder"


@pytest.mark.parametrize(
    "flag",
    [
        ["--steps", "0"],
        ["--res", "-3"],
        ["--texture-res", "0"],
        ["--set", "optim.nosuch=1"],
        ["--spp", "0"],
    ],
)
def test_bad_numbers_and_keys(fit_sample, tmp_path, capsys, flag):
    out = tmp_path / "out"
    code, err = run_cli(fit_args(fit_sample, out, *flag), capsys)
    assert code != 0 and err.startswith("mitexture: error:") and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_fit_end_to_end_then_refuse_overwrite_resume_export_relight(fit_sample, tmp_path, capsys):
    out = tmp_path / "res"
    code, err = run_cli(fit_args(fit_sample, out), capsys)
    assert code == 0, err
    for rel in [
        "config.yaml",
        "metrics.json",
        "model.glb",
        "model.obj",
        "model.mtl",
        "scene.xml",
        "textures/albedo.png",
        "textures/roughness.png",
        "textures/metallic.png",
        "textures/albedo.exr",
        "renders/left_front.png",
        "renders/right_back.png",
        "checkpoints/state.pt",
    ]:
        assert (out / rel).is_file(), rel
    m = json.loads((out / "metrics.json").read_text())
    assert m["timings"]["steps"] == 6 and np.isfinite(m["final_loss"])

    # the result folder is self-contained: moved elsewhere, its Mitsuba scene still loads
    from mitexture.render import init

    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    mi = init()
    scene = mi.load_file(str(moved / "scene.xml"))
    img = np.array(mi.render(scene, spp=1))
    assert np.isfinite(img).all() and img[..., :3].max() > 0

    # an existing result is not overwritten by accident
    code, err = run_cli(fit_args(fit_sample, out), capsys)
    assert code != 0 and "--overwrite" in err

    # export regenerates from the checkpoint; at another resolution, beside the result's own
    (out / "model.glb").unlink()
    code, err = run_cli(["export", out, "--format", "glb"], capsys)
    assert code == 0 and (out / "model.glb").is_file(), err
    code, err = run_cli(["export", out, "--format", "glb", "--texture-res", "16"], capsys)
    assert code == 0, err
    import trimesh

    glb = trimesh.load(out / "exports" / "texture_16" / "model.glb")
    geom = next(iter(glb.geometry.values())) if hasattr(glb, "geometry") else glb
    assert geom.visual.material.baseColorTexture.size == (16, 16)

    # relight under the same sky rotated, with a contact sheet
    code, err = run_cli(
        [
            "relight",
            out,
            "--envmap",
            fit_sample["envmap"],
            "--res",
            "24",
            "--spp",
            "2",
            "--out",
            tmp_path / "relit",
            "--turntable",
            "3",
        ],
        capsys,
    )
    assert code == 0, err
    assert (tmp_path / "relit" / "contact_sheet.png").is_file()
    assert (tmp_path / "relit" / "turntable.gif").is_file()


@pytest.mark.parametrize("kind", ["bitmap", "hashgrid"])
def test_resume_continues_a_killed_run(
    fit_sample, tmp_path, capsys, kind, kill_at, restore_threads
):
    """A run killed after a checkpoint past the warm-up resumes, finishes with the full step
    count and lands where an uninterrupted run lands, to a tolerance far below how far the
    maps moved after the kill."""
    from conftest import assert_resumed_like_whole, state_maps

    from mitexture.export.textures import read_textures
    from mitexture.pipeline.run_folder import load_state

    # one render thread: with two, the order of the gradient's scatter-adds varies from run
    # to run, and so the last bits of a step: 1 in 5 whole runs then ended 2 % of the maps'
    # movement away from the resumed one (the same 0.0050 every time: two orders, measured)
    every = ["--set", "optim.checkpoint_every=8", "--steps", "16", "--texture", kind]
    every += ["--set", "optim.warmup=4", "--set", "render.threads=1"]
    if kind == "hashgrid":  # a small table: the same resume, a fraction of the dense gradient
        every += ["--set", "hashgrid.log2_table=12"]
    whole = tmp_path / "whole"
    code, err = run_cli(fit_args(fit_sample, whole, *every), capsys)
    assert code == 0, err

    out = tmp_path / "killed"
    kill_at(12)  # 8 steps past the warm-up, 4 past the checkpoint at 8
    code, err = run_cli(fit_args(fit_sample, out, *every), capsys)
    kill_at(None)
    assert code == 130 and "--resume" in err
    assert not (out / "metrics.json").exists(), "a killed run must not look complete"
    assert load_state(out / "checkpoints" / "state.pt")["step"] == 8
    at_kill = state_maps(out)
    code, err = run_cli(
        [
            "fit",
            "--views",
            fit_sample["views"],
            "--mesh",
            fit_sample["mesh"],
            "--envmap",
            fit_sample["envmap"],
            "--out",
            out,
            "--resume",
            "--quiet",
        ],
        capsys,
    )
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["timings"]["steps"] == 16  # 8 before the kill + 8 after, none repeated
    assert [c["step"] for c in m["curve"]] == list(range(16))
    # the hash field: 6e-8 of the motion when this test runs alone, 3.7e-3 (roughness) after
    # the whole suite with ../shared beside it (the same every time: something earlier tests
    # leave in the process, likely torch's thread settings); a resume that lost a step or the
    # optimiser's state is off by a sizeable share of the motion
    assert_resumed_like_whole(
        read_textures(out / "textures"),
        read_textures(whole / "textures"),
        at_kill,
        rel=1e-3 if kind == "bitmap" else 1e-2,
    )
    assert yaml.safe_load((out / "config.yaml").read_text())["texture"]["kind"] == kind


def test_hashgrid_export_rebakes_the_field_at_any_resolution(fit_sample, tmp_path, capsys):
    """export --texture-res queries the field at the texels of the new resolution; back at the
    fit's own resolution it reproduces the fit's maps exactly."""
    import torch
    import torch.nn.functional as F

    from mitexture.export.textures import read_textures
    from mitexture.pipeline.run_folder import load_mesh
    from mitexture.texture.bake import bake_texels

    out = tmp_path / "field"
    small = ["--set", "hashgrid.log2_table=12"]  # the re-bake does not depend on the table
    code, err = run_cli(
        fit_args(fit_sample, out, "--texture", "hashgrid", "--steps", "30", *small), capsys
    )
    assert code == 0, err
    coarse = read_textures(out / "textures")
    code, err = run_cli(["export", out, "--texture-res", "128"], capsys)
    assert code == 0, err
    fine = read_textures(out / "exports" / "texture_128" / "textures")["albedo"]
    assert fine.shape == (128, 128, 3)
    t = torch.from_numpy(fine).permute(2, 0, 1)[None]
    boxed = F.interpolate(t, size=(32, 32), mode="area")[0].permute(1, 2, 0).numpy()
    inner = bake_texels(load_mesh(out / "checkpoints" / "mesh.npz"), 32).coverage
    err_box = np.abs(boxed - coarse["albedo"])[inner].mean()
    moved = np.abs(coarse["albedo"] - 0.5)[inner].mean()
    # the field was trained at the 32x32 texel points only: between them its finest levels
    # are untrained, so the finer bake agrees with the fit's maps only roughly (measured:
    # mean difference 0.36x the fit's own change of the albedo)
    print(f"re-bake vs fit maps {err_box:.4f} (the fit moved the albedo by {moved:.4f})")
    assert err_box < 0.5 * moved
    code, err = run_cli(["export", out, "--texture-res", "32"], capsys)
    assert code == 0, err
    again = read_textures(out / "textures")
    for k in coarse:
        np.testing.assert_allclose(again[k], coarse[k], atol=1e-6, err_msg=k)


def test_help_config_needs_no_inputs_and_missing_inputs_are_named(capsys):
    assert main(["fit", "--help-config"]) == 0
    out = capsys.readouterr().out
    assert "optim.steps" in out and "texture.material_skip" in out
    code, err = run_cli(["fit", "--out", "somewhere"], capsys)
    assert code == 2 and err.strip() == "mitexture: error: fit needs --views, --mesh, --envmap"
    code, err = run_cli(["export", "/no/such/result"], capsys)
    assert code == 2 and "result folder not found" in err


def _printed_config(argv, capsys):
    """--help-config's printout as {key: value} and {key: the other backend's value}."""
    import ast

    assert main(argv) == 0
    values, notes = {}, {}
    for line in capsys.readouterr().out.splitlines():
        if line.startswith(("#", " ")):
            continue
        key, _, rest = line.partition(" = ")
        value, _, note = rest.partition("  # ")
        values[key] = ast.literal_eval(value)
        if note:
            notes[key] = ast.literal_eval(note.split(": ", 1)[1])
    return values, notes


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
    return out


def test_help_config_prints_the_values_a_default_run_uses(capsys):
    """Key by key, --help-config prints the configuration a run without flags resolves: for
    transfer the tiny backend's (not the classes' Stable Diffusion defaults), with the value
    under --backend diffusers beside every key where it differs."""
    from mitexture.config import FitConfig, load_config, load_transfer_config, to_dict

    values, notes = _printed_config(["fit", "--help-config"], capsys)
    assert values == _flat(to_dict(load_config(FitConfig))) and not notes
    values, notes = _printed_config(["transfer", "--help-config"], capsys)
    tiny = _flat(to_dict(load_transfer_config()))
    sd = _flat(to_dict(load_transfer_config(None, ["model.backend=diffusers"])))
    assert values == tiny
    assert notes == {k: v for k, v in sd.items() if v != tiny[k]}
    assert (values["optim.colour_anchor"], notes["optim.colour_anchor"]) == (0.3, 0.0)
    assert (values["optim.steps"], notes["optim.steps"]) == (400, 2000)
    # the flags given are part of the values shown
    values, _ = _printed_config(["transfer", "--steps", "7", "--help-config"], capsys)
    assert values["optim.steps"] == 7


def test_unknown_config_keys_suggest_the_closest(capsys):
    code, err = run_cli(["fit", "--help-config", "--set", "optim.stepz=3"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "did you mean optim.steps?" in err and "--help-config" in err


def test_version_and_fits_device_flag(capsys):
    """``--version`` names the installed version; fit's ``--device cuda`` renders with
    Mitsuba's CUDA variant (shown by --help-config, so no GPU is needed to check it)."""
    from importlib.metadata import version

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert (
        done.value.code == 0
        and capsys.readouterr().out.strip() == f"mitexture {version('mitexture')}"
    )
    values, _ = _printed_config(["fit", "--device", "cuda", "--help-config"], capsys)
    assert values["render.variant"] == "cuda_ad_rgb"
    values, _ = _printed_config(["fit", "--device", "cpu", "--help-config"], capsys)
    assert values["render.variant"] != "cuda_ad_rgb"
