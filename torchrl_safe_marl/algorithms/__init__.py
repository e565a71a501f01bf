"""Algorithms as components: each builds its policies, loss and optimisers (see ``common``)."""

from torchrl_safe_marl.algorithms.common import Algorithm
from torchrl_safe_marl.algorithms.maddpg import MADDPG
from torchrl_safe_marl.algorithms.maddpg_lagrangian import MADDPGLagrangian
from torchrl_safe_marl.algorithms.reinforce import Reinforce

# ``algo.name`` of the config: the algorithm class
ALGORITHMS: dict[str, type[Algorithm]] = {
    "maddpg": MADDPG,
    "iddpg": MADDPG,
    "maddpg_lagrangian": MADDPGLagrangian,
    "reinforce": Reinforce,
}

__all__ = ["ALGORITHMS", "MADDPG", "Algorithm", "MADDPGLagrangian", "Reinforce"]
