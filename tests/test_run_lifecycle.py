"""The run lifecycle every loop shares: divergence stops a run and keeps its last good
checkpoint, checkpoints load as data only, result files get ordinary modes, renders leave
the device through one helper."""

from __future__ import annotations

import ast
import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import fit_argv

from mitexture.cli import main

PACKAGE = Path(__file__).resolve().parents[1] / "mitexture"


def test_a_nan_texel_stops_fit_and_keeps_the_last_good_checkpoint(
    fit_sample, tmp_path, capsys, monkeypatch
):
    """Mitsuba drops most non-finite samples, so a NaN texel may never show in the loss:
    then it is caught before the next checkpoint; from views where it does reach the render
    (and the loss), the step it reaches stops the run. Either way exit 2, one line, no
    textures or metrics.json, and the checkpoint before it, finite, stays for the user."""
    import torch

    from mitexture.pipeline.run_folder import load_state
    from mitexture.pipeline.trainer import Trainer

    real = Trainer.run_step

    def poisoned(self, objective):
        if self.step == 11:
            with torch.no_grad():
                state = self.texture.state_dict()
                state[f"pyramid.{self.texture.n_levels - 1}"][0, 5, 5] = float("nan")
                self.texture.load_state_dict(state)
        return real(self, objective)

    monkeypatch.setattr(Trainer, "run_step", poisoned)
    out = tmp_path / "nan"
    code = main(fit_argv(fit_sample, out, "--steps", "16", "--set", "optim.checkpoint_every=8"))
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "diverged" in err
    assert "non-finite" in err or "loss is nan" in err, err
    assert not (out / "metrics.json").exists() and not (out / "textures").exists()
    state = load_state(out / "checkpoints" / "state.pt")
    assert state["step"] == 8
    assert all(bool(np.isfinite(v.numpy()).all()) for v in state["texture"].values())


class _Objective:
    """A quadratic pulling the texture to 0.25, whose loss turns NaN at ``bad``."""

    phases = ("loss", "backward")

    def __init__(self, texture, bad: int):
        self.texture, self.bad = texture, bad

    def compute(self, step, timings):
        with timings.phase("loss"):
            loss = (self.texture.maps()["albedo"] - 0.25).square().mean()
            if step == self.bad:
                loss = loss * float("nan")
        with timings.phase("backward"):
            loss.backward()
        return {"loss": float(loss.detach())}


def test_a_non_finite_loss_stops_the_trainer_before_adam_steps():
    import torch

    from mitexture.config import OptimBase
    from mitexture.errors import MitextureError
    from mitexture.pipeline.trainer import Trainer
    from mitexture.texture.bitmap import BitmapTexture

    tex = BitmapTexture(8, 2)
    trainer = Trainer(tex, OptimBase(steps=10, ema=0.0), phases=_Objective.phases, name="t")
    obj = _Objective(tex, bad=3)
    for _ in range(3):
        trainer.run_step(obj)
    before = [p.detach().clone() for p in tex.parameters()]
    with pytest.raises(MitextureError, match=r"t diverged at step 3 \(loss is nan\)"):
        trainer.run(obj, progress=False)
    assert trainer.step == 3  # the bad step was not taken
    for a, b in zip(before, tex.parameters(), strict=True):
        assert torch.equal(a, b)
    assert [c["step"] for c in trainer.curve] == [0, 1, 2]


def test_checkpoints_load_as_data_only(result_copy, tmp_path, capsys):
    """A state.pt that would run code when unpickled is refused, and the code does not run
    (``torch.load(weights_only=False)`` ran it)."""
    import torch

    out = result_copy
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    state = torch.load(out / "checkpoints" / "state.pt", weights_only=True)
    state["extra"] = Payload()
    torch.save(state, out / "checkpoints" / "state.pt")
    capsys.readouterr()
    assert main(["export", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "checkpoint" in err and "unreadable" in err
    assert not marker.exists()


def test_every_result_file_has_an_ordinary_mode(fit_sample, tmp_path):
    """Renders, textures, exports, the envmap copy, checkpoints: 0666 less the umask (files
    from mkstemp alone are 0600, unreadable to the rest of a team)."""
    old = os.umask(0o022)
    try:
        out = tmp_path / "r"
        assert main(fit_argv(fit_sample, out, "--steps", "2")) == 0
    finally:
        os.umask(old)
    modes = {p.relative_to(out).as_posix(): p.stat().st_mode & 0o777 for p in out.rglob("*")}
    files = {k: m for k, m in modes.items() if (out / k).is_file()}
    assert {"renders/left_front.png", "envmap.exr", "textures/albedo.png"} <= set(files)
    wrong = {k: oct(m) for k, m in files.items() if m != 0o644}
    assert not wrong, wrong


def test_a_run_killed_before_its_first_checkpoint_leaves_nothing(fit_sample, tmp_path, kill_at):
    out = tmp_path / "early"
    kill_at(1)
    assert (
        main(fit_argv(fit_sample, out, "--steps", "5", "--set", "optim.checkpoint_every=3")) == 130
    )
    assert not out.exists()


def test_resume_keeps_the_runs_own_configuration(fit_sample, tmp_path, kill_at):
    """--resume continues with the configuration the run started with."""
    out = tmp_path / "r"
    kill_at(4)
    argv = fit_argv(fit_sample, out, "--steps", "6", "--set", "optim.checkpoint_every=2")
    assert main([*argv, "--set", "render.max_depth=3"]) == 130
    kill_at(None)
    assert main(fit_argv(fit_sample, out, "--resume")) == 0
    from mitexture.pipeline.result import load_result

    res = load_result(out)
    assert res.command == "fit" and res.config.render.max_depth == 3
    assert res.config.optim.steps == 6
    assert json.loads((out / "metrics.json").read_text())["timings"]["steps"] == 6


def _numpy_calls(path: Path) -> list[int]:
    tree = ast.parse(path.read_text())
    return [
        node.lineno
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "numpy"
        and not node.args
    ]


def test_tensors_leave_their_device_through_one_helper():
    """``tensor.numpy()`` fails for CUDA tensors (and tensors that need grad): every
    conversion in the package goes through ``mitexture.tensors.to_numpy``."""
    offenders = {
        str(p.relative_to(PACKAGE)): lines
        for p in sorted(PACKAGE.rglob("*.py"))
        if p.name != "tensors.py" and (lines := _numpy_calls(p))
    }
    assert not offenders, offenders


def test_to_numpy_detaches_and_keeps_values():
    import torch

    from mitexture.tensors import to_numpy

    x = torch.linspace(0, 1, 6, requires_grad=True).reshape(2, 3)
    y = to_numpy(x * 2)
    assert y.dtype == np.float32 and y.shape == (2, 3)
    np.testing.assert_allclose(y, np.linspace(0, 2, 6).reshape(2, 3), rtol=1e-6)
    assert to_numpy(torch.ones(2, dtype=torch.bfloat16)).dtype == np.float32


def test_a_checkpoint_with_a_measured_detail_skip_reads_back(fit_sample, tmp_path):
    """texture.detail_skip auto: the pyramid the views' footprint chose (levels left out)
    is the checkpoint's, so an unfinished run's maps read back from it (preview, relight,
    export of a run in flight) equal what the finished run writes."""
    import json

    from mitexture.pipeline.result import load_result

    out = tmp_path / "skip"
    # 512 texels seen by 32 px views: many texels per pixel, so auto leaves levels out
    argv = fit_argv(fit_sample, out, "--steps", "6")
    argv[argv.index("--texture-res") + 1] = "512"
    assert main(argv) == 0
    skip = json.loads((out / "metrics.json").read_text())["detail_skip"]
    assert skip >= 1
    from mitexture.texture.dilate import chart_mask

    res = load_result(out)
    written, from_state = res.maps(), res.maps_from_checkpoint()
    inside = chart_mask(res.mesh, 512)  # the written maps are dilated into the uv gutter
    assert inside.mean() > 0.2
    for k, v in written.items():
        np.testing.assert_allclose(from_state[k][inside], v[inside], atol=2e-3)
