"""modumorph.training"""
