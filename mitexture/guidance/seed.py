"""Seeded construction without global side effects.

Building a model with random initial weights draws from torch's global CPU generator.
:func:`seeded` gives that draw a fixed seed and puts the generator back as it was afterwards,
so constructing something (PGSD's camera encoder, the tiny prior, the random test models)
never changes what the caller's next ``torch.rand`` returns.
"""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def seeded(seed: int):
    """Within the block torch's CPU generator starts from ``seed``; afterwards its state is
    the caller's again. Only the CPU generator is seeded (unlike ``torch.manual_seed``, which
    also reseeds every CUDA device): initialise on the CPU, then move to the device."""
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.random.default_generator.manual_seed(int(seed))
        yield
