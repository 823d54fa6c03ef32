"""Every ``modumorph`` command: argument parsing, the mapping from the command line to the
typed functions of the library, and what is printed.

This is the top layer: it imports evaluation, training, policies, envs and robots, and nothing
below imports it. :func:`main` is the ``modumorph`` entry point.
"""

from modumorph.commands.main import main

__all__ = ["main"]
