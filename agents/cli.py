"""The ``drp`` entry point of installs made before the command moved to :mod:`agents.apps.cli`
(their console script imports ``agents.cli:main``; pyproject.toml now names
``agents.apps.cli:main``, and a reinstall, ``make``, writes the new one)."""

from agents.apps.cli import main

__all__ = ["main"]
