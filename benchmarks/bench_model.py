"""Controller speed benchmark; see ``modumorph.bench.model``.

Usage: ``PYTHONPATH=src python benchmarks/bench_model.py [--json] [--quick]``.
"""

import sys

from modumorph.bench.model import main

if __name__ == "__main__":
    sys.exit(main())
