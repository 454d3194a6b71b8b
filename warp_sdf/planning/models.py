"""Trained checkpoints as the planner's models.

:class:`LearnedPushDynamics` wraps a dynamics checkpoint of ``warp-sdf train dynamics``
(F_flow, F or F_rigid, the SDF models) as a :class:`~warp_sdf.planning.problem.Dynamics`: it takes
the three posed SDFs ``(B, H, W)`` on the checkpoint's grid (its ``grid`` attribute, so the
planner renders on that grid) and returns the predicted object SDF. The baselines on
occupancy grids and point clouds are refused: their inputs are not differentiable in the
poses, which is the paper's point (sec. 7.2.4).

:func:`load_push_dynamics` finds the checkpoint: a path, or a shipped name
(``"flow"`` / ``"direct"`` / ``"rigid"`` / ``"rigid_pose"`` / ``"flow_bw"``:
``training/checkpoints/dynamics_{name}.pt``; ``"flow"`` and ``"direct"`` are the paper-config
140 x 140 models; ``"plan"`` and ``"direct_plan"``: their 70 x 70 planning-time twins).
"""

from __future__ import annotations

from pathlib import Path

import torch

import warp_sdf as ws
from warp_sdf.errors import UsageError

__all__ = ["LearnedPushDynamics", "load_push_dynamics", "shipped_dynamics_path", "SHIPPED_DYNAMICS"]

#: shipped checkpoint name -> file in warp_sdf/training/checkpoints
SHIPPED_DYNAMICS = {"flow": "dynamics_flow.pt", "direct": "dynamics_direct.pt", "plan": "dynamics_plan.pt",
                    "direct_plan": "dynamics_direct_plan.pt",
                    "rigid": "dynamics_rigid.pt", "flow_bw": "dynamics_flow_bw.pt",
                    "rigid_pose": "dynamics_rigid_pose.pt"}


class LearnedPushDynamics:
    """A trained SDF dynamics model (history l = 1) as the planner's ``dynamics(phi1_prev, phi2_prev, phi2)``.

    Attributes:
        model: the torch module (eval mode, parameters frozen).
        grid: the grid it was trained on (:class:`warp_sdf.Grid`).
        kind: ``"flow"`` or ``"direct"``.
        meta: the checkpoint's metadata (provenance).
        samples: network evaluations so far (samples, not calls).
        tolerance: the H_F tolerance the planner should use with this model [m] (its
            ``dynamics_tol``): half the model's validation RMSE in contact, within
            [0.5, 3] mm. A model's prediction is not exactly a rigid SDF (measured for the
            shipped F_flow: 0.4 mm RMS around the best rigid fit at rest, 1-3 mm in
            contact), so a tolerance below that floor leaves no feasible plan; the
            open-loop rollout check then decides whether the plan reaches the goal.
    """

    def __init__(self, model: torch.nn.Module, grid: ws.Grid, kind: str, meta: dict | None = None,
                 path: str | None = None):
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.grid = grid
        self.kind = kind
        self.meta = dict(meta or {})
        self.path = path
        self.samples = 0
        val = (self.meta.get("val") or {}).get("val_rmse_contact_mm")
        self.tolerance = min(max(0.5 * float(val), 0.5), 3.0) * 1e-3 if val else 2e-3

    def __call__(self, phi1_prev: torch.Tensor, phi2_prev: torch.Tensor, phi2: torch.Tensor) -> torch.Tensor:
        if phi1_prev.shape[-2:] != tuple(self.grid.shape):
            raise ValueError(f"the model works on a {tuple(self.grid.shape)} grid, got SDFs of shape "
                             f"{tuple(phi1_prev.shape)}")
        dtype = next(self.model.parameters()).dtype
        self.samples += phi1_prev.shape[0]
        out = self.model({"object_sdf": phi1_prev[:, None].to(dtype),
                          "pusher_sdf": torch.stack([phi2_prev, phi2], dim=1).to(dtype)})
        return out.to(phi1_prev.dtype)

    def describe(self) -> str:
        params = sum(p.numel() for p in self.model.parameters())
        return (f"{self.kind} model {Path(self.path).name if self.path else ''} ({params:,} parameters, "
                f"{self.grid.shape[0]}x{self.grid.shape[1]} grid)").replace("  ", " ")


def shipped_dynamics_path(name: str) -> Path:
    """The installed checkpoint file of a shipped model name."""
    from warp_sdf.training import checkpoint as ckpt

    if name not in SHIPPED_DYNAMICS:
        raise UsageError(f"unknown shipped dynamics model {name!r} (one of {', '.join(SHIPPED_DYNAMICS)}, "
                         "or a checkpoint path)")
    return Path(ckpt.__file__).parent / "checkpoints" / SHIPPED_DYNAMICS[name]


def load_push_dynamics(model: str = "flow", device: str | torch.device = "cpu") -> LearnedPushDynamics:
    """The planner's dynamics from a checkpoint path or a shipped model name (see the module docstring)."""
    from warp_sdf.training import checkpoint as ckpt
    from warp_sdf.training.dynamics import grid_from_meta, load_dynamics_model

    path = Path(model) if (model.endswith(".pt") or Path(model).exists()) else shipped_dynamics_path(model)
    if not path.exists():
        hint = " (not shipped with this version: train it with `warp-sdf train dynamics`)" \
            if model in SHIPPED_DYNAMICS else ""
        raise UsageError(f"{path}: no such dynamics checkpoint{hint}")
    try:
        ck = ckpt.load_checkpoint(path)
    except ckpt.CheckpointError as e:
        raise UsageError(str(e)) from None
    if ck.meta.get("job", "dynamics") != "dynamics":
        raise UsageError(f"{path}: a {ck.meta.get('job')!r} checkpoint, the push planner needs a dynamics one")
    try:
        net, spec = load_dynamics_model(ck, device)
    except ckpt.CheckpointError as e:
        raise UsageError(str(e)) from None
    if spec["kind"] not in ("flow", "direct", "rigid"):
        raise UsageError(f"{path}: a {spec['kind']!r} model; the planner needs an SDF model (flow, direct or rigid): "
                         "occupancy and point-cloud inputs give no gradient in the poses")
    if int(spec.get("history", 1)) != 1:
        raise UsageError(f"{path}: history {spec['history']}; the planner supports history 1")
    if torch.device(device).type == "cpu":
        # channels-last weights: torch's CPU convolutions run faster in NHWC (measured on the 2-core VM, one
        # thread, 320 samples forward + backward: the planning F_flow 1.38x, F_rigid 1.15x; the same values to
        # 1e-7); the inputs stay as they are, the first convolution converts them
        net = net.to(memory_format=torch.channels_last)
    return LearnedPushDynamics(net, grid_from_meta(spec["grid"]), spec["kind"], meta=ck.meta, path=str(path))
