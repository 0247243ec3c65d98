"""pinvi: distributions of robot configurations as mixture models fitted by variational inference.

The target is an unnormalised density p̃(x) = Π_m p_m(T_m(x)), a product of experts on transformations
of the configuration x; it is approximated by a mixture q(x) = Σ_k π_k q_k(x) minimising E_q[log q − log p̃].

    import pinvi
    result = pinvi.solve(pinvi.make_problem("talos34"), seed=0)
    pinvi.show("pinvi-out/talos34/model.npz")          # the samples on the robot, in the browser

`solve`, `make_problem`, `load`, `solve_ik` and `show` are imported on first use (so that `import pinvi` stays
light).
"""

__version__ = "0.2.0"
__all__ = ["solve", "make_problem", "load", "solve_ik", "show", "__version__"]


def __getattr__(name):
    if name == "solve":
        from pinvi.inference.solver import solve
        return solve
    if name == "make_problem":
        from pinvi.problems import make_problem
        return make_problem
    if name == "load":
        from pinvi.distributions import load
        return load
    if name == "solve_ik":
        from pinvi.ik import solve_ik
        return solve_ik
    if name == "show":
        from pinvi.viewer import show
        return show
    raise AttributeError(f"module 'pinvi' has no attribute {name!r}")
