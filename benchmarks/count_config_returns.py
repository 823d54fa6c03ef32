"""How often resolving a training run's configuration goes back up to the command layer.

Usage (from the repository root)::

    python benchmarks/count_config_returns.py [--base COMMIT] [--list] [--json] [--record]

What is counted. ``modumorph train`` is run in this process through ``modumorph.commands.main``
(the real CLI entry, real files in a temporary folder), with ``sys.setprofile`` on, from the
call of ``modumorph.commands.train.run_train`` to the call of
``modumorph.training.trainer.train`` (which is replaced by a stub that stops the command: the
measurement ends where training would start) or, for a dry run, to the return of
``run_train``. A Python-level *return* event counts when all three hold:

1. the returning frame's module is in a layer below the commands that the configuration
   passes through (``docs/architecture.md``): base (``modumorph.errors``, ``fileio`` and the
   typed-config module), ``robots``, ``envs``, ``policies`` or ``runs``;
2. its caller's frame is a module of ``modumorph.commands``;
3. the call received ``args`` (the ``argparse.Namespace`` that ``run_train`` is given) or a
   value derived from it: one of its arguments (``self`` included) is tainted, or a list,
   tuple, set or dict holding a tainted item. Tainted are ``args``, its ``str``/``list``
   attribute values, the return value of every call (any layer) that received a tainted
   argument, and the ``self`` of such a call to ``__init__`` or ``__post_init__``. ``None``,
   booleans and numbers are never tainted (they are shared objects).

C functions (builtins) make no Python frame and are not counted. Returns from ``training``
(the distributed group, the layout check) are counted apart as ``training_returns``: they
are where training starts, not the configuration. ``returns`` is the number of
counted events; ``sites`` the number of distinct (calling line, called function) pairs among
them, which a loop over robots does not multiply.

The scenarios (each a fresh ``modumorph train``):

* ``fresh``: a new run of the ``smoke`` preset on a generated 2-robot suite, with a
  ``--config`` file, the flags ``--task --method --steps --seed`` and two dotted overrides;
* ``resume``: ``--resume`` of that run with the override ``workers=0``;
* ``dry_run``: the ``fresh`` command line with ``--dry-run`` instead of ``--out``.

``--base COMMIT`` measures the same scenarios with that commit's library (its ``src/`` is
exported with ``git archive`` into a temporary folder and put first on ``PYTHONPATH`` of a
subprocess running this script), and the ratio is this checkout's ``fresh`` returns over the
base's. The counts do not depend on the machine: the same code gives the same figures.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The layers below the commands that a run's configuration goes through (docs/architecture.md).
LOWER = ("base", "robots", "envs", "policies", "runs")
PACKAGES = ("robots", "envs", "policies", "runs", "training", "evaluation", "study", "commands")
SCENARIOS = ("fresh", "resume", "dry_run")


class _Stop(Exception):
    """Raised by the stub of ``train``: the configuration is resolved, training would start."""


def layer(module: str | None) -> str | None:
    """The layer of a ``modumorph`` module (None outside the package)."""
    if not module or not (module == "modumorph" or module.startswith("modumorph.")):
        return None
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in PACKAGES else "base"


def _untaintable(value) -> bool:
    return value is None or isinstance(value, bool | int | float | complex)


class ReturnCounter:
    """The ``sys.setprofile`` function: see the module docstring for what it counts."""

    def __init__(self):
        self.active = False
        self.done = False
        self.keep: list = []  # strong references, so that a tainted id is never reused
        self.tainted: set[int] = set()
        self.calls: dict[int, bool] = {}  # id(frame) -> the call received a tainted value
        self.counted: list[tuple[str, str]] = []  # (caller file:line, callee qualname)
        self.from_training: list[tuple[str, str]] = []  # the same, from training's frames
        self.run_frame = None

    def taint(self, value) -> None:
        if not _untaintable(value) and id(value) not in self.tainted:
            self.tainted.add(id(value))
            self.keep.append(value)

    def is_tainted(self, value) -> bool:
        if _untaintable(value):
            return False
        if id(value) in self.tainted:
            return True
        if isinstance(value, dict):
            value = list(value.values())
        if isinstance(value, list | tuple | set | frozenset):
            return any(id(v) in self.tainted for v in value if not _untaintable(v))
        return False

    def _arguments(self, frame) -> list:
        code = frame.f_code
        count = code.co_argcount + code.co_kwonlyargcount
        count += bool(code.co_flags & 0x04) + bool(code.co_flags & 0x08)  # *args, **kwargs
        return [frame.f_locals.get(name) for name in code.co_varnames[:count]]

    def __call__(self, frame, event, arg) -> None:
        if self.done or event not in ("call", "return"):
            return
        module = frame.f_globals.get("__name__")
        code = frame.f_code
        if event == "call":
            if not self.active:
                if module == "modumorph.commands.train" and code.co_name == "run_train":
                    self.active = True
                    self.run_frame = frame
                    args = frame.f_locals[code.co_varnames[0]]
                    self.taint(args)
                    for value in vars(args).values():
                        if isinstance(value, str | list):
                            self.taint(value)
                return
            if code is _stub_train.__code__:  # training would start here
                self.done = True
                return
            self.calls[id(frame)] = any(self.is_tainted(v) for v in self._arguments(frame))
            return
        if not self.active:
            return
        if frame is self.run_frame:
            self.done = True
            return
        tainted = self.calls.pop(id(frame), False)
        if not tainted:
            return
        self.taint(arg)
        if code.co_name in ("__init__", "__post_init__") and "self" in frame.f_locals:
            self.taint(frame.f_locals["self"])
        caller = frame.f_back
        if caller is None or layer(caller.f_globals.get("__name__")) != "commands":
            return
        where = f"{caller.f_code.co_filename.rsplit('/src/', 1)[-1]}:{caller.f_lineno}"
        if layer(module) in LOWER:
            self.counted.append((where, f"{module}.{code.co_qualname}"))
        elif layer(module) == "training":
            self.from_training.append((where, f"{module}.{code.co_qualname}"))


def _stub_train(*args, **kwargs):
    raise _Stop


def _run(argv: list[str], counter: ReturnCounter) -> str:
    """Run ``modumorph ARGV`` under ``counter``; returns what it printed."""
    import modumorph.training.trainer as trainer
    from modumorph.commands.main import main

    real = trainer.train
    trainer.train = _stub_train
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            sys.setprofile(counter)
            try:
                rc = main(argv)
            except _Stop:
                rc = None
            finally:
                sys.setprofile(None)
    finally:
        trainer.train = real
    if rc not in (None, 0):
        raise SystemExit(f"count_config_returns: modumorph {' '.join(argv)} exited {rc}")
    return out.getvalue()


def measure(tmp: Path) -> dict:
    """The three scenarios' counts (see the module docstring)."""
    from modumorph.robots.generate import generate_suite

    suite = tmp / "suite" / "train"
    generate_suite(suite, count=2, seed=3)
    config = tmp / "run.yaml"
    config.write_text("eval_episodes: 1\nppo:\n  rollout_steps: 32\n", encoding="utf-8")
    common = ["train", "--preset", "smoke", "--config", str(config), "--robots", str(suite),
              "--task", "ft", "--method", "modumorph", "--steps", "128", "--seed", "3",
              "ppo.epochs=1", "workers=0"]  # fmt: skip
    argvs = {
        "fresh": [*common, "--out", str(tmp / "run"), "--no-progress"],
        "resume": ["train", "--resume", str(tmp / "run"), "--no-progress", "workers=0"],
        "dry_run": [*common, "--dry-run"],
    }
    out = {}
    for name in SCENARIOS:
        counter = ReturnCounter()
        _run(argvs[name], counter)
        out[name] = {"returns": len(counter.counted), "sites": len(set(counter.counted)),
                     "training_returns": len(counter.from_training),
                     "counted": counter.counted}  # fmt: skip
    return out


def _base_counts(commit: str) -> dict:
    """:func:`measure` with ``commit``'s library, in a subprocess."""
    with tempfile.TemporaryDirectory(prefix="config-returns-base-") as tmp:
        tree = Path(tmp)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "src"],
                                 check=True, capture_output=True).stdout  # fmt: skip
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        env = {**os.environ, "PYTHONPATH": str(tree / "src")}
        proc = subprocess.run([sys.executable, __file__, "--json", "--list"], env=env,
                              capture_output=True, text=True)  # fmt: skip
        if proc.returncode:
            raise SystemExit(f"count_config_returns: the base run failed:\n{proc.stderr}")
        return json.loads(proc.stdout.strip().splitlines()[-1])["counts"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", help="also measure this commit's library (e.g. main~3)")
    p.add_argument("--list", action="store_true", help="print every counted return")
    p.add_argument("--json", action="store_true", help="print the counts as one JSON line")
    p.add_argument("--record", action="store_true", help="append the record to "
                   "benchmarks/results/config_returns.jsonl (needs --base)")  # fmt: skip
    args = p.parse_args(argv)
    if args.record and not args.base:
        p.error("--record needs --base (the ratio is against it)")
    import modumorph

    with tempfile.TemporaryDirectory(prefix="config-returns-") as tmp:
        counts = measure(Path(tmp))
    if not args.list:
        for entry in counts.values():
            entry.pop("counted")
    if args.json and not args.base:
        print(json.dumps({"library": modumorph.__file__, "counts": counts}))
        return 0
    sides = {"this checkout": counts}
    if args.base:
        sides = {f"base {args.base}": _base_counts(args.base), **sides}
    for side, side_counts in sides.items():
        print(f"{side}:")
        for name, entry in side_counts.items():
            print(f"  {name}: {entry['returns']} returns to the commands, "
                  f"{entry['sites']} call sites (and {entry['training_returns']} returns "
                  "from training)")  # fmt: skip
            for where, callee in entry.get("counted", []) if args.list else []:
                print(f"    {where} <- {callee}")
    if args.base:
        base = next(iter(sides.values()))
        ratio = counts["fresh"]["returns"] / max(1, base["fresh"]["returns"])
        print(f"fresh run: {ratio:.2f} of the base's returns")
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from _common import make_record, write_record

        keys = ("returns", "sites", "training_returns")
        numbers = {side: {name: {k: e[k] for k in keys}
                          for name, e in c.items()} for side, c in sides.items()}  # fmt: skip
        rec = make_record("config_returns", numbers, baseline=f"the library of {args.base}",
                          ratio=ratio, precision=None)  # fmt: skip
        if args.record:
            print(f"recorded in {write_record(rec)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
