"""Mixture variational distributions q(x) = Σ_k π_k q_k(x): Gaussian and banana-shaped components.

See `pinvi.mixtures.base` for the parameterisation (`params`) and the file format (`save` / `load`).
"""

from .base import Mixture
from .banana import BananaMixture
from .gaussian import GaussianMixture

FAMILIES = {"gaussian": GaussianMixture, "banana": BananaMixture}


def load(path):
    """Read a mixture file of any family (see `Mixture.save`; conditional mixtures of experts too)."""
    import numpy as np
    with np.load(path, allow_pickle=False) as z:
        family = str(z["family"]) if "family" in z.files else None
    if family == "conditional_gaussian":
        from .conditional import ConditionalGaussianMixture
        return ConditionalGaussianMixture.load(path)
    return Mixture.load(path)


__all__ = ["Mixture", "GaussianMixture", "BananaMixture", "FAMILIES", "load"]
