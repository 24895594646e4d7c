"""``mitexture sweep``: grid expansion and checks, layered presets, the cache lock, runs on the
local pool and on a local Ray cluster (results.csv, --resume, a failing run, a killed run)."""

from __future__ import annotations

import csv
import importlib.util
import json
import threading
import time
from pathlib import Path

import pytest
import yaml
from conftest import write_photos

from mitexture.cli import main
from mitexture.errors import MitextureError
from mitexture.sweep.grid import load_grid, run_config

ROOT = Path(__file__).resolve().parents[1]

# the quick preset made smaller still: these runs test the sweep, not the look
TINY = [
    "tiny.steps=3",
    "tiny.photo_res=40",
    "optim.steps=3",
    "optim.checkpoint_every=2",
    "render.res=32",
    "render.spp=2",
    "render.views_res=32",
    "render.views_spp=2",
    "texture.res=32",
    "texture.levels=2",
]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two photo sets, a broken one (an unreadable JPEG), and a vase mesh."""
    from mitexture.testing.procedural import procedural_mesh, save_obj

    d = tmp_path_factory.mktemp("sweep_data")
    write_photos(d / "discs", size=(56, 64), seed=0)
    write_photos(d / "rings", size=(56, 64), seed=3)
    (d / "broken").mkdir()
    (d / "broken" / "a.jpg").write_bytes(b"\xff\xd8 this is not a jpeg")
    save_obj(d / "vase.obj", procedural_mesh())
    return d


def write_grid(path: Path, **kw) -> Path:
    grid = {
        "photos": ["discs"],
        "meshes": ["vase.obj"],
        "base": str(ROOT / "configs" / "quick.yaml"),
        "set": TINY,
        "evaluate": {"res": 48, "spp": 2, "clip": "none"},
    }
    grid.update(kw)
    path.write_text(yaml.safe_dump(grid, sort_keys=False))
    return path


def test_grid_is_the_product_of_its_axes(data):
    g = load_grid(
        write_grid(
            data / "g.yaml",
            photos={"a": "discs", "b": "rings"},
            envmaps=["studio"],
            presets={"vsd": None, "sds": str(ROOT / "configs" / "tiny_sds.yaml")},
            seeds=[0, 1, 2],
        )
    )
    assert len(g.runs) == 2 * 1 * 1 * 2 * 3
    ids = [r.run_id for r in g.runs]
    assert len(set(ids)) == len(ids)
    assert ids[0] == "a-vase-studio-vsd-s0" and ids[-1] == "b-vase-studio-sds-s2"
    assert g.runs[0].photos_dir == str((data / "discs").resolve())
    # base preset, then the run's preset, then the grid's overrides, then the seed
    sds = next(r for r in g.runs if r.preset == "sds" and r.seed == 2)
    cfg = run_config(sds)
    assert cfg.guidance.mode == "sds"  # from tiny_sds.yaml
    assert cfg.tiny.channels == [8, 16]  # from quick.yaml
    assert cfg.optim.steps == 3 and cfg.seed == 2  # the grid's set:, the run's seed
    assert cfg.render.threads == 1  # capped at the run's declared CPUs
    vsd = next(r for r in g.runs if r.preset == "vsd")
    assert run_config(vsd).guidance.mode == "vsd"


@pytest.mark.parametrize(
    "change, message",
    [
        ({"photos": ["nowhere"]}, "grid photos 'nowhere': folder not found"),
        ({"meshes": ["missing.obj"]}, "grid meshes 'missing': file not found"),
        ({"meshes": ["discs"]}, "grid meshes 'discs': file not found"),
        ({"envmaps": ["sky.hdr"]}, "grid envmaps 'sky': no .hdr/.exr file"),
        ({"seeds": [0, 0]}, "repeats a seed"),
        ({"seeds": "one"}, "'seeds' must be a list of integers"),
        ({"colour": 1}, "unknown grid key 'colour'"),
        ({"evaluate": {"rez": 3}}, "unknown grid key 'evaluate.rez'"),
        ({"resources": {"cpus": 0}}, "'resources.cpus' must be a positive integer"),
        ({"set": ["guidance.nope=1"]}, "grid preset 'default': unknown config key 'guidance.nope'"),
        ({"presets": {"x": "none.yaml"}}, "grid presets 'x': file not found"),
        ({"photos": {"a": "discs", "a b": "rings", "a_b": "rings"}}, "two entries are named"),
    ],
)
def test_bad_grids_are_one_line_errors(data, change, message):
    with pytest.raises(MitextureError, match=message.replace("(", r"\(").replace(".", r"\.")):
        load_grid(write_grid(data / "bad.yaml", **change))


def test_bad_preset_fails_before_any_run(data, tmp_path, capsys):
    bad = tmp_path / "bad_preset.yaml"
    bad.write_text("guidance:\n  mode: xsd\n")
    grid = write_grid(tmp_path / "g.yaml", root=str(data), presets={"bad": str(bad)})
    rc = main(["sweep", str(grid), "--executor", "local", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert rc == 2 and "grid preset 'bad'" in err and "guidance.mode" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()  # nothing written


def test_dry_run_shows_what_each_run_computes(data, tmp_path, capsys):
    """--dry-run prints, per run, the backend, eps_phi, rho, the guidance scales of eps_psi
    and eps_phi, the geometry condition and the texture, and writes nothing."""
    ablations = ROOT / "configs" / "ablations"
    presets = {
        "vsd": None,
        "sds": str(ROOT / "configs" / "tiny_sds.yaml"),
        **{n: str(ablations / f"{n}.yaml") for n in ("full", "cfg7_5", "sds_cfg100")},
        **{n: str(ablations / f"{n}.yaml") for n in ("frozen_camera_encoder", "keep_lora")},
        **{n: str(ablations / f"{n}.yaml") for n in ("depth_controlnet", "no_controlnet")},
        "phi_psi": str(ablations / "personalized_phi.yaml"),
    }
    grid = tmp_path / "g.yaml"
    grid.write_text(
        yaml.safe_dump(
            {
                "photos": [str(data / "discs")],
                "meshes": [str(data / "vase.obj")],
                "presets": presets,
                "seeds": [0, 1],
            }
        )
    )
    out = tmp_path / "s"
    capsys.readouterr()
    assert main(["sweep", str(grid), "--dry-run", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    header = lines[0].split()
    assert header == [
        "status", "run", "backend", "eps_phi", "rho", "cfg_psi", "cfg_phi", "condition", "texture"
    ]  # fmt: skip
    assert lines[-1].startswith(f"{2 * len(presets)} runs, {2 * len(presets)} to do")
    rows = {}
    for line in lines[1:-1]:
        cells = [c for c in line.split("  ") if c.strip()]
        assert len(cells) == len(header), line
        rows[cells[1].strip()] = [c.strip() for c in cells]
    assert len(rows) == 2 * len(presets)

    def row(preset):
        return rows[f"discs-vase-studio-{preset}-s1"][2:]

    normal = "normal ControlNet"
    assert row("vsd") == ["tiny", "copy (trained)", "train", "1", "1", "none", "bitmap"]
    assert row("sds") == ["tiny", "noise (SDS)", "-", "1", "-", "none", "bitmap"]
    assert row("full") == ["diffusers", "base", "train", "1", "1", normal, "hashgrid"]
    assert row("cfg7_5") == ["diffusers", "base", "train", "7.5", "1", normal, "hashgrid"]
    assert row("sds_cfg100") == ["diffusers", "noise (SDS)", "-", "100", "-", normal, "hashgrid"]
    assert row("frozen_camera_encoder")[1:3] == ["base", "frozen"]
    assert row("keep_lora")[1] == "base + LoRA"
    assert row("depth_controlnet")[5] == "depth ControlNet"
    assert row("no_controlnet")[5] == "none"
    assert row("phi_psi")[1] == "personalized"
    assert not out.exists()


@pytest.mark.skipif(
    not (ROOT.parent / "shared" / "data" / "photos").is_dir(),
    reason="real-data benchmark grids: paper.yaml and ablations.yaml name ../shared/data/photos",
)
@pytest.mark.parametrize("name, runs", [("paper", 100), ("ablations", 90)])
def test_the_committed_grids_dry_run(name, runs, tmp_path, capsys):
    out = tmp_path / "s"
    grid = ROOT / "configs" / "sweeps" / f"{name}.yaml"
    assert main(["sweep", str(grid), "--dry-run", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == runs + 2 and lines[-1].startswith(f"{runs} runs")
    backends = {line.split()[2] for line in lines[1:-1]}
    assert backends == ({"tiny"} if name == "paper" else {"diffusers"})
    assert not out.exists()


def test_cache_lock_trains_a_shared_prior_once(tmp_path, monkeypatch):
    """Two runs with the same photos at once: one trains, the other waits and loads it."""
    from mitexture.assets.photos import load_photos
    from mitexture.config import TinyConfig
    from mitexture.guidance import tiny

    photos = load_photos(write_photos(tmp_path / "p", size=(40, 48)))
    cfg = TinyConfig(size=16, channels=[8, 16], steps=2, batch=2, photo_res=32)
    calls = []
    real = tiny.train_tiny_prior

    def slow_train(*a, **k):
        calls.append(threading.get_ident())
        time.sleep(0.5)  # long enough for the other thread to reach the cache
        return real(*a, **k)

    monkeypatch.setattr(tiny, "train_tiny_prior", slow_train)
    results = []

    def go():
        results.append(tiny.personalize_tiny(photos, cfg, progress=False, cache=tmp_path / "cache"))

    threads = [threading.Thread(target=go) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1
    assert sorted(r.cached for r in results) == [False, True]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.e2e
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray not installed")
def test_ray_sweep_records_failures_and_resumes(data, tmp_path, monkeypatch):
    """2 x 1 runs as Ray tasks on a local cluster; one photo set is unreadable. The good run
    is scored, the bad one recorded with its error, and --resume skips the finished run."""
    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    grid = write_grid(tmp_path / "g.yaml", root=str(data), photos=["discs", "broken"])
    out = tmp_path / "sweep"
    args = ["sweep", str(grid), "--executor", "ray", "--workers", "2", "--out", str(out)]
    assert main([*args, "--quiet"]) == 1  # a run failed: the sweep says so, after all runs

    rows = {r["run_id"]: r for r in read_csv(out / "results.csv")}
    assert set(rows) == {"discs-vase-studio-default-s0", "broken-vase-studio-default-s0"}
    good, bad = rows["discs-vase-studio-default-s0"], rows["broken-vase-studio-default-s0"]
    assert good["status"] == "done" and good["error"] == ""
    for k in ("colour_ratio", "patch_ratio", "block_colour_ratio", "seconds"):
        assert float(good[k]) > 0, k
    assert (Path(good["out"]) / "metrics.json").is_file()
    assert bad["status"] == "failed" and "a.jpg" in bad["error"] and bad["colour_ratio"] == ""
    assert "Traceback" in (out / "logs" / "broken-vase-studio-default-s0.log").read_text()
    md = (out / "results.md").read_text()
    assert "| default | 2 | 1 |" in md  # the per-preset summary counts the failure
    assert (out / "contact_sheet.png").stat().st_size > 0

    # without --resume the folder is refused; with it, the finished run is skipped
    assert main([*args, "--quiet"]) == 2
    rec_good = out / "records" / "discs-vase-studio-default-s0.json"
    before = rec_good.read_text()
    stamp = rec_good.stat().st_mtime_ns
    assert main([*args, "--quiet", "--resume"]) == 1  # the broken run is retried, fails again
    assert rec_good.stat().st_mtime_ns == stamp and rec_good.read_text() == before
    rows = {r["run_id"]: r for r in read_csv(out / "results.csv")}
    assert rows["discs-vase-studio-default-s0"]["status"] == "done"
    assert rows["broken-vase-studio-default-s0"]["status"] == "failed"


def test_killed_run_resumes_from_its_checkpoint(data, tmp_path, monkeypatch):
    """A worker killed mid-run leaves a checkpoint; the next execution continues from it."""
    from mitexture.pipeline.trainer import Trainer
    from mitexture.sweep.run import execute_run, read_record

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    grid = load_grid(write_grid(tmp_path / "g.yaml", root=str(data), set=[*TINY, "optim.steps=4"]))
    spec = grid.runs[0].as_dict()
    orig = Trainer.run_step
    started, kill = [], [True]

    def dying(self, objective):
        started.append(self.step)
        if self.step == 3 and kill[0]:
            raise KeyboardInterrupt  # as a kill: nothing catches it
        return orig(self, objective)

    monkeypatch.setattr(Trainer, "run_step", dying)
    with pytest.raises(KeyboardInterrupt):
        execute_run(spec, str(tmp_path / "s"))
    assert read_record(tmp_path / "s", spec["run_id"]) is None  # no record: not finished
    started.clear()
    kill[0] = False
    rec = execute_run(spec, str(tmp_path / "s"))
    assert rec["status"] == "done" and rec["resumed"]
    assert started and min(started) == 2  # continued after the checkpoint at step 2
    metrics = json.loads((Path(rec["out"]) / "metrics.json").read_text())
    assert metrics["timings"]["steps"] == 4


def test_local_pool_matches_the_ray_record_format(data, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    grid = write_grid(tmp_path / "g.yaml", root=str(data), photos=["rings"])
    out = tmp_path / "s"
    assert main(["sweep", str(grid), "--executor", "local", "--out", str(out), "--quiet"]) == 0
    assert "1 of 1 runs done, 0 failed" in capsys.readouterr().out
    (row,) = read_csv(out / "results.csv")
    assert row["status"] == "done" and float(row["patch_ratio"]) > 0
    rec = json.loads((out / "records" / f"{row['run_id']}.json").read_text())
    assert rec["scores"]["colour_ratio"] == pytest.approx(float(row["colour_ratio"]), rel=1e-5)
    # the scores in the table are the evaluation's, written beside the result
    ev = json.loads((Path(row["out"]) / "evaluation.json").read_text())
    assert ev["appearance"]["colour_ratio"] == pytest.approx(float(row["colour_ratio"]), rel=1e-5)


def test_records_are_strict_json(tmp_path):
    """A NaN score (a ratio to a zero baseline) is written as null, not as bare NaN, which
    strict JSON readers reject."""
    import math

    from mitexture.files import write_json

    write_json(tmp_path / "r.json", {"a": math.nan, "b": [1.5, math.inf], "c": 2})
    text = (tmp_path / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.5, None], "c": 2}


def test_thread_cap_covers_the_prior_training(data, tmp_path, monkeypatch):
    """render.threads caps torch before the prior trains, not only once the renderer exists:
    runs of a sweep share the cores from their first step."""
    import drjit as dr
    import torch

    from mitexture.config import load_transfer_config
    from mitexture.guidance import tiny
    from mitexture.pipeline.transfer import run_transfer

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    before = torch.get_num_threads(), dr.thread_count()
    seen = []
    real = tiny.train_tiny_prior

    def spy(*a, **k):
        seen.append(torch.get_num_threads())
        return real(*a, **k)

    monkeypatch.setattr(tiny, "train_tiny_prior", spy)
    cfg = load_transfer_config(ROOT / "configs" / "quick.yaml", [*TINY, "render.threads=1"])
    try:
        run_transfer(data / "discs", data / "vase.obj", None, tmp_path / "out", cfg, progress=False)
    finally:
        torch.set_num_threads(before[0])
        dr.set_thread_count(before[1])
    assert seen == [1]


def test_contact_sheet_rows_labels_and_failed_runs(tmp_path):
    """One row per run: a label column (2 x size), the first photo masked over white and
    fitted with its aspect kept, the 4 views; a failed run's row is red, its missing tiles
    too."""
    import numpy as np
    from PIL import Image

    from mitexture.sweep.collect import VIEWS, write_contact_sheet

    size = 32
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.new("RGB", (64, 32), (0, 0, 255)).save(photos / "a.png")  # wide, blue
    run = tmp_path / "run"
    (run / "renders").mkdir(parents=True)
    (run / "inputs" / "masks").mkdir(parents=True)
    mask = np.zeros((32, 64), np.uint8)
    mask[:, 32:] = 255  # only the right half is the object
    Image.fromarray(mask).save(run / "inputs" / "masks" / "00.png")
    for i, v in enumerate(VIEWS):
        Image.new("RGB", (48, 48), (10 * i, 200, 0)).save(run / "renders" / f"{v}.png")
    records = [
        {
            "run_id": "good",
            "status": "done",
            "out": str(run),
            "photos_dir": str(photos),
            "scores": {"colour_ratio": 1.5, "patch_ratio": 1.2},
        },
        {"run_id": "bad", "status": "failed", "error": "boom", "out": str(tmp_path / "none")},
    ]
    path = write_contact_sheet(records, tmp_path / "sheet.png", size=size)
    sheet = np.asarray(Image.open(path).convert("RGB")).astype(int)
    assert sheet.shape == (2 * size, 7 * size, 3)
    label = sheet[:size, : 2 * size]
    assert (label.sum(-1) < 200).any() and (label == 255).mean() > 0.5  # black text on white
    x = 2 * size  # the photo: 32 x 16 in the middle of its square, white above and below
    assert (sheet[4, x + 4] == 255).all() and (sheet[size - 4, x + 24] == 255).all()
    assert (sheet[16, x + 4] == 255).all()  # masked out: white
    assert list(sheet[16, x + 24]) == [0, 0, 255]  # the object: blue
    for i in range(4):  # the views, resized to fill their squares
        assert np.abs(sheet[size // 2, x + (i + 1) * size + 16] - [10 * i, 200, 0]).max() <= 1
    red = [255, 225, 225]
    assert list(sheet[size + 2, 2 * size - 2]) == red  # the failed run's label cell
    assert (sheet[size + 16, x + 16] == red).all()  # and its missing tiles
    assert (sheet[size:, : 2 * size].sum(-1) < 300).any()  # its label is written
