"""modumorph.robots"""
