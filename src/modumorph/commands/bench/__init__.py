"""Benchmarks runnable from the package (``modumorph bench ...``); each compares against a
baseline measured in the same run."""
