"""Vector-env throughput beside the physics-only limit; see ``modumorph.commands.bench.env``.

PYTHONPATH=src python benchmarks/bench_env.py [--robots DIR] [--task ft] [--num-envs 32]
    [--workers 2] [--seconds 20] [--json]
"""

import sys

from modumorph.commands.bench.env import main
from modumorph.errors import ModumorphError

if __name__ == "__main__":
    try:
        sys.exit(main())
    except ModumorphError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
