"""Planning with signed-distance functionals (paper sec. 4, problem (2)).

* :mod:`warp_sdf.planning.solver`: the batched constrained solver (augmented Lagrangian,
  inner Gauss-Newton / Levenberg-Marquardt), B problems at once.
"""

from warp_sdf.planning.solver import Evaluation, SolverConfig, SolveResult, Structure, solve

__all__ = ["Evaluation", "SolverConfig", "SolveResult", "Structure", "solve"]
