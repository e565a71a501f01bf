"""The package's folders are layers: a module imports only its own layer and those below.

Layers, bottom to top (``docs/design.md``, ``ARCHITECTURE.md``):

- 0: ``envs``, and the root modules that import nothing of the package: ``__init__``,
  ``errors`` (``ConfigError``, raised by every layer that reads a config value) and
  ``data_files`` (the data-only files that checkpoints and the learned constraint
  model are written as);
- 1: ``modules``, ``objectives``;
- 2: ``safety``;
- 3: ``algorithms``;
- 4: ``training``, and the root module ``schema``: the training config's schema reads the
  registries of every layer up to ``algorithms`` (``algorithms:ALGORITHMS``) and
  ``training`` imports it to validate a config, so it sits with ``training``; the names of
  the training app's own options are declared in it, so that it reads nothing of
  ``training`` (no cycle between the two);
- 5: the entry points ``train``, ``evaluate``, ``report``, and ``config_dir`` (where the
  app's ``conf/`` lives; only the entry points and the benchmarks take it).

An import is ``import x``, ``from x import y`` (``y`` a submodule where it is one),
a relative import, and a string that names a module of the package, alone
(``importlib.import_module("torchrl_safe_marl.envs")``) or as a registry
``"module:NAME"`` (the schema's ``known("torchrl_safe_marl.modules:CRITIC_KINDS")``),
wherever it appears in the module (a function's body, ``if TYPE_CHECKING:``).
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "torchrl_safe_marl"
PACKAGE_DIR = ROOT / PACKAGE

LAYERS = {
    "__init__": 0,
    "errors": 0,
    "data_files": 0,
    "envs": 0,
    "modules": 1,
    "objectives": 1,
    "safety": 2,
    "algorithms": 3,
    "training": 4,
    "schema": 4,
    "train": 5,
    "evaluate": 5,
    "report": 5,
    "config_dir": 5,
}

# (file, imported module) arrows that run up and are being removed, each with a comment
# saying where it goes, e.g. ("torchrl_safe_marl/safety/constraint_model.py",
# "torchrl_safe_marl.training.checkpoint") until the data-only files moved to
# ``data_files``; any arrow up not listed fails.
KNOWN_UP_ARROWS: set[tuple[str, str]] = set()

MODULE_STRING = re.compile(rf"{PACKAGE}(\.\w+)*(:\w+)?")


def _module_files() -> dict[str, Path]:
    """Every module of the package by its dotted name (a package by its ``__init__``'s)."""
    modules = {}
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


MODULES = _module_files()


def _known_module(name: str) -> str | None:
    """The deepest module of the package that ``name`` (a module, or an attribute of one)
    names, or ``None`` for a name outside the package."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imported_names(module: str, source: str, is_package: bool = False) -> Iterator[str]:
    """The dotted names that ``module`` (of code ``source``) imports: statements, relative
    ones resolved against ``module``'s package, and module strings."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                yield submodule if submodule in MODULES else base
        elif (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and MODULE_STRING.fullmatch(node.value)
        ):
            yield node.value.split(":")[0]


def imports() -> set[tuple[str, str]]:
    """Every (importing module, imported module) pair inside the package."""
    pairs = set()
    for module, path in MODULES.items():
        source = path.read_text()
        for name in imported_names(module, source, is_package=path.name == "__init__.py"):
            target = _known_module(name)
            if target is not None and target != module:
                pairs.add((module, target))
    return pairs


def unit(module: str) -> str:
    """The folder (``envs``, ``training``, ...) or root module (``schema``) of ``module``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _file(module: str) -> str:
    return MODULES[module].relative_to(ROOT).as_posix()


def test_every_folder_and_root_module_has_a_layer() -> None:
    unplaced = {unit(module) for module in MODULES} - set(LAYERS)
    assert not unplaced, f"add to LAYERS (and to this module's docstring): {sorted(unplaced)}"


def test_no_module_imports_a_higher_layer() -> None:
    up_arrows = {
        (_file(source), target)
        for source, target in imports()
        if LAYERS[unit(target)] > LAYERS[unit(source)]
    }
    new = sorted(up_arrows - KNOWN_UP_ARROWS)
    assert not new, "imports of a higher layer:\n" + "\n".join(
        f"{file} imports {target}" for file, target in new
    )


def test_the_known_up_arrows_are_still_there() -> None:
    """An arrow that has been removed leaves the list, so it cannot come back unnoticed."""
    files = {(_file(source), target) for source, target in imports()}
    assert files >= KNOWN_UP_ARROWS, (
        f"removed, drop from KNOWN_UP_ARROWS: {KNOWN_UP_ARROWS - files}"
    )


def test_the_folders_import_each_other_without_a_cycle() -> None:
    """The graph of folders and root modules (an arrow where a module of one imports a
    module of the other) is acyclic, the known up-arrows left out."""
    graph: dict[str, set[str]] = {name: set() for name in LAYERS}
    for source, target in imports():
        if (_file(source), target) not in KNOWN_UP_ARROWS and unit(source) != unit(target):
            graph.setdefault(unit(source), set()).add(unit(target))
    cycle = _find_cycle(graph)
    assert cycle is None, "folders importing each other: " + " -> ".join(cycle or [])


def test_an_import_is_a_statement_a_relative_import_or_a_module_string() -> None:
    source = """
import torchrl_safe_marl.envs.world
from torchrl_safe_marl import schema
from torchrl_safe_marl.training.builders import build_env
from . import layer
from ..training import config
from ..modules.actors import make_actor

def later():
    return importlib.import_module("torchrl_safe_marl.algorithms")

kind = known("torchrl_safe_marl.modules:CRITIC_KINDS")
text = "torchrl_safe_marl.envs is mentioned in a sentence"
"""
    names = set(imported_names("torchrl_safe_marl.safety.pretrain", source))
    assert names == {
        "torchrl_safe_marl.envs.world",
        "torchrl_safe_marl.schema",
        "torchrl_safe_marl.training.builders",
        "torchrl_safe_marl.safety.layer",
        "torchrl_safe_marl.training.config",
        "torchrl_safe_marl.modules.actors",
        "torchrl_safe_marl.algorithms",
        "torchrl_safe_marl.modules",
    }


def test_a_cycle_is_found_and_named() -> None:
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` as the nodes along it (the first repeated at the end), or ``None``."""
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> list[str] | None:
        if node in path:
            return path[path.index(node) :] + [node]
        if node in done:
            return None
        for successor in sorted(graph.get(node, ())):
            cycle = visit(successor, [*path, node])
            if cycle is not None:
                return cycle
        done.add(node)
        return None

    for start in sorted(graph):
        cycle = visit(start, [])
        if cycle is not None:
            return cycle
    return None
