"""A legend names, colours and orders methods and the variants of a method a caller declares."""

from modumorph.evaluation.legend import LIGHTER, METHOD_COLORS, Legend
from modumorph.evaluation.variants import TABLE_METHOD_ORDER


def test_methods_keep_the_papers_order_labels_and_colours():
    legend = Legend()
    assert legend.ordered(["modumorph", "fa", "metamorph", "zeta", "alpha"]) == [
        "metamorph", "fa", "modumorph", "alpha", "zeta",
    ]  # fmt: skip
    assert legend.label("metamorph-star") == "MetaMorph*"
    assert legend.label("unknown-method") == "unknown-method"
    assert legend.color("modumorph") == "#d62728"
    # unknown methods take distinct fallback colours by their index
    assert legend.color("alpha", 0) != legend.color("zeta", 1)


def test_a_variant_sorts_after_its_method_in_any_order_with_its_methods_lighter_colour():
    legend = Legend({"star-wide": "metamorph-star", "star-deep": "metamorph-star"},
                    {"star-wide": "MetaMorph* wide"})  # fmt: skip
    names = ["modumorph", "star-wide", "metamorph", "star-deep", "metamorph-star", "hn"]
    assert legend.ordered(names) == [
        "metamorph", "metamorph-star", "star-deep", "star-wide", "hn", "modumorph",
    ]  # fmt: skip
    assert legend.ordered(names, TABLE_METHOD_ORDER) == [
        "modumorph", "metamorph-star", "star-deep", "star-wide", "metamorph", "hn",
    ]  # fmt: skip
    assert legend.method("star-wide") == "metamorph-star"
    assert legend.label("star-wide") == "MetaMorph* wide"
    assert legend.label("star-deep") == "star-deep"  # no label: its name, not its method's
    assert legend.color("star-wide") == LIGHTER[METHOD_COLORS["metamorph-star"]]
    assert legend.color("star-wide") != legend.color("metamorph-star")


def test_labels_override_methods_too():
    legend = Legend(labels={"modumorph": "FA+HN (ModuMorph)"})
    assert legend.label("modumorph") == "FA+HN (ModuMorph)"
    assert legend.label("fa") == "FA"
