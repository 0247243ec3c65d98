"""Distributions on the chart: mixtures q(x) = Σ_k π_k q_k(x) of Gaussian and banana-shaped components, and the
conditional mixture of experts q(x | y); their files (`io`).

See `pinvi.distributions.base` for the family protocol and the parameterisation (`params`).
"""

from .banana import BananaMixture
from .base import Mixture
from .conditional import ConditionalGaussianMixture
from .gaussian import GaussianMixture
from .io import FAMILIES, load, model_from_state, model_state

__all__ = ["Mixture", "GaussianMixture", "BananaMixture", "ConditionalGaussianMixture", "FAMILIES", "load",
           "model_state", "model_from_state"]
