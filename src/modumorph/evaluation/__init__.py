"""modumorph.evaluation"""
