"""The import graph of ``src/modumorph``: every import goes down the layers of
``docs/architecture.md`` and no modules import each other in a circle.

Read with ``ast`` (nothing is imported), imports inside functions included: a lazy import that
runs upward is still an upward dependency, only deferred.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "modumorph"

# Lowest first; a module may import its own layer and any layer below it. The base modules
# (errors, fileio, typed_config: the typed-config helpers; allocator: the C allocator's
# settings, for the learner and the env workers) are below everything.
# Training and evaluation are siblings above ``runs`` (the files a run writes and its readers
# read): evaluation imports nothing from training.
LAYERS = (
    "base", "robots", "envs", "policies", "runs", "training", "evaluation", "study", "commands",
)  # fmt: skip
BASE = {"modumorph", "modumorph.errors", "modumorph.fileio", "modumorph.typed_config",
        "modumorph.allocator"}  # fmt: skip
# The entry point above the commands: ``python -m modumorph``.
ENTRY = {"modumorph.__main__"}

# Known exceptions, each with its reason. An exception that no longer occurs fails the test
# too, so that this list only shrinks.
KNOWN_UPWARD: set[tuple[str, str]] = set()
KNOWN_CYCLES: list[set[str]] = []


def _module(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The modumorph modules that ``path`` imports (``from pkg import submodule`` names the
    submodule)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            subs = {f"{target}.{a.name}" for a in node.names} & known
            out.update(subs or {target})
    return {m for m in out if m == "modumorph" or m.startswith("modumorph.")}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    return {name: _imports(path, name, known) - {name} for name, path in modules.items()}


def _layer(module: str) -> str:
    if module in BASE:
        return "base"
    return module.split(".")[1]


def _upward(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    bad = set()
    for source, targets in graph.items():
        if source in ENTRY:
            continue
        for target in targets:
            if target in ENTRY:
                bad.add((source, target))
                continue
            low, high = LAYERS.index(_layer(target)), LAYERS.index(_layer(source))
            if low > high:
                bad.add((source, target))
            elif _layer(source) == "evaluation" and _layer(target) == "training":
                bad.add((source, target))
    return bad


def _cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _without_packages(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph without the edges into package ``__init__`` modules, which only re-export
    their submodules (``from modumorph.policies import make_policy`` is an import of the
    submodule that defines it)."""
    packages = {m for m, p in _modules().items() if p.name == "__init__.py"}
    return {m: {t for t in ts if t not in packages} for m, ts in graph.items()}


def test_the_parser_finds_the_known_layers():
    graph = _graph()
    assert {_layer(m) for m in graph if m not in ENTRY} == set(LAYERS)
    # e.g. the train command imports the trainer; training never imports the commands
    assert "modumorph.training.trainer" in graph["modumorph.commands.train"]


def test_no_import_runs_upward():
    bad = _upward(_graph())
    assert sorted(bad - KNOWN_UPWARD) == [], "upward imports (docs/architecture.md)"
    assert sorted(KNOWN_UPWARD - bad) == [], "fixed: remove from KNOWN_UPWARD"


def test_no_modules_import_each_other_in_a_circle():
    cycles = _cycles(_without_packages(_graph()))
    unknown = [c for c in cycles if c not in KNOWN_CYCLES]
    assert unknown == [], "import circles"
    assert [c for c in KNOWN_CYCLES if c not in cycles] == [], "fixed: remove from KNOWN_CYCLES"


def test_the_checker_flags_an_import_from_evaluation_into_training():
    graph = {
        "modumorph.evaluation.x": {"modumorph.training.trainer", "modumorph.runs.train_config"},
        "modumorph.training.trainer": {"modumorph.runs.train_config"},
        "modumorph.runs.train_config": {"modumorph.envs.tasks"},
        "modumorph.envs.tasks": {"modumorph.training.trainer"},
    }
    assert _upward(graph) == {
        ("modumorph.evaluation.x", "modumorph.training.trainer"),
        ("modumorph.envs.tasks", "modumorph.training.trainer"),
    }


# -- private names --------------------------------------------------------------------------
ROOT = PACKAGE.parents[1]
CHECKED = ("src", "tests", "benchmarks")
# Private by name only: the public API of namedtuples, and os._exit.
CONVENTIONS = {"_exit", "_replace", "_asdict", "_make", "_fields"}
# Known exceptions (file, name), each with its reason; like KNOWN_UPWARD it only shrinks.
KNOWN_PRIVATE: set[tuple[str, str]] = {
    # the reference env step re-implements UnimalEnv.step line by line to compare with it
    ("tests/envs/_reference.py", "_info"),
}


def _defined_here(tree: ast.AST) -> set[str]:
    """The private attributes a file's own objects have: its classes' members and the
    attributes it assigns (a module-level ``_helper`` is no attribute of an object)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    out.add(item.name)
                elif isinstance(item, (ast.Assign, ast.AnnAssign)):
                    targets = item.targets if isinstance(item, ast.Assign) else [item.target]
                    out.update(t.id for t in targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            out.add(node.attr)
    return {n for n in out if n.startswith("_")}


def _foreign_private(source: str) -> set[str]:
    """Private names that ``source`` calls (or patches with ``setattr``) on another module's
    object: ``obj._name(...)`` where ``obj`` is not ``self``, ``cls`` or ``super()`` and the
    file defines no ``_name`` itself."""
    tree = ast.parse(source)
    here = _defined_here(tree)
    used = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if isinstance(func, ast.Attribute) and func.attr.startswith("_"):
            owner = func.value
            if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
                continue
            if isinstance(owner, ast.Call) and getattr(owner.func, "id", "") == "super":
                continue
            used.add(func.attr)
        elif isinstance(func, ast.Attribute) and func.attr == "setattr" and len(node.args) > 1:
            name = node.args[1]
            if isinstance(name, ast.Constant) and isinstance(name.value, str):
                used.add(name.value)
    return {
        n for n in used
        if n.startswith("_") and not n.startswith("__") and n not in here | CONVENTIONS
    }  # fmt: skip


def _private_calls() -> set[tuple[str, str]]:
    out = set()
    for folder in CHECKED:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for name in _foreign_private(path.read_text()):
                out.add((path.relative_to(ROOT).as_posix(), name))
    return out


def test_no_module_calls_another_modules_private_names():
    """What a benchmark or a test needs of a module is its public API: a private name is
    free to change with its module."""
    found = _private_calls()
    assert sorted(found - KNOWN_PRIVATE) == [], "private names called across modules"
    assert sorted(KNOWN_PRIVATE - found) == [], "fixed: remove from KNOWN_PRIVATE"


def test_the_private_name_checker_flags_calls_and_patches_from_outside():
    source = """
class Mine:
    def _own(self):
        return self._own()

def _collect():
    pass

def use(trainer, monkeypatch, t):
    trainer._collect()
    Trainer._gather(t)
    t._own()
    super()._load()
    os._exit(1)
    monkeypatch.setattr(Trainer, "_update", None)
    trainer.collect()
"""
    assert _foreign_private(source) == {"_collect", "_gather", "_update"}


def test_no_two_modules_share_a_name_unless_one_is_the_others_command():
    """A module's name says what it holds, so two modules of one name are one thing: the
    only repeats allowed are a command (``commands/evaluate.py``, the ``modumorph evaluate``
    command) and the library module of the same name that it runs."""
    by_name: dict[str, list[Path]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name not in ("__init__.py", "__main__.py"):
            by_name.setdefault(path.stem, []).append(path.relative_to(PACKAGE))
    repeats = {name: paths for name, paths in by_name.items() if len(paths) > 1}
    for name, paths in repeats.items():
        commands = [p for p in paths if p.parts[0] == "commands"]
        assert len(paths) == 2 and len(commands) == 1, f"{name}: {[str(p) for p in paths]}"
        command = (PACKAGE / commands[0]).read_text()
        (library,) = (p for p in paths if p not in commands)
        dotted = ".".join(["modumorph", *library.with_suffix("").parts])
        assert dotted in command, f"commands/{name}.py does not run {dotted}"
