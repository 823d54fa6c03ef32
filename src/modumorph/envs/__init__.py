"""modumorph.envs: UNIMAL robots in the five task arenas, single and vectorised.

``import modumorph`` already registers ``modumorph/Unimal-v0``; use
``gymnasium.make("modumorph/Unimal-v0", robot=PATH_OR_MORPHOLOGY, task="ft")``.
"""

import modumorph  # noqa: F401  (registers the env id)
