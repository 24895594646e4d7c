"""Grids of experiments: ``mitexture sweep GRID.yaml`` runs every combination of photo sets,
meshes, envmaps, presets and seeds as its own transfer (Ray tasks or a local process pool),
evaluates each, and collects ``results.csv``, ``results.md`` and a contact sheet."""

from .grid import Grid, RunSpec, load_grid

__all__ = ["Grid", "RunSpec", "load_grid"]
