"""modumorph: one policy for many robot bodies (ModuMorph, MetaMorph and baselines on UNIMAL)."""

__version__ = "0.1.0"
