import os

# one BLAS thread, as the `pinvi` command uses (pinvi.cli): the fits are many small batched products, which BLAS
# threads only slow down on a small shared machine (set before NumPy is first imported)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from pinvi.robot import load_robot  # noqa: E402


def central_jacobian(f, x, eps=1e-6):
    """Central finite-difference Jacobian of f: R^D → R^d at x (d may be () for scalars): (d, D)."""
    x = np.asarray(x, dtype=float)
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e.flat[k] = eps
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


def assert_close_rel(analytic, numeric, rtol=1e-5, atol=1e-8, what=""):
    """max |a − n| ≤ rtol · max(|n|) + atol: catches a wrong sign or a missing term."""
    analytic, numeric = np.asarray(analytic), np.asarray(numeric)
    assert analytic.shape == numeric.shape, (analytic.shape, numeric.shape)
    err = np.max(np.abs(analytic - numeric))
    scale = np.max(np.abs(numeric))
    assert err <= rtol * scale + atol, f"{what}: max error {err:.3e} vs scale {scale:.3e}"


_ROBOTS = {}


def robot(name):
    if name not in _ROBOTS:
        _ROBOTS[name] = load_robot(name)
    return _ROBOTS[name]


@pytest.fixture(scope="session")
def talos():
    return robot("talos")


@pytest.fixture(scope="session")
def panda():
    return robot("panda")
