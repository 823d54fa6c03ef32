"""modumorph.policies"""
