"""The fields of a config dataclass and their checks, and :class:`AlgoConfig`.

An algorithm's config dataclass sits beside its class (``MADDPGConfig`` beside
:class:`~torchrl_safe_marl.algorithms.maddpg.MADDPG`, which names it as its
``config_class``) and extends :class:`AlgoConfig`, what every ``conf/algo/*.yaml`` sets.
A field's check runs after Hydra composed the config
(:func:`torchrl_safe_marl.schema.problems`): a name that must be in one of the code's
registries (:func:`known`) and a number's range (:func:`positive`, :func:`within`,
:func:`at_least`), each message naming the key. A field names its registry as
``"module:NAME"``, read when the check runs: the registry stays the only list of the
allowed names. :mod:`torchrl_safe_marl.schema` declares the other groups' schemas with
the same fields.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import import_module
from typing import Any

from omegaconf import MISSING, DictConfig

# ``algo.name``: the algorithm classes (their ``on_policy`` says which learn from their own batch)
ALGORITHMS = "torchrl_safe_marl.algorithms:ALGORITHMS"


def registry(path: str) -> Mapping[str, Any] | tuple[str, ...]:
    """The registry ``"module:NAME"`` (a mapping from the names, or a tuple of them)."""
    module, name = path.split(":")
    return getattr(import_module(module), name)


def known(path: str, parameters: tuple[str, ...] | None = None) -> Any:
    """A name from the registry ``path`` (``"module:NAME"``).

    With ``parameters``, the registry maps each name to a class and every other key of
    the group must be a keyword of that class but those the builder passes itself
    (``parameters``): a key meant for another kind (``critic.k`` with
    ``critic=centralized``) fails here rather than in a constructor.
    """

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        names = registry(path)
        if not isinstance(value, str) or value not in names:
            listed = sorted(names) if isinstance(names, Mapping) else list(names)
            return f"{key}={value!r} is unknown; known: {listed}"
        if parameters is None:
            return None
        takes = set(inspect.signature(names[value]).parameters) - set(parameters)
        name = key.rpartition(".")[2]
        unknown = sorted(set(node) - {name} - takes)
        if unknown:
            section = key.rpartition(".")[0]
            return (
                f"{', '.join(f'{section}.{other}' for other in unknown)}: not a parameter of "
                f"{section}={value}, which takes {', '.join(sorted(takes))}"
            )
        return None

    return field(default=MISSING, metadata={"check": check, "registry": path})


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def positive(integer: bool = False) -> Any:
    """A number above 0 (with ``integer``, a whole one)."""
    kind = "integer" if integer else "number"

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        if not _is_number(value) or value <= 0 or (integer and not isinstance(value, int)):
            return f"{key} must be a positive {kind}, got {value!r}"
        return None

    return field(default=MISSING, metadata={"check": check})


def within(low: float, high: float, *, low_open: bool = False) -> Any:
    """A number in ``[low, high]``, or ``(low, high]`` with ``low_open``."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}]"

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        above = _is_number(value) and (low < value if low_open else low <= value)
        if not (above and value <= high):
            return f"{key}={value} must be in {interval}"
        return None

    return field(default=MISSING, metadata={"check": check})


def at_least(low: float) -> Any:
    """A number of at least ``low``."""

    def check(key: str, value: Any, node: DictConfig) -> str | None:
        if not (_is_number(value) and value >= low):
            return f"{key}={value} must be at least {low:g}"
        return None

    return field(default=MISSING, metadata={"check": check})


@dataclass
class AlgoConfig:
    """What every ``conf/algo/*.yaml`` sets; an algorithm's own config extends it."""

    name: str = known(ALGORITHMS)
    gamma: float = within(0, 1, low_open=True)
    lr_actor: float = positive()
    lr_critic: float = positive()
    max_grad_norm: float | None = MISSING
    share_params: bool = MISSING
    num_cells: list[int] = MISSING
