"""modumorph.envs"""
