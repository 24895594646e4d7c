"""The one optimisation core that every texture loop drives (``fit``, ``transfer``).

A loop supplies an *objective*: what one step computes (render, loss, backward) and what it
logs. The :class:`Trainer` owns everything else: the parameters' Adam optimiser and its
schedule (short warm-up, cosine decay, per-group base rates), the moving average of the
parameters that becomes the result, the divergence check, the progress bar, the per-phase
timing breakdown, the curve, and when a checkpoint is due. A new loop is a new objective:

    class MyObjective:
        phases = ("render", "backward")       # where its time goes
        watch = ("loss",)                     # record values that must stay finite
        def compute(self, step, timings) -> dict: ...   # forward + backward, returns a record
        def after_step(self, step, timings, record): ... # optional: e.g. train a critic
        def postfix(self, record) -> dict: ...           # optional: progress-bar fields
        def curve_entry(self, record) -> dict: ...       # optional: what the curve keeps

Everything a step draws must be a function of (seed, step), so that a resumed run continues
exactly as an uninterrupted one would; the Trainer's state (``state_dict``) holds the rest.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator, Sequence

from ..errors import MitextureError


def lr_at(step: int, steps: int, lr: float, lr_final: float, warmup: int = 20) -> float:
    """Short linear warm-up, then cosine decay from ``lr`` to ``lr_final``."""
    if step < warmup:  # (warmup 0: straight into the decay)
        return lr * (step + 1) / warmup
    t = (step - warmup) / max(1, steps - warmup)
    return lr_final + 0.5 * (lr - lr_final) * (1 + math.cos(math.pi * min(t, 1.0)))


def make_optimizer(texture, optim, hashgrid=None):
    """Adam over ``texture``'s parameters (``optim``: an OptimBase section; ``hashgrid``: the
    hash-grid section, for the field's own rates), as the texture makes it
    (:meth:`~mitexture.texture.protocol.Texture.make_optimizer`): every parameter group
    carries a ``base_lr`` that the schedule scales."""
    return texture.make_optimizer(optim, hashgrid)


def make_ema(texture, decay: float):
    """The moving average of ``texture``'s parameters, as the texture makes it
    (:meth:`~mitexture.texture.protocol.Texture.make_average`: :class:`ParamEMA` for a
    torch module)."""
    return texture.make_average(decay)


def load_final_texture(texture, state: dict):
    """Load a Trainer checkpoint (:meth:`Trainer.state_dict`) into a fresh ``texture`` as
    the result it stands for: the averaged parameters where the run kept an average.
    Returns ``texture``."""
    texture.load_state_dict(state["texture"])
    if state.get("ema"):
        average = texture.make_average(0.0)  # the decay is the checkpoint's
        average.load_state_dict(state["ema"])
        average.copy_to(texture)
    return texture


def average_decay(decay: float, steps: int) -> float:
    """The decay of a moving average's ``steps``-th update: ``decay``, ramped up as
    (1+t)/(10+t) so the early, far-off iterates fade out quickly (:class:`ParamEMA` and
    the Dr.Jit texture's ``DrJitEMA`` alike)."""
    return min(decay, (1 + steps) / (10 + steps))


class ParamEMA:
    """Exponential moving average of a module's parameters (Polyak averaging).

    Monte Carlo gradients keep the texels jittering around their optimum even at a small
    learning rate; the average over the last ~1/(1-decay) steps removes most of that jitter.
    The decay ramps up as (1+t)/(10+t) so the early, far-off iterates fade out quickly.
    """

    def __init__(self, module, decay: float):
        self.decay = float(decay)
        self.steps = 0
        self.shadow = [p.detach().clone() for p in module.parameters()]

    def reset(self, module) -> None:
        """Start the average again from ``module``'s current parameters."""
        self.steps = 0
        self.shadow = [p.detach().clone() for p in module.parameters()]

    def update(self, module) -> None:
        import torch

        self.steps += 1
        d = average_decay(self.decay, self.steps)
        with torch.no_grad():
            for s, p in zip(self.shadow, module.parameters(), strict=True):
                s.lerp_(p.detach(), 1.0 - d)

    def copy_to(self, module) -> None:
        import torch

        with torch.no_grad():
            for s, p in zip(self.shadow, module.parameters(), strict=True):
                p.copy_(s)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "steps": self.steps, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        self.decay, self.steps = float(state["decay"]), int(state["steps"])
        self.shadow = [t.clone() for t in state["shadow"]]


class PhaseTimings:
    """Seconds per phase of a step, summed over the run's steps."""

    def __init__(self, phases: Sequence[str], seconds: dict | None = None, steps: int = 0):
        self.seconds = dict.fromkeys(phases, 0.0)
        self.seconds.update(seconds or {})
        self.steps = int(steps)

    def add(self, phase: str, dt: float) -> None:
        self.seconds[phase] = self.seconds.get(phase, 0.0) + dt

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the block as ``name``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def as_dict(self) -> dict:
        """``steps``, ``<phase>_s``, ``ms_per_step`` and each phase's ``share`` of the total."""
        n = max(self.steps, 1)
        total = sum(self.seconds.values())
        return {
            "steps": self.steps,
            **{f"{k}_s": v for k, v in self.seconds.items()},
            "ms_per_step": 1000 * total / n,
            "share": {k: (v / total if total else 0.0) for k, v in self.seconds.items()},
        }

    def state_dict(self) -> dict:
        return {"seconds": dict(self.seconds), "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.seconds.update(state.get("seconds", {}))
        self.steps = int(state.get("steps", 0))


class _StopFlag:
    """Truthy once a stop was asked for (SIGINT or SIGTERM)."""

    def __init__(self):
        self.signal = None

    def __bool__(self) -> bool:
        return self.signal is not None


@contextlib.contextmanager
def _stop_requests():
    """While the block runs, Ctrl-C and SIGTERM ask the loop to stop at the end of the step
    (which it then checkpoints) instead of tearing the step apart; a second one stops at
    once. Outside the main thread (where signals cannot be caught) nothing changes."""
    import signal
    import threading

    flag = _StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def ask(signum, frame):
        if flag.signal is not None:
            raise KeyboardInterrupt
        flag.signal = signum

    old = {s: signal.signal(s, ask) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _finite(value) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return True  # not a number: nothing to check


class Trainer:
    """Adam on ``texture`` under ``optim`` (an OptimBase section), stepping an objective.

    ``texture`` is a :class:`~mitexture.texture.protocol.Texture`: the Trainer asks it for
    its optimiser and average and never looks at what it is made of."""

    def __init__(
        self,
        texture,
        optim,
        *,
        hashgrid=None,
        phases: Sequence[str] = (),
        name: str = "optimisation",
    ):
        self.texture = texture
        self.cfg = optim
        self.name = name
        self.optimizer = make_optimizer(texture, optim, hashgrid)
        self.ema = make_ema(texture, optim.ema) if optim.ema > 0 else None
        self.timings = PhaseTimings(tuple(phases) + ("optimizer",))
        self.step = 0
        self.curve: list[dict] = []

    # -- state ------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything that makes a resumed run continue exactly (tensors and plain data)."""
        return {
            "step": self.step,
            "texture": self.texture.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "timings": self.timings.state_dict(),
            "curve": list(self.curve),
        }

    def load_state_dict(self, state: dict) -> None:
        self.texture.load_state_dict(state["texture"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.ema is not None and state.get("ema"):
            self.ema.load_state_dict(state["ema"])
        self.timings.load_state_dict(state.get("timings") or {})
        self.curve = list(state.get("curve") or [])
        self.step = int(state["step"])

    def parameters_finite(self) -> bool:
        """Whether every texture parameter is finite (checked before a checkpoint is kept)."""
        return self.texture.parameters_finite()

    # -- the loop ---------------------------------------------------------------------------
    def checkpoint_due(self) -> bool:
        """After a step: whether the cadence (or the last step) asks for a checkpoint."""
        return self.step % self.cfg.checkpoint_every == 0 or self.step == self.cfg.steps

    def run_step(self, objective) -> dict:
        """One step: the schedule, the objective's forward and backward, the divergence
        check, Adam, the moving average, the objective's after-step; returns the record."""
        oc, step = self.cfg, self.step
        # every group follows the same warm-up and cosine decay, relative to its own rate
        scale = lr_at(step, oc.steps, 1.0, oc.lr_final / oc.lr, oc.warmup)
        for g in self.optimizer.param_groups:
            g["lr"] = g.get("base_lr", oc.lr) * scale
        self.optimizer.zero_grad(set_to_none=True)
        record = objective.compute(step, self.timings)
        bad = [k for k in getattr(objective, "watch", ("loss",)) if not _finite(record.get(k))]
        if bad:
            what = ", ".join(f"{k} is {record.get(k)}" for k in bad)
            raise MitextureError(f"{self.name} diverged at step {step} ({what})")
        with self.timings.phase("optimizer"):
            self.optimizer.step()
            if self.ema is not None:
                self.ema.update(self.texture)
        after = getattr(objective, "after_step", None)
        if after is not None:
            after(step, self.timings, record)
        self.timings.steps += 1
        self.step += 1
        entry = getattr(objective, "curve_entry", None)
        self.curve.append(entry(record) if entry else {"step": step, "loss": record.get("loss")})
        return record

    def run(
        self,
        objective,
        *,
        on_checkpoint: Callable[[], None] | None = None,
        progress: bool = True,
        desc: str = "optimise",
    ) -> None:
        """Step ``objective`` from the current step to ``optim.steps`` with a progress bar,
        calling ``on_checkpoint`` when one is due. A checkpoint is never taken of
        non-finite parameters, nor do they become a result: the run stops instead, keeping
        the last good checkpoint. Ctrl-C or SIGTERM stop the run after the step in flight,
        checkpointed (then KeyboardInterrupt)."""
        from tqdm import tqdm

        bar = tqdm(
            total=self.cfg.steps,
            initial=self.step,
            disable=not progress,
            desc=desc,
            unit="step",
            dynamic_ncols=True,
        )
        postfix = getattr(objective, "postfix", None)
        try:
            with _stop_requests() as stop:
                self._loop(objective, on_checkpoint, bar, postfix, stop)
        finally:
            bar.close()

    def _loop(self, objective, on_checkpoint, bar, postfix, stop) -> None:
        while self.step < self.cfg.steps:
            if stop:  # Ctrl-C or SIGTERM during the last step: keep it, then stop
                if on_checkpoint is not None and self.parameters_finite():
                    on_checkpoint()
                raise KeyboardInterrupt
            record = self.run_step(objective)
            bar.update(1)
            if postfix is not None:
                bar.set_postfix(postfix(record), refresh=False)
            if self.checkpoint_due():
                # a NaN texel no view saw leaves the loss finite: caught here, before it
                # reaches a checkpoint or the result
                if not self.parameters_finite():
                    raise MitextureError(
                        f"{self.name} diverged: the texture holds non-finite values after "
                        f"step {self.step - 1}"
                    )
                if on_checkpoint is not None:
                    on_checkpoint()

    def final_texture(self):
        """The texture that becomes the result (the averaged parameters with optim.ema)."""
        if self.ema is not None:
            self.ema.copy_to(self.texture)
        return self.texture
