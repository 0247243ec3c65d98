"""Inference: the objectives (−ELBO, conditional −ELBO), the update rules (Adam, whitened Adam, iBLR), the hooks
(temperature, weight freeze, re-seeding, splitting, factor repair), the one loop, the starts, the recipes, and
`solve`."""

from pinvi.inference.loop import Budget, Result, run
from pinvi.inference.recipes import Recipe, auto_recipe
from pinvi.inference.solver import solve

__all__ = ["Budget", "Result", "run", "Recipe", "auto_recipe", "solve"]
