"""A training run on disk: its config, checkpoints, metrics log and directory.

Training writes these files; evaluation, reports and the commands read them. Keeping the
format here, below both, is what lets evaluation import nothing from training.
"""
