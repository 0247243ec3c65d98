"""pinvi: distributions of robot configurations as mixture models fitted by variational inference.

The target is an unnormalised density p̃(x) = Π_m p_m(T_m(x)), a product of experts on transformations
of the configuration x; it is approximated by a mixture q(x) = Σ_k π_k q_k(x) minimising E_q[log q − log p̃].
"""

__version__ = "0.1.0"
