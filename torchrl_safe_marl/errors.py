"""The error of a config value that cannot be used, shared by every layer that reads one.

This module imports nothing of the package, so the algorithms (which read ``cfg.algo``,
``cfg.critic``, ``cfg.exploration``) and the training app (every other group) raise the
same :class:`ConfigError`, and an entry point reports either in one line.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


class ConfigError(ValueError):
    """A config value that cannot be used; the message names the key."""


@contextmanager
def config_section(section: str) -> Iterator[None]:
    """Re-raise what a constructor rejects in ``cfg.<section>`` as a :class:`ConfigError`.

    The checks of each value live with the class that takes it (``theta`` of the OU
    noise, ``solver`` of the safety layer); this names the config group they came from.
    """
    try:
        yield
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{section}: {error}") from error
