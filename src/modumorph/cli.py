"""Kept so that ``modumorph`` scripts written by an install older than :mod:`modumorph.commands`
keep working until the package is reinstalled; the commands live in :mod:`modumorph.commands`."""

from modumorph.commands import main  # noqa: F401
