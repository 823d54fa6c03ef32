"""Controller speed benchmark; see ``modumorph.commands.bench.model``.

Usage: ``PYTHONPATH=src python benchmarks/bench_model.py [--json] [--quick]``.
"""

import sys

from modumorph.commands.bench.model import main

if __name__ == "__main__":
    sys.exit(main())
