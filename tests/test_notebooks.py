"""The notebooks in ``notebooks/``: committed without outputs, and executed top to bottom in
quick mode (``MITEXTURE_QUICK=1``) with nbclient, as a user's Jupyter would run them.

The notebooks check their own results with plain ``assert`` cells (a relit image changes when
the envmap turns; the per-preset table has one row per preset); these tests add what only
the executed document shows: no cell failed, images were drawn, the tables match the data.
Last, ``mitexture.pipeline.preview`` (the quickstart's relighting) on a hand-made result.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path

import numpy as np
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")
pytest.importorskip("ipywidgets")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
ALL = sorted(NOTEBOOKS.glob("*.ipynb"))
VIEWS = ("left_front", "right_front", "left_back", "right_back")


def execute(name: str, tmp_path: Path, **env: str):
    """Run ``notebooks/<name>`` in a fresh python3 kernel with notebooks/ as its folder, in
    quick mode, with temp files and the model cache under ``tmp_path``; returns the executed
    notebook (nbclient raises CellExecutionError, with the cell and its traceback, on the
    first failing cell)."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    kernel_env = {
        **os.environ,
        "MITEXTURE_QUICK": "1",
        # tempfile.mkdtemp in the notebook lands here, so pytest cleans it up
        "TMPDIR": str(tmp_path),
        # a fresh cache: the prior is trained for real, not found from an earlier run
        "MITEXTURE_CACHE": str(tmp_path / "cache"),
        "HF_HUB_OFFLINE": "1",
        "MPLBACKEND": "agg",
        **env,
    }
    client = nbclient.NotebookClient(
        nb,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOKS)}},
    )
    # NotebookClient passes extra keyword arguments to the kernel manager's start_kernel
    client.execute(env=kernel_env, cwd=str(NOTEBOOKS))
    return nb


def stream_text(cell) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.output_type == "stream")


def image_outputs(cell) -> int:
    return sum(
        1
        for o in cell.get("outputs", [])
        if o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {})
    )


def cell_containing(nb, text: str):
    hits = [c for c in nb.cells if c.cell_type == "code" and text in c.source]
    assert len(hits) == 1, f"expected one code cell containing {text!r}, found {len(hits)}"
    return hits[0]


# --------------------------------------------------------------------------- committed state
def test_notebooks_exist():
    assert {p.name for p in ALL} >= {"quickstart.ipynb", "experiments.ipynb"}


@pytest.mark.parametrize("path", ALL, ids=lambda p: p.name)
def test_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        assert cell.get("outputs") == [], f"{path.name} cell {i} has outputs"
        assert cell.get("execution_count") is None, f"{path.name} cell {i} has an execution count"
    # no personal paths or widget state carried along
    assert "widgets" not in nb.metadata


# --------------------------------------------------------------------------- quickstart
def check_quickstart(nb, tmp_path: Path) -> None:
    transfer = cell_containing(nb, "run_transfer(")
    assert re.search(r"result in .* after \d+ s", stream_text(transfer))
    for marker in ('names = ("albedo"', "VIEWS = (", "rows = [[preview.render"):
        assert image_outputs(cell_containing(nb, marker)) >= 1, f"no image from {marker!r}"
    check = cell_containing(nb, "assert change > 3 * noise")
    m = re.search(r"mean change ([\d.]+) / 255 \(another seed: ([\d.]+)\)", stream_text(check))
    assert m, stream_text(check)
    assert float(m.group(1)) > 3 * float(m.group(2))
    assert image_outputs(check) == 1
    # the interactive cell drew its first picture and displayed the widgets
    widget = cell_containing(nb, "def redraw(")
    assert any(
        "application/vnd.jupyter.widget-view+json" in o.get("data", {}) for o in widget.outputs
    )
    out_dir = Path(
        re.search(r"everything this notebook wrote is in (.+)", stream_text(nb.cells[-1]))[1]
    )
    assert out_dir.is_relative_to(tmp_path)  # quick mode writes to a temp folder
    result = out_dir / "result"
    assert (result / "metrics.json").is_file()
    assert all((result / "renders" / f"{v}.png").is_file() for v in VIEWS)


@pytest.mark.e2e
def test_quickstart(tmp_path):
    check_quickstart(execute("quickstart.ipynb", tmp_path), tmp_path)


# --------------------------------------------------------------------------- experiments
def write_handmade_sweep(folder: Path) -> Path:
    """A sweep folder in the layout ``mitexture sweep`` writes (results.csv, results.md,
    contact_sheet.png, runs/<run_id>/renders/*.png): two presets, three finished runs and
    one failed run, relighting columns, an empty optional CLIP column."""
    from PIL import Image

    metrics = ["colour_ratio", "patch_ratio", "colour_swd", "patch_swd"]
    metrics += ["block_colour_ratio", "block_patch_ratio", "clip_similarity"]
    relit = ["studio_small_03_1k.colour_ratio", "studio_small_03_1k.patch_ratio"]
    head = ["run_id", "photos", "mesh", "envmap", "preset", "seed", "status", "error"]
    head += ["seconds", "out", *metrics, *relit]
    runs = [
        ("quick-teapot-s0", "configs/quick.yaml", 0, "done", ""),
        ("quick-teapot-s1", "configs/quick.yaml", 1, "done", ""),
        ("sds-teapot-s0", "configs/tiny_sds.yaml", 0, "done", ""),
        ("sds-teapot-s1", "configs/tiny_sds.yaml", 1, "failed", "MitextureError: diverged"),
    ]
    rng = np.random.default_rng(0)
    rows = []
    for run_id, preset, seed, status, error in runs:
        out = folder / "runs" / run_id
        row = dict.fromkeys(head, "")
        row.update(run_id=run_id, photos="teapot", mesh="teapot", envmap="studio", seed=seed)
        row.update(preset=preset, status=status, error=error, out=str(out))
        if status == "done":
            for view in VIEWS:
                img = rng.integers(0, 255, (24, 24, 3), dtype=np.uint8)
                (out / "renders").mkdir(parents=True, exist_ok=True)
                Image.fromarray(img).save(out / "renders" / f"{view}.png")
            row.update({k: f"{rng.uniform(0.3, 1.2):.4f}" for k in metrics[:-1] + relit})
            row["seconds"] = f"{rng.uniform(20, 60):.1f}"
        rows.append(row)
    with open(folder / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=head)
        writer.writeheader()
        writer.writerows(rows)
    (folder / "results.md").write_text(
        "| run_id |\n|---|\n" + "".join(f"| {r[0]} |\n" for r in runs)
    )
    Image.new("RGB", (8, 8), "white").save(folder / "contact_sheet.png")
    return folder


def sweep_folder(nb) -> Path:
    text = stream_text(cell_containing(nb, "SWEEP = "))
    return Path(re.search(r"sweep folder: (.+)", text)[1].strip())


def check_experiments(nb) -> None:
    sweep = sweep_folder(nb)
    with open(sweep / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    presets = {r["preset"] for r in rows}
    table = stream_text(cell_containing(nb, "per-preset means over finished runs"))
    lines = [line for line in table.splitlines() if line.startswith("|")]
    assert len(lines) - 2 == len(presets), table  # header and separator, then one per preset
    for marker in ("ax.bar(", "ax.scatter(", "def run_folder("):
        assert image_outputs(cell_containing(nb, marker)) == 1, f"no plot from {marker!r}"
    failed = [r for r in rows if r["status"] == "failed"]
    listing = stream_text(cell_containing(nb, "{len(failed)} failed runs"))
    assert f"{len(failed)} failed runs" in listing
    for r in failed:
        assert r["run_id"] in listing


@pytest.mark.e2e
def test_experiments_on_handmade_sweep(tmp_path):
    """The analysis against a sweep folder given by $MITEXTURE_SWEEP (no runs made)."""
    sweep = write_handmade_sweep(tmp_path / "sweep")
    nb = execute("experiments.ipynb", tmp_path, MITEXTURE_SWEEP=str(sweep))
    check_experiments(nb)
    listing = stream_text(cell_containing(nb, "{len(failed)} failed runs"))
    assert "MitextureError: diverged" in listing
    relit = stream_text(cell_containing(nb, "if RELIGHT:"))
    assert "studio_small_03_1k.patch_ratio" in relit


@pytest.mark.e2e
def test_experiments_runs_the_quick_sweep(tmp_path, monkeypatch):
    """Quick mode as committed: the notebook runs configs/sweeps/quick.yaml itself."""
    monkeypatch.delenv("MITEXTURE_SWEEP", raising=False)
    nb = execute("experiments.ipynb", tmp_path)
    check_experiments(nb)
    assert str(tmp_path) in str(sweep_folder(nb))  # the notebook's temp folder, not a stale one


# --------------------------------------------------------------------------- preview module
def small_result(folder: Path) -> Path:
    """A result folder with what ``load_result`` reads: the run's config, the mesh state,
    linear EXR maps and the run's envmap (a sphere, half red half blue, lit by a one-sided
    light)."""
    from conftest import uv_sphere

    from mitexture.assets.envmap import save_envmap_exr
    from mitexture.assets.images import save_exr
    from mitexture.config import FitConfig, save_config
    from mitexture.pipeline import run_folder as F

    save_config(FitConfig(), folder / F.CONFIG)
    F.save_mesh(folder / F.CKPT / F.MESH, uv_sphere(12, 24))
    albedo = np.full((16, 16, 3), 0.7, np.float32)
    albedo[:, :8] = (0.8, 0.1, 0.1)
    save_exr(folder / "textures" / "albedo.exr", albedo)
    save_exr(folder / "textures" / "roughness.exr", np.full((16, 16, 1), 0.6, np.float32))
    save_exr(folder / "textures" / "metallic.exr", np.zeros((16, 16, 1), np.float32))
    env = np.full((16, 32, 3), 0.05, np.float32)
    env[:, 12:20] = 4.0  # a bright band facing +Z: turning it moves the lit side
    save_envmap_exr(folder / "envmap.exr", env)
    return folder


def test_preview_renders_and_turns_the_light(tmp_path):
    from mitexture.assets.envmap import envmap_mean_luminance
    from mitexture.errors import MitextureError
    from mitexture.pipeline.preview import ResultPreview, envmap_choices, render_result

    result = small_result(tmp_path / "result")
    a = render_result(result, res=32, spp=8, view="left_front")
    assert a.shape == (32, 32, 3) and a.dtype == np.uint8
    assert (a < 250).any() and (a == 255).any()  # the object over a white background
    b = render_result(result, rotation_deg=180, res=32, spp=8, view="left_front")
    c = render_result(result, res=32, spp=8, view="left_front")
    assert np.abs(a.astype(int) - c).max() == 0  # same settings, same seed: same image
    assert np.abs(a.astype(float) - b).mean() > 5  # the bright band went behind the sphere
    side = render_result(result, res=32, spp=8, view=90.0)  # an azimuth instead of a name
    assert np.abs(side.astype(float) - a).mean() > 1

    choices = envmap_choices(result, [tmp_path / "no_such_folder"])
    assert list(choices) == ["the run's own", "studio (built-in)", "sky (demo)"]
    assert abs(envmap_mean_luminance(choices["sky (demo)"]) - 1.0) < 1e-3
    preview = ResultPreview(result)
    imgs = [preview.render(env, res=24, spp=4) for env in choices.values()]
    assert all(i.shape == (24, 24, 3) for i in imgs)
    with pytest.raises(MitextureError, match="unknown view"):
        preview.render(view="top")
