"""Learned models as functionals of SDFs: data, models, training loop, evaluation (``warp_sdf.training``).

Modules (imported on demand; ``import warp_sdf`` never loads them):

* :mod:`~warp_sdf.training.data`: push samples split by scene, rendered on the device
  with ``ws.transform``; occupancy and point-cloud representations.
* :mod:`~warp_sdf.training.models`: F_flow / F (2D U-Net), occupancy and point-cloud
  baselines, the identity model.
* :mod:`~warp_sdf.training.functionals`: H_F (eq. 5) from posed SDFs or from poses.
* :mod:`~warp_sdf.training.checkpoint`: atomic, data-only checkpoints.
* :mod:`~warp_sdf.training.train`: the one training loop (``warp-sdf train``).
* :mod:`~warp_sdf.training.dynamics`: the dynamics job plugged into it.
* :mod:`~warp_sdf.training.evaluate`: ``warp-sdf eval dynamics`` (Table 2).
* :mod:`~warp_sdf.training.hang`: the hang job (H_hang = -log p(success), ``h_hang`` of a
  batch of mug poses, differentiable in the pose), plugged into the same loop.
* :mod:`~warp_sdf.training.hang_models`: the 3D CNN on (mug SDF, hook SDF), its occupancy
  variant and a PointNet on surface points.
* :mod:`~warp_sdf.training.hang_eval`: ``warp-sdf eval hang`` (ROC-AUC, PR-AUC, precision /
  recall at the planner's threshold).
* :mod:`~warp_sdf.training.bench`: ``warp-sdf bench train``.
"""
