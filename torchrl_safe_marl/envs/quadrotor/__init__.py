"""A swarm of PyFlyt QuadX quadcopters (PyBullet physics) for the safety layer.

The PettingZoo env :class:`QuadXSwarmEnv` and its TorchRL form
:func:`quadx_swarm_env` need the optional extra ``pyflyt``
(``pip install 'torchrl_safe_marl[pyflyt]'``); they are imported on first use, so
that importing this package does not need PyFlyt.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "QuadXSwarmEnv": "torchrl_safe_marl.envs.quadrotor.swarm",
    "InfoToGroupKeys": "torchrl_safe_marl.envs.quadrotor.torchrl",
    "quadx_swarm_env": "torchrl_safe_marl.envs.quadrotor.torchrl",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_LAZY[name]), name)
