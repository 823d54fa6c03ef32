"""``python -m modumorph`` is the ``modumorph`` command (torchrun launches it this way)."""

import sys

from modumorph.commands import main

sys.exit(main())
