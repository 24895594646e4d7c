"""Nothing a user owns is lost and no result lies: --overwrite, --resume, one writer at a
time, sweeps' workers, meshes at any scale, derived outputs, honest errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import fit_argv

from mitexture.cli import main


def run(argv, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err.strip()


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# --------------------------------------------------------------------------- --overwrite
def test_overwrite_refuses_a_folder_holding_the_runs_inputs(fit_sample, tmp_path, capsys):
    """--out at the views folder, or at a project folder above the inputs: refused, and
    every input stays as it was."""
    import shutil

    project = tmp_path / "project"
    shutil.copytree(fit_sample["views"], project / "views")
    (project / "notes.txt").write_text("my notes")
    before = tree(project)
    for out in (project / "views", project):
        code, err = run(
            fit_argv(fit_sample, out, "--steps", "2", "--overwrite", views=project / "views"),
            capsys,
        )
        assert code == 2 and len(err.splitlines()) == 1 and "holds the run's input" in err, err
    assert tree(project) == before


def test_overwrite_replaces_only_what_the_result_owns(fit_sample, result_copy, capsys):
    out = result_copy
    (out / "my_notes.txt").write_text("keep me")
    (out / "renders" / "left_front.png").write_bytes(b"stale")
    code, err = run(fit_argv(fit_sample, out, "--steps", "3", "--overwrite"), capsys)
    assert code == 0, err
    assert (out / "my_notes.txt").read_text() == "keep me"
    assert (out / "renders" / "left_front.png").read_bytes() != b"stale"
    assert json.loads((out / "metrics.json").read_text())["timings"]["steps"] == 3


def test_overwrite_refuses_a_folder_that_is_not_a_result(fit_sample, tmp_path, capsys):
    out = tmp_path / "docs"
    out.mkdir()
    (out / "thesis.tex").write_text("\\section{}")
    code, err = run(fit_argv(fit_sample, out, "--steps", "2", "--overwrite"), capsys)
    assert code == 2 and "not a mitexture result" in err, err
    assert (out / "thesis.tex").read_text() == "\\section{}"


def test_demo_overwrite_refuses_a_folder_that_is_not_a_demo(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "photo.jpg").write_bytes(b"\xff\xd8")
    code, err = run(["demo", "--out", out, "--overwrite", "--quiet"], capsys)
    assert code == 2 and "not" in err, err
    assert (out / "photo.jpg").read_bytes() == b"\xff\xd8"


# --------------------------------------------------------------------------- --resume
def test_resume_refuses_another_run_and_records_a_new_step_count(
    fit_sample, tmp_path, capsys, kill_at
):
    from mitexture.testing.procedural import procedural_mesh, save_obj

    out = tmp_path / "r"
    kill_at(4)
    assert (
        run(fit_argv(fit_sample, out, "--steps", "8", "--set", "optim.checkpoint_every=2"), capsys)[
            0
        ]
        == 130
    )
    kill_at(None)
    run_json = (out / "checkpoints" / "run.json").read_text()

    tm = procedural_mesh()
    tm.vertices = tm.vertices * 1.1
    other = save_obj(tmp_path / "other.obj", tm)
    code, err = run(fit_argv(fit_sample, out, "--resume", mesh=other), capsys)
    assert code == 2 and "other inputs" in err and "mesh" in err, err
    code, err = run(fit_argv(fit_sample, out, "--resume", "--set", "optim.lr=0.5"), capsys)
    assert code == 2 and "optim.lr" in err, err
    assert (out / "checkpoints" / "run.json").read_text() == run_json  # refusals change nothing

    code, err = run(fit_argv(fit_sample, out, "--resume", "--steps", "10"), capsys)
    assert code == 0, err
    rec = json.loads((out / "checkpoints" / "run.json").read_text())
    assert rec["changes"] == [{"key": "optim.steps", "from": 8, "to": 10, "at_step": 4}]
    assert json.loads((out / "metrics.json").read_text())["timings"]["steps"] == 10
    # a finished run: resuming it without a change has nothing to do
    code, err = run(fit_argv(fit_sample, out, "--resume"), capsys)
    assert code == 2 and "finished" in err, err


def test_ctrl_c_checkpoints_the_step_in_flight(fit_sample, tmp_path, capsys, monkeypatch):
    from mitexture.pipeline.run_folder import load_state
    from mitexture.pipeline.trainer import Trainer

    real = Trainer.run_step

    def interrupted(self, objective):
        if self.step == 5:
            os.kill(os.getpid(), signal.SIGINT)  # arrives while the step runs
        return real(self, objective)

    monkeypatch.setattr(Trainer, "run_step", interrupted)
    out = tmp_path / "r"
    code, err = run(
        fit_argv(fit_sample, out, "--steps", "12", "--set", "optim.checkpoint_every=10"), capsys
    )
    assert code == 130 and "--resume" in err
    assert load_state(out / "checkpoints" / "state.pt")["step"] == 6  # not 0: the step was kept


def test_a_run_killed_before_its_first_checkpoint_resumes_from_the_start(fit_sample, tmp_path):
    """kill -9 before the first checkpoint leaves the recorded inputs and no state: --resume
    runs it from step 0 (and a plain rerun says to use --resume)."""
    out = tmp_path / "r"
    argv = fit_argv(fit_sample, out, "--steps", "400", "--set", "optim.checkpoint_every=400")
    proc = subprocess.Popen([sys.executable, "-m", "mitexture", *argv], stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not (out / "checkpoints" / "run.json").is_file() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    proc.kill()
    proc.wait()
    assert (out / "checkpoints" / "run.json").is_file()
    assert not (out / "checkpoints" / "state.pt").exists()
    r = subprocess.run([sys.executable, "-m", "mitexture", *argv], capture_output=True, text=True)
    assert r.returncode == 2 and "--resume" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "mitexture", *fit_argv(fit_sample, out, "--resume", "--steps", "3")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "metrics.json").read_text())["timings"]["steps"] == 3


# --------------------------------------------------------------------------- one writer
HOLD_LOCK = """
import sys, time
from mitexture.files import lock
with lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_a_second_writer_into_a_live_runs_folder_is_refused(fit_sample, result_copy, capsys):
    out = result_copy
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(out / ".lock")], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = tree(out)
        for extra in (["--overwrite"], ["--resume", "--steps", "4"]):
            code, err = run(fit_argv(fit_sample, out, *extra), capsys)
            assert code == 2 and "another mitexture run" in err and str(holder.pid) in err, err
        assert tree(out) == before
    finally:
        holder.kill()
        holder.wait()
    # the lock dies with its holder: the folder is writable again
    assert run(fit_argv(fit_sample, out, "--steps", "2", "--overwrite"), capsys)[0] == 0


SWEEP_PARENT = """
import sys, time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing as mp
from mitexture.sweep.executors import die_with_parent

def work():
    import os
    print(os.getpid(), flush=True)
    time.sleep(120)

if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=die_with_parent)
    pool.submit(work)
    time.sleep(120)
"""


def test_workers_die_with_their_sweep_even_when_it_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(SWEEP_PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    os.kill(child, 0)  # alive
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(child, signal.SIGKILL)
    pytest.fail("the worker outlived its sweep")


def test_stop_workers_terminates_then_kills():
    import multiprocessing as mp

    from mitexture.sweep.executors import stop_workers

    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=time.sleep, args=(60,)) for _ in range(2)]
    for p in procs:
        p.start()
    stop_workers(procs, grace_s=5)
    assert all(not p.is_alive() for p in procs)


# --------------------------------------------------------------------------- meshes at any scale
def _vase(tmp_path, name, transform):
    from mitexture.testing.procedural import procedural_mesh

    tm = procedural_mesh()
    tm.vertices = transform(np.asarray(tm.vertices, np.float64))
    path = tmp_path / f"{name}.obj"
    tm.export(path)
    return path


@pytest.mark.parametrize(
    "name, transform",
    [
        ("tiny", lambda v: v * 1e-5),
        ("huge_far", lambda v: v * 1e6 + 1e7),
        ("georeferenced", lambda v: v * 20.0 + np.array([5.2e5, 12.0, 4.5e6])),
    ],
)
def test_a_mesh_at_any_scale_or_offset_renders_as_the_original(tmp_path, name, transform):
    from mitexture.assets.mesh import load_mesh
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import standard_views

    maps = {
        "albedo": np.random.default_rng(0).uniform(0.2, 0.8, (32, 32, 3)).astype(np.float32),
        "roughness": np.full((32, 32, 1), 0.5, np.float32),
        "metallic": np.zeros((32, 32, 1), np.float32),
    }
    env = np.ones((16, 32, 3), np.float32)
    env[2:6, 10:14] = 20.0
    images = []
    for mesh_path in (_vase(tmp_path, "original", lambda v: v), _vase(tmp_path, name, transform)):
        mesh = load_mesh(mesh_path)
        r = Renderer(mesh, env, texture_res=32)
        cams = standard_views(mesh.center, mesh.radius, res=48)
        images.append([r.render_image(maps, c, spp=32, seed=1) for c in cams.values()])
    for a, b in zip(*images, strict=True):
        assert a[..., 3].max() > 0.5, "the original must be in view"
        diff = np.abs(a - b).mean() / a[..., :3].mean()
        assert diff < 0.02, f"{name}: renders differ by {diff:.3f} of the image mean"


def test_a_result_whose_renders_show_nothing_is_an_error_not_a_result(
    fit_sample, tmp_path, capsys, monkeypatch
):
    from mitexture.render.bridge import Renderer

    real = Renderer.render_aov

    def blind(self, camera, **kw):
        out = real(self, camera, **kw)
        out["mask"] = np.zeros_like(out["mask"])
        return out

    monkeypatch.setattr(Renderer, "render_aov", blind)
    out = tmp_path / "r"
    code, err = run(fit_argv(fit_sample, out, "--steps", "2"), capsys)
    assert code == 2 and "does not show" in err, err
    assert not (out / "metrics.json").exists()


# --------------------------------------------------------------------------- derived outputs
def test_export_at_another_resolution_goes_beside_the_result(result_copy, capsys):
    out = result_copy
    own = tree(out / "textures")
    code, err = run(["export", out, "--texture-res", "8"], capsys)
    assert code == 0, err
    assert tree(out / "textures") == own
    from mitexture.export.textures import read_textures

    assert read_textures(out / "exports" / "texture_8" / "textures")["albedo"].shape == (8, 8, 3)


def test_relight_keeps_envmaps_of_the_same_name_apart(result_copy, tmp_path, capsys):
    from mitexture.assets.envmap import save_envmap_exr

    out = result_copy
    save_envmap_exr(tmp_path / "a" / "ok.exr", np.full((8, 16, 3), 0.2, np.float32))
    save_envmap_exr(tmp_path / "b" / "ok.exr", np.full((8, 16, 3), 3.0, np.float32))
    argv = [
        "relight",
        out,
        "--envmap",
        tmp_path / "a" / "ok.exr",
        "--envmap",
        tmp_path / "b" / "ok.exr",
    ]
    code, err = run([*argv, "--res", "24", "--spp", "2"], capsys)
    assert code == 0, err
    dim = (out / "relight" / "a_ok" / "left_front.png").read_bytes()
    bright = (out / "relight" / "b_ok" / "left_front.png").read_bytes()
    assert dim != bright


@pytest.mark.parametrize(
    "flag, value", [("--scale", "-1"), ("--scale", "nan"), ("--rotation", "inf")]
)
def test_relight_refuses_meaningless_light(fit_sample, result_copy, capsys, flag, value):
    out = result_copy
    code, err = run(["relight", out, "--envmap", fit_sample["envmap"], flag, value], capsys)
    assert code == 2 and flag in err, err


# --------------------------------------------------------------------------- honest errors
@pytest.mark.parametrize(
    "damage, words",
    [
        ("checkpoints/mesh.npz", "mesh.npz"),
        ("config.yaml", "config.yaml"),
        ("checkpoints/run.json", "run.json"),
    ],
)
def test_a_damaged_result_file_is_named_in_one_line(result_copy, capsys, damage, words):
    out = result_copy
    (out / damage).write_bytes(b"\x00garbage: [unclosed")
    code, err = run(["export", out], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and words in err, err


def test_a_full_disk_is_one_line_naming_the_file(fit_sample, tmp_path, capsys, monkeypatch):
    from mitexture.export import gltf

    def full(path, data):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(gltf, "write_bytes", full)
    code, err = run(fit_argv(fit_sample, tmp_path / "r", "--steps", "1"), capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "model.glb" in err and "No space left" in err
    assert not (tmp_path / "r" / "metrics.json").exists()


def test_the_sweep_opens_its_inputs_up_front(tmp_path, fit_sample, capsys):
    from mitexture.assets.images import save_exr

    (tmp_path / "empty").mkdir()
    bad = np.ones((8, 16, 3), np.float32)
    bad[2, 3] = np.nan
    save_exr(tmp_path / "nan.exr", bad)
    for photos, env, words in (
        (tmp_path / "empty", "studio", "no images"),
        (fit_sample["views"], str(tmp_path / "nan.exr"), "nan.exr"),
    ):
        grid = tmp_path / "g.yaml"
        grid.write_text(
            textwrap.dedent(
                f"""
                photos: {{p: {photos}}}
                meshes: {{m: {fit_sample["mesh"]}}}
                envmaps: {{e: {env}}}
                """
            )
        )
        code, err = run(["sweep", grid, "--executor", "local", "--dry-run"], capsys)
        assert code == 2 and words in err, err


# --------------------------------------------------------------------------- uv generation
def test_uv_generation_of_a_big_mesh_warns_and_runs_apart(tmp_path, monkeypatch):
    """Above the in-process size the atlas is made in a child process (the same atlas),
    with a warning naming the face count past the warning size."""
    import trimesh

    from mitexture.assets import mesh as M

    tm = trimesh.creation.icosphere(subdivisions=3)
    tm.vertices = tm.vertices * [1.0, 0.7, 1.3]
    path = tmp_path / "blob.ply"
    tm.export(path)
    here = M.load_mesh(path, cache_dir=tmp_path / "c1")
    monkeypatch.setattr(M, "_UNWRAP_IN_PROCESS_FACES", 10)
    monkeypatch.setattr(M, "UNWRAP_WARN_FACES", 100)
    with pytest.warns(UserWarning, match="1,280 faces"):
        apart = M.load_mesh(path, cache_dir=tmp_path / "c2")
    np.testing.assert_array_equal(here.uv, apart.uv)
    np.testing.assert_array_equal(here.faces, apart.faces)


def test_a_crash_inside_xatlas_is_a_one_line_error(tmp_path):
    """xatlas 0.0.11 segfaults on this icosphere; the run gets a one-line error instead."""
    import trimesh

    from mitexture.assets import mesh as M
    from mitexture.errors import MitextureError

    tm = trimesh.creation.icosphere(subdivisions=6)
    v = np.asarray(tm.vertices, np.float32) * 100
    with pytest.raises(MitextureError, match="xatlas failed"):
        M.generate_uv_atlas(v, np.asarray(tm.faces, np.uint32), cache_dir=tmp_path)


def test_an_inverted_mask_is_named_in_one_line(tmp_path, capsys):
    from conftest import write_photos

    from mitexture.assets.images import load_image, save_png
    from mitexture.testing.procedural import procedural_mesh, save_obj

    photos = write_photos(tmp_path / "photos", size=(72, 80))
    masks = tmp_path / "masks"
    for f in sorted(photos.iterdir()):
        a = 1.0 - load_image(f)[..., 3]  # the background marked white
        save_png(masks / f.name, np.dstack([a, a, a]).astype(np.float32), srgb=False)
    mesh = save_obj(tmp_path / "vase.obj", procedural_mesh())
    argv = [
        "transfer",
        "--images",
        photos,
        "--masks",
        masks,
        "--mesh",
        mesh,
        "--out",
        tmp_path / "r",
    ]
    code, err = run(argv, capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "00.png looks inverted" in err, err
    assert not (tmp_path / "r").exists()


def test_a_result_without_its_envmap_copy_says_so(result_copy, capsys):
    """No quiet fall-back to the path the run once read its envmap from."""
    out = result_copy
    (out / "envmap.exr").unlink()
    code, err = run(["export", out], capsys)
    assert code == 2 and "no envmap" in err, err
