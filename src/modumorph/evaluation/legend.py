"""How methods, and the variants of a method a study compares, are named, coloured and ordered
in every table and figure.

A method has its own entry here. A variant of a method (a study's arm such as MetaMorph*
widened to ModuMorph's parameter count) is not a method: whoever draws it (the study, from its
plan) names it in a :class:`Legend` with the method it varies and its label. It then sorts
right after that method and takes the lighter shade of that method's colour, so no table or
figure needs to know which variants a study has. Importing this module loads no plotting code.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

METHOD_ORDER = ("metamorph", "metamorph-star", "fa", "hn", "modumorph", "mlp")
"""The paper's order (Table 1's columns, then the single-robot baseline)."""

METHOD_LABELS = {
    "metamorph": "MetaMorph",
    "metamorph-star": "MetaMorph*",
    "fa": "FA",
    "hn": "HN",
    "modumorph": "ModuMorph (FA+HN)",
    "mlp": "MLP",
}
# One colour per method across every figure (tab10 picks, ModuMorph in red as in the paper).
METHOD_COLORS = {
    "metamorph": "#1f77b4",
    "metamorph-star": "#ff7f0e",
    "fa": "#2ca02c",
    "hn": "#9467bd",
    "modumorph": "#d62728",
    "mlp": "#7f7f7f",
}
FALLBACK_COLORS = ("#8c564b", "#e377c2", "#bcbd22", "#17becf")
# tab10's colours and their lighter partners in tab20: the colour of a method's variant.
LIGHTER = {
    "#1f77b4": "#aec7e8", "#ff7f0e": "#ffbb78", "#2ca02c": "#98df8a", "#d62728": "#ff9896",
    "#9467bd": "#c5b0d5", "#8c564b": "#c49c94", "#e377c2": "#f7b6d2", "#7f7f7f": "#c7c7c7",
    "#bcbd22": "#dbdb8d", "#17becf": "#9edae5",
}  # fmt: skip


@dataclass(frozen=True)
class Legend:
    """Names to draw: methods, plus ``variants`` (name -> the method it varies). ``labels``
    override any name's label (a variant without one is shown by its name)."""

    variants: Mapping[str, str] = field(default_factory=dict)
    labels: Mapping[str, str] = field(default_factory=dict)

    def method(self, name: str) -> str:
        """The method ``name`` is, or varies."""
        return self.variants.get(name, name)

    def label(self, name: str) -> str:
        if name in self.labels:
            return self.labels[name]
        return name if name in self.variants else METHOD_LABELS.get(name, name)

    def color(self, name: str, index: int = 0) -> str:
        """The method's colour (a variant: its lighter shade); an unknown method takes a
        fallback colour by ``index``."""
        method = self.method(name)
        base = METHOD_COLORS.get(method, FALLBACK_COLORS[index % len(FALLBACK_COLORS)])
        return LIGHTER.get(base, base) if method != name else base

    def ordered(self, names: Iterable[str], order: tuple[str, ...] = METHOD_ORDER) -> list[str]:
        """``names`` in ``order`` of their methods, each variant right after its method
        (variants of one method by name); names of unknown methods last, by method."""

        def key(name: str) -> tuple[int, str, bool, str]:
            method = self.method(name)
            position = order.index(method) if method in order else len(order)
            return position, method if position == len(order) else "", method != name, name

        return sorted(set(names), key=key)
