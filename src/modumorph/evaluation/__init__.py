"""modumorph.evaluation: zero-shot evaluation of trained runs and comparison across seeds.

- :mod:`.loading`: ``load_run_policy(run_dir)`` -> policy, frozen normaliser, config.
- :mod:`.zero_shot`: zero-shot evaluation (``EvalProtocol``, ``evaluate_robots``); its engines
  in :mod:`.zero_shot_engines`, all stepping through :mod:`.episode_loop`.
- :mod:`.evaluate`: an evaluation of a run on a suite, resumable, with its files.
- :mod:`.unseen`: which evaluation robots are distinct and unseen in training, and
  ``zero_shot_means`` (the published split and the distinct unseen robots).
- :mod:`.variants`: kinematics/dynamics variants, one score per parameter; the per-parameter
  table and figure over runs.
- :mod:`.stats`: aggregation and Welch's test, without envs.
- :mod:`.compare`: the methods x tasks table (Markdown, LaTeX, CSV).

The ``evaluate``, ``compare``, ``render`` and ``report`` commands are in :mod:`modumorph.commands`.

Submodules are imported on use (this package imports nothing heavy).
"""
