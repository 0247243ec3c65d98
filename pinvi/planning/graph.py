"""The component-overlap graph of a mixture: components are nodes, an edge joins two components whose normalised
overlap ã_kl = a_kl / √(a_kk a_ll) is at least a threshold (`pinvi.planning.overlap`); its connected components
are the mixture's candidate connected regions of the target (two components that share mass are very likely
connected, by the zero-avoiding property of KL(q ‖ p̃) that VI minimises).

    g = overlap_graph(model, threshold=1e-2)       # OverlapGraph: edges, labels, n_components
    g.labels                                       # graph component of every mixture component
"""

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pinvi.planning.overlap import log_overlaps, normalised_log_overlaps

__all__ = ["OverlapGraph", "overlap_graph"]


@dataclass
class OverlapGraph:
    """log_overlap: log a_kl (K, K); log_normalised: log ã_kl; threshold; edges (E, 2) with k < l; labels (K,) the
    graph component of each mixture component; n_components; weights (K,) the mixture weights; mass (C,) the weight
    of each graph component."""

    log_overlap: np.ndarray
    log_normalised: np.ndarray
    threshold: float
    edges: np.ndarray
    labels: np.ndarray
    n_components: int
    weights: np.ndarray

    @property
    def mass(self):
        return np.bincount(self.labels, weights=self.weights, minlength=self.n_components)

    def summary(self):
        return {"components": int(len(self.labels)), "edges": int(len(self.edges)),
                "graph_components": int(self.n_components), "threshold": float(self.threshold),
                "largest_mass": float(self.mass.max())}


def overlap_graph(model, threshold=1e-2, method="auto", n=2000, seed=0, min_weight=0.0):
    """The graph of the pairs with normalised overlap ã_kl ≥ threshold (0 < threshold ≤ 1).

    method, n, seed: how a_kl is computed (`pinvi.planning.overlap.log_overlaps`); min_weight: components with a
    smaller mixture weight get no edges (their own graph component each).
    """
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold must be in (0, 1], got {threshold!r}")
    log_a = log_overlaps(model, method=method, n=n, seed=seed)
    log_n = normalised_log_overlaps(log_a)
    K = len(log_n)
    keep = np.asarray(model.weights) >= min_weight
    A = (log_n >= np.log(threshold)) & keep[:, None] & keep[None, :]
    np.fill_diagonal(A, False)
    k, l = np.nonzero(np.triu(A, 1))
    edges = np.stack([k, l], axis=1)
    m = coo_matrix((np.ones(len(k)), (k, l)), shape=(K, K))
    n_comp, labels = connected_components(m, directed=False)
    return OverlapGraph(log_a, log_n, float(threshold), edges, labels, int(n_comp), np.asarray(model.weights, float))
