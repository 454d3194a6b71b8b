"""A batched trajectory problem over posed SDFs (paper sec. 4, problem (2)).

Decision variables: for B problems (restarts) at once, the poses of the movable bodies
at steps ``t = 1 .. N`` (N = K T, K phases of T steps). Step 0 is the observed scene and
is fixed (``q_0 = 0``): a body's pose at step t is its observed pose composed with the
variable offset ``q_t`` (:class:`Body`), so ``T(P_t)[phi_body]`` is the body moved from
where it was observed; in SE(2) the offset is ``[dx, dy, dtheta]`` with the rotation about
the body's own origin (for a pushed object, its footprint's centroid).

Terms (:class:`Term`) are functions of the posed SDFs at chosen steps that return one
number per problem and step (or a few, ``components``), and say whether they are an
equality (``h = 0``), an inequality (``g <= 0``) or a cost residual (``sum c^2``).
Analytic functionals (``ws.collision``, ``ws.goal``, ``ws.contact``, fused with the
poses: nothing is rendered) and the learned one (H_F through the :class:`Dynamics`
protocol, on rendered grids) plug in the same way. Each term's values are divided by
its ``scale`` before they reach the solver, so that "violation <= 1" means "within
tolerance" for every constraint.

A term evaluated at step t may depend on steps ``t - window .. t`` only; that is what
makes the Jacobian cheap (:meth:`TrajectoryProblem.structure`: residuals of one term
and component at steps ``t = r (mod window + 1)`` share no variables, so one backward
pass gives all their gradients). :meth:`TrajectoryProblem.jacobian_expanded` gets the
same Jacobian from one forward and one backward pass, each group on its own copy of the
variables (fewer, larger launches: what a GPU needs).

The learned dynamics enter through :func:`h_dynamics`, the one place H_F is computed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Optional, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

import warp_sdf as ws
from warp_sdf.planning.solver import Evaluation, SolveResult, SolverConfig, Structure, solve

__all__ = [
    "Dynamics",
    "h_dynamics",
    "Body",
    "Term",
    "TermContext",
    "TrajectoryProblem",
    "JACOBIAN_MODES",
    "check_jacobian_mode",
    "GRAPH_MEMORY_FRACTION",
    "memory_budget",
    "collision_term",
    "swept_collision_term",
    "contact_term",
    "goal_term",
    "dynamics_term",
    "step_length_term",
    "anchor_term",
    "motion_cost_term",
    "compose_se2",
    "fit_se2",
    "compose_se3",
]

KINDS = ("eq", "ineq", "cost")
#: the ``validate`` of the ops inside the terms: False. The poses there are the observed ones (checked
#: when the bodies are made) composed with the solver's offsets, finite by construction (the solver
#: zeroes non-finite steps), and a bad pose would be an identity row in the kernel, not a read out of
#: bounds; the check costs a device sync per call, which on a GPU stalls every term of every iteration
VALIDATE_POSES = False
#: how :meth:`TrajectoryProblem.solve` gets its Jacobians (see there)
JACOBIAN_MODES = ("auto", "groups", "replicated")
#: the order of the solver's stacked residuals (:meth:`Evaluation.stacked`)
_STACKED = ("cost", "eq", "ineq")


# ============================================================================ learned dynamics


@runtime_checkable
class Dynamics(Protocol):
    """What the planner needs from a learned pushing model (paper sec. 5.1, l = 1).

    A callable ``dynamics(phi1_prev, phi2_prev, phi2) -> phi1_pred``: the object's SDF at
    step t predicted from the object at t-1 and the pusher at t-1 and t, all ``(B, H, W)``
    [m] on the model's grid, differentiable in its inputs. Whether it predicts a flow
    (eq. 4) or the SDF directly (eq. 3) is the model's business.

    Optional attribute ``grid`` (:class:`warp_sdf.Grid`): the grid the model reads and
    writes; the planner renders the posed SDFs on it (a coarser grid than the task grid
    makes the network cheaper). Absent or None: the task grid.
    """

    def __call__(self, phi1_prev: torch.Tensor, phi2_prev: torch.Tensor, phi2: torch.Tensor) -> torch.Tensor:
        ...


def h_dynamics(dynamics: Dynamics, phi1_prev: torch.Tensor, phi2_prev: torch.Tensor, phi2: torch.Tensor,
               phi1: torch.Tensor) -> torch.Tensor:
    """H_F (paper eq. 5) divided by the area of X: the mean over the grid nodes of
    ``(phi1 - F[phi1_prev, phi2_prev, phi2])^2`` [m^2].

    The one place the planner computes H_F. Its square root is the RMS SDF error [m]
    that Table 2 reports for the model's own predictions.

    Args:
        dynamics: a :class:`Dynamics` callable.
        phi1_prev, phi2_prev, phi2, phi1: ``(B, H, W)`` posed SDFs on the model's grid [m]:
            object at t-1, pusher at t-1 and t, object at t.
    Returns:
        ``(B,)`` [m^2].
    """
    pred = dynamics(phi1_prev, phi2_prev, phi2)
    if pred.shape != phi1.shape:
        raise ValueError(f"the dynamics model returned shape {tuple(pred.shape)} for inputs of shape "
                         f"{tuple(phi1.shape)}")
    return (pred - phi1).square().flatten(1).mean(dim=1)


def fit_se2(phi_body: torch.Tensor, grid: ws.Grid, target: torch.Tensor, init: torch.Tensor,
            iterations: int = 6) -> tuple:
    """The SE(2) pose q that best explains an SDF: ``min_q mean_x (T(q)[phi_body](x) - target(x))^2``.

    Gauss-Newton on the vector residual over the grid nodes, with the exact Jacobian of a
    rigid transform of an SDF: ``d T(q)[phi] / d(x, y) = -grad phi'`` and
    ``d / dtheta = -grad phi' . (p - r)^perp`` (``phi' = T(q)[phi]``, its spatial gradient
    by central differences on the grid). For registering a model's prediction to the
    object's shape (the rigid motion it predicts).

    Args:
        phi_body: body-frame SDF on ``grid`` [m].
        grid: a 2D grid.
        target: ``(b, H, W)`` SDFs to fit [m].
        init: ``(b, 3)`` starting poses.
        iterations: Gauss-Newton steps.
    Returns:
        ``(q (b, 3), rms (b,))``: the fitted poses and the RMS residual there [m]; no gradient.
    """
    with torch.no_grad():
        q = init.detach().to(target.dtype).clone()
        pts = grid.points(device=target.device, dtype=target.dtype)  # (H, W, 2)
        hx, hy = grid.spacing
        for _ in range(int(iterations) + 1):
            phi = ws.transform(phi_body, grid, q, validate=False)  # the fit's own iterates
            e = phi - target
            rms = e.square().flatten(1).mean(1).sqrt()
            if _ == iterations:
                break
            gx, gy = torch.gradient(phi, spacing=(hx, hy), dim=(1, 2))
            rel = pts[None] - q[:, None, None, :2]
            J = torch.stack([-gx, -gy, -(gx * -rel[..., 1] + gy * rel[..., 0])], dim=-1).flatten(1, 2)  # (b, n, 3)
            A = J.transpose(1, 2) @ J
            g = J.transpose(1, 2) @ e.flatten(1)[:, :, None]
            A = A + 1e-9 * torch.eye(3, dtype=A.dtype, device=A.device) * A.diagonal(dim1=1, dim2=2).mean(1)[:, None, None]
            q = q - torch.linalg.solve_ex(A, g)[0].squeeze(2)  # solve_ex: no check, so no wait for the device
    return q, rms


# ============================================================================ poses


def compose_se2(pose0: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """World SE(2) poses ``pose0 + offset`` ``(..., 3)``: translation added, rotation about the body origin."""
    return pose0 + offset


def _quat_mul(a, b):
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw,
                        aw * bw - ax * bx - ay * by - az * bz], dim=-1)


def _quat_exp(w):
    """Unit quaternion (x, y, z, w) of the rotation vector w (..., 3), smooth at 0."""
    th2 = w.square().sum(-1, keepdim=True)
    th = (th2 + 1e-24).sqrt()
    small = th2 < 1e-8
    s = torch.where(small, 0.5 - th2 / 48.0, torch.sin(0.5 * th) / th)
    c = torch.where(small, 1.0 - th2 / 8.0, torch.cos(0.5 * th))
    return torch.cat([w * s, c], dim=-1)


def compose_se3(pose0: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """World SE(3) poses from base poses ``(..., 7)`` [x, y, z, qx, qy, qz, qw] and offsets
    ``(..., 6)`` [dx, dy, dz, wx, wy, wz]: translation added, rotation ``exp(w) * q0`` (world frame)."""
    t = pose0[..., :3] + offset[..., :3]
    q = _quat_mul(_quat_exp(offset[..., 3:6]), pose0[..., 3:7])
    return torch.cat([t, q], dim=-1)


# ============================================================================ bodies and terms


@dataclass
class Body:
    """A rigid body of the scene: its SDF in its own frame and where it was observed.

    Attributes:
        name: key of the body in terms and results.
        sdf: body-frame SDF on the task grid [m] (the body at the identity pose).
        pose0: observed world pose ``(3,)`` SE(2) or ``(7,)`` SE(3); per-problem base
            poses ``(B, 3|7)`` are allowed (e.g. restarts of a one-pose problem).
        dofs: which offset coordinates are decision variables (SE(2): dx, dy, dtheta;
            SE(3): dx, dy, dz, wx, wy, wz); the others stay 0. A disc pusher: (True, True, False).
        scale: typical step per offset coordinate (the solver's ``x_scale``) [m, rad].
        hold: steps t (1..N) at which the body keeps its pose of step t-1 (no variables
            there; e.g. an object at rest while nothing touches it).
    """

    name: str
    sdf: torch.Tensor
    pose0: torch.Tensor
    dofs: tuple = (True, True, True)
    scale: tuple = (0.01, 0.01, 0.1)
    hold: tuple = ()


@dataclass
class Term:
    """One functional of the posed bodies at some steps.

    Attributes:
        name: key in the reported values.
        kind: ``"eq"`` (h = 0), ``"ineq"`` (g <= 0) or ``"cost"`` (residual c, cost c^2).
        fn: ``fn(ctx: TermContext, steps (S,) int64) -> (b, S)`` or ``(b, S, components)``
            raw values (in the term's own unit).
        steps: the steps ``t`` (1..N) at which it is evaluated.
        bodies: names of the bodies it depends on.
        window: the value at step t depends on steps ``t - window .. t`` (0 or 1 here).
        scale: the solver sees ``value / scale``: a tolerance for constraints (violation
            <= 1 means within it), ``1 / sqrt(weight)`` for a cost.
        components: values per step.
        learned: True for a term that runs a network (timed separately).
        split: evaluate the term in ``window + 1`` separate calls, one per class of steps
            ``t mod (window + 1)``, so that each of the Jacobian's backward passes (one per
            class) traverses only its own call's graph: for a network, one backward pass
            over the batch per iteration instead of ``window + 1``.
    """

    name: str
    kind: str
    fn: Callable
    steps: tuple
    bodies: tuple
    window: int = 0
    scale: float = 1.0
    components: int = 1
    learned: bool = False
    split: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"term {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}")
        self.steps = tuple(int(t) for t in self.steps)
        if not self.steps:
            raise ValueError(f"term {self.name!r} has no steps")
        if len(set(self.steps)) != len(self.steps):
            raise ValueError(f"term {self.name!r} lists a step twice")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ValueError(f"term {self.name!r}: scale must be positive, got {self.scale}")


def _chunks(term: Term) -> list:
    """The step lists the term is evaluated on, in the stacked order of its residuals."""
    if not term.split:
        return [list(term.steps)]
    w = int(term.window) + 1
    return [c for c in ([t for t in term.steps if t % w == r] for r in range(w)) if c]


class TermContext:
    """What a term function sees: the world poses of every body for the rows being evaluated,
    their SDFs, the grid, and a per-evaluation cache of rendered SDFs."""

    def __init__(self, problem: "TrajectoryProblem", poses: dict, index: Optional[torch.Tensor] = None):
        self.problem = problem
        self.grid = problem.grid
        self.poses = poses
        #: ``(b,)`` problem indices of the rows (None: all B rows in order)
        self.index = index
        self._rendered = {}

    def pose(self, name: str) -> torch.Tensor:
        """``(b, N + 1, 3|7)`` world poses of body ``name`` (step 0 = observed)."""
        return self.poses[name]

    def sdf(self, name: str) -> torch.Tensor:
        """Body-frame SDF of ``name`` on the task grid."""
        return self.problem.body(name).sdf

    def rendered(self, name: str, grid: Optional[ws.Grid] = None) -> torch.Tensor:
        """``(b, N + 1, *grid.shape)``: ``T(P_t)[phi_name]`` for every step on ``grid`` (default
        the task grid), rendered once per evaluation with ``ws.transform``."""
        grid = grid or self.grid
        key = (name, grid)
        if key not in self._rendered:
            phi = self.problem.sdf_on(name, grid)
            self._rendered[key] = ws.transform(phi, grid, self.poses[name], validate=VALIDATE_POSES)
        return self._rendered[key]


class TrajectoryProblem:
    """B problems over N steps of the bodies' poses, with terms; evaluates on subsets of rows.

    Args:
        grid: the task grid X_h (2D: SE(2) poses; 3D: SE(3)).
        bodies: the bodies; those without free dofs are fixed.
        step_count: N (steps after the fixed step 0).
        terms: the :class:`Term` list.
        batch: B.
        dtype: dtype of the poses handed to the ops (the SDFs' dtype by default).
    """

    def __init__(self, grid: ws.Grid, bodies: Sequence[Body], step_count: int, terms: Sequence[Term], batch: int,
                 dtype: Optional[torch.dtype] = None):
        if step_count < 1:
            raise ValueError(f"step_count must be >= 1, got {step_count}")
        names = [b.name for b in bodies]
        if len(set(names)) != len(names):
            raise ValueError(f"body names must be unique, got {names}")
        self.grid = grid
        self.bodies = list(bodies)
        self.step_count = int(step_count)
        self.terms = list(terms)
        self.batch = int(batch)
        self.se3 = grid.dim == 3
        self.offset_size = 6 if self.se3 else 3
        self.device = self.bodies[0].sdf.device
        self.dtype = dtype or self.bodies[0].sdf.dtype
        self._sdf_cache = {}
        for t in self.terms:
            for b in t.bodies:
                if b not in names:
                    raise ValueError(f"term {t.name!r} refers to unknown body {b!r}")
            if min(t.steps) < 1 or max(t.steps) > self.step_count:
                raise ValueError(f"term {t.name!r}: steps must lie in 1..{self.step_count}, got {min(t.steps)}.."
                                 f"{max(t.steps)}")
        # Two layouts. Expanded (what terms are evaluated on and differentiated in): for each
        # body, N steps x its free dofs, step-major. Reduced (the solver's x): the same without
        # held steps. _source[name][t] = the step whose variables step t uses (0: observed pose).
        self._slices = {}  # name -> (expanded start, reduced start, free dofs, variable steps)
        self._source = {}
        e_start = r_start = 0
        for b in self.bodies:
            free = [i for i, f in enumerate(b.dofs) if f]
            if len(b.dofs) != self.offset_size or len(b.scale) != self.offset_size:
                raise ValueError(f"body {b.name!r}: dofs and scale need {self.offset_size} entries")
            hold = {int(t) for t in b.hold}
            if hold and (min(hold) < 1 or max(hold) > self.step_count):
                raise ValueError(f"body {b.name!r}: hold steps must lie in 1..{self.step_count}")
            var_steps = [t for t in range(1, self.step_count + 1) if t not in hold] if free else []
            src = [0] * (self.step_count + 1)
            for t in range(1, self.step_count + 1):
                src[t] = src[t - 1] if t in hold else t
            self._source[b.name] = src
            self._slices[b.name] = (e_start, r_start, free, var_steps)
            e_start += len(free) * self.step_count
            r_start += len(free) * len(var_steps)
            b.pose0 = torch.as_tensor(b.pose0, dtype=self.dtype, device=self.device)
            # the one check of the poses the terms see (VALIDATE_POSES): finite, and a quaternion that is one
            if not bool(torch.isfinite(b.pose0).all()) or (b.pose0.shape[-1] == 7 and not bool(
                    (b.pose0[..., 3:].norm(dim=-1) > 1e-6).all())):
                raise ValueError(f"body {b.name!r}: pose0 must be finite (SE(3): with a nonzero quaternion), got "
                                 f"{b.pose0.tolist()}")
        self.dim = r_start
        self.dim_expanded = e_start
        self._held = any(b.hold for b in self.bodies)
        self.timing = {"learned_s": 0.0, "analytic_s": 0.0, "evaluations": 0}
        self._replica_cache = None  # the layout of jacobian_expanded (_replicas)
        self._steps_cache = {}  # _chunk_steps
        #: rows per pass of :meth:`jacobian_expanded` at most (None: all at once; a pass that runs out
        #: of memory is split anyway)
        self.jacobian_rows: Optional[int] = None
        #: objects whose ``samples`` attribute counts the network evaluations of the terms (e.g. the planner's
        #: dynamics model): :meth:`solve` advances them for the replays of a CUDA graph
        self.counted: list = []

    # ------------------------------------------------------------------ layout
    def body(self, name: str) -> Body:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(name)

    def sdf_on(self, name: str, grid: ws.Grid) -> torch.Tensor:
        """Body-frame SDF of ``name`` sampled on ``grid`` (cached)."""
        key = (name, grid)
        if key not in self._sdf_cache:
            self._sdf_cache[key] = ws.resample(self.body(name).sdf, self.grid, grid).detach()
        return self._sdf_cache[key]

    def expansion(self) -> torch.Tensor:
        """``(E, D)`` 0/1 matrix P with ``x_expanded = P x`` (a held step copies its source step)."""
        # filled on the host and moved once: one write per entry on a GPU is a launch (and a copy) each
        P = torch.zeros(self.dim_expanded, self.dim, dtype=torch.float64)
        for body in self.bodies:
            e0, r0, free, var_steps = self._slices[body.name]
            nf = len(free)
            col = {t: k for k, t in enumerate(var_steps)}
            for t in range(1, self.step_count + 1):
                src = self._source[body.name][t]
                if src:
                    for j in range(nf):
                        P[e0 + (t - 1) * nf + j, r0 + col[src] * nf + j] = 1.0
        return P.to(self.device)

    def expand(self, x: torch.Tensor) -> torch.Tensor:
        """``(b, E)`` expanded coordinates of the solver's ``x (b, D)``."""
        if not self._held:
            return x
        return x @ self.expansion().to(x.dtype).T

    def _offsets_expanded(self, xe: torch.Tensor) -> dict:
        out = {}
        b = xe.shape[0]
        for body in self.bodies:
            e0, _, free, _ = self._slices[body.name]
            off = xe.new_zeros(b, self.step_count, self.offset_size)
            if free:
                # a slice where the free dofs are contiguous: indexing with a list copies it to the device per call
                # (a synchronous copy on CUDA, and one a CUDA graph cannot capture)
                cols = slice(free[0], free[-1] + 1) if free == list(range(free[0], free[-1] + 1)) else free
                off[:, :, cols] = xe[:, e0:e0 + len(free) * self.step_count].reshape(b, self.step_count, len(free))
            out[body.name] = off
        return out

    def offsets(self, x: torch.Tensor) -> dict:
        """``{name: (b, N, offset_size)}`` offsets (zeros in fixed dofs, the previous step's in held
        steps) from the solver's ``x (b, D)``."""
        return self._offsets_expanded(self.expand(x))

    def pack(self, offsets: dict) -> torch.Tensor:
        """``x (B, D)`` from ``{name: (B, N, offset_size)}`` (fixed dofs and held steps ignored; missing bodies 0)."""
        x = torch.zeros(self.batch, self.dim, dtype=torch.float64, device=self.device)
        for body in self.bodies:
            _, r0, free, var_steps = self._slices[body.name]
            if free and var_steps and body.name in offsets:
                off = torch.as_tensor(offsets[body.name], dtype=torch.float64, device=self.device)
                rows = torch.tensor([t - 1 for t in var_steps], device=off.device)
                x[:, r0:r0 + len(free) * len(var_steps)] = off[:, rows][:, :, free].reshape(off.shape[0], -1)
        return x

    def _poses_from_offsets(self, off: dict, b: int, index: Optional[torch.Tensor]) -> dict:
        out = {}
        for body in self.bodies:
            p0 = body.pose0
            if p0.dim() == 2:
                p0 = (p0 if index is None else p0[index])[:, None]
            else:
                p0 = p0.expand(b, 1, p0.shape[-1])
            o = off[body.name].to(self.dtype)
            later = compose_se3(p0, o) if self.se3 else compose_se2(p0, o)
            out[body.name] = torch.cat([p0.expand(b, 1, p0.shape[-1]), later], dim=1)
        return out

    def poses(self, x: torch.Tensor, index: Optional[torch.Tensor] = None) -> dict:
        """``{name: (b, N + 1, 3|7)}`` world poses from the solver's ``x (b, D)``; step 0 is the observed pose."""
        return self._poses_from_offsets(self.offsets(x), x.shape[0], index)

    def x_scale(self) -> torch.Tensor:
        """``(D,)`` the solver's per-coordinate scale, from the bodies' ``scale``."""
        s = torch.zeros(self.dim, dtype=torch.float64, device=self.device)
        for body in self.bodies:
            _, r0, free, var_steps = self._slices[body.name]
            if free and var_steps:
                s[r0:r0 + len(free) * len(var_steps)] = torch.tensor(
                    [body.scale[i] for i in free], dtype=torch.float64).repeat(len(var_steps))
        return s

    # ------------------------------------------------------------------ evaluation
    def _chunk_values(self, term: Term, ctx: TermContext, steps: torch.Tensor) -> torch.Tensor:
        """``(b, S_c, components)`` raw values of ``term`` at ``steps (S_c,)`` for the rows of ``ctx``."""
        v = term.fn(ctx, steps)
        if v.dim() == 2:
            v = v[:, :, None]
        if v.shape[1:] != (steps.numel(), term.components):
            raise ValueError(f"term {term.name!r} returned shape {tuple(v.shape)}, expected "
                             f"(b, {steps.numel()}, {term.components})")
        return v

    def _chunk_steps(self, term: Term) -> list:
        """:func:`_chunks` of ``term`` as step tensors on the problem's device, made once per term (a tensor made
        from a list per evaluation is a synchronous host-to-device copy on CUDA)."""
        key = (tuple(term.steps), term.window, term.split)  # all that _chunks reads
        got = self._steps_cache.get(key)
        if got is None:
            got = self._steps_cache[key] = [torch.tensor(c, device=self.device) for c in _chunks(term)]
        return got

    def _values_expanded(self, xe: torch.Tensor, index: Optional[torch.Tensor] = None) -> dict:
        """``{term name: [(b, S_c, components) per chunk]}`` (see :func:`_chunks`)."""
        ctx = TermContext(self, self._poses_from_offsets(self._offsets_expanded(xe), xe.shape[0], index), index)
        out = {}
        for term in self.terms:
            t0 = time.perf_counter()
            out[term.name] = [self._chunk_values(term, ctx, steps) for steps in self._chunk_steps(term)]
            self.timing["learned_s" if term.learned else "analytic_s"] += time.perf_counter() - t0
        self.timing["evaluations"] += int(xe.shape[0])
        return out

    def values(self, x: torch.Tensor, index: Optional[torch.Tensor] = None) -> dict:
        """``{term name: (b, S, components)}`` raw values at the solver's ``x (b, D)``, steps in the term's order."""
        out = {}
        vals = self._values_expanded(self.expand(x), index)
        for term in self.terms:
            v = torch.cat(vals[term.name], dim=1)
            order = [t for c in _chunks(term) for t in c]
            if order != list(term.steps):
                perm = torch.tensor([order.index(t) for t in term.steps], device=v.device)
                v = v[:, perm]
            out[term.name] = v
        return out

    def evaluate_expanded(self, xe: torch.Tensor, index: Optional[torch.Tensor] = None) -> Evaluation:
        """The solver's view at expanded coordinates ``xe (b, E)``: normalised values (value /
        scale) grouped as cost, eq, ineq, with one block per term (per chunk of a split term)."""
        vals = self._values_expanded(xe, index)
        parts = {k: [] for k in KINDS}
        for term in self.terms:
            parts[term.kind].extend((v / term.scale).flatten(1) for v in vals[term.name])
        b = xe.shape[0]

        def cat(lst):
            return torch.cat(lst, dim=1) if lst else xe.new_zeros(b, 0)

        blocks = [t for k in _STACKED for t in parts[k]]
        return Evaluation(cost=cat(parts["cost"]), eq=cat(parts["eq"]), ineq=cat(parts["ineq"]), blocks=blocks)

    def evaluate(self, x: torch.Tensor, index: Optional[torch.Tensor] = None) -> Evaluation:
        """:meth:`evaluate_expanded` at the solver's ``x (b, D)``."""
        return self.evaluate_expanded(self.expand(x), index)

    def structure(self) -> Structure:
        """Jacobian groups and supports, in expanded coordinates, of the stacked residuals (cost,
        eq, ineq, in term order; per term step-major (chunk by chunk for a split term), then
        component).

        Residuals of one term and component are coloured greedily in step order so that no
        two of a colour share a variable (for a window of one step: the parity of t); each
        colour is one backward pass."""
        sup_rows, grp_rows = [], []
        for gid, term in enumerate(t for kind in _STACKED for t in self.terms if t.kind == kind):
            w = int(term.window)
            colours = {}
            for c in range(term.components):
                used = []  # per colour, the variables its residuals touch
                for t in term.steps:
                    sup = set()
                    for name in term.bodies:
                        e0, _, free, _ = self._slices[name]
                        nf = len(free)
                        for tt in range(max(1, t - w), t + 1):
                            sup.update(range(e0 + (tt - 1) * nf, e0 + tt * nf))
                    colour = next((i for i, u in enumerate(used) if not (u & sup)), len(used))
                    if colour == len(used):
                        used.append(set())
                    used[colour] |= sup
                    colours[(t, c)] = (colour, sup)
            for t in (t for chunk in _chunks(term) for t in chunk):
                for c in range(term.components):
                    colour, sup = colours[(t, c)]
                    sup_rows.append(sorted(sup))
                    grp_rows.append((gid, c, colour))
        keys = {k: i for i, k in enumerate(sorted(set(grp_rows)))}
        group = torch.tensor([keys[k] for k in grp_rows], dtype=torch.long)
        support = np.zeros((len(sup_rows), self.dim_expanded), dtype=bool)  # on the host: one op, not one a row
        for i, cols in enumerate(sup_rows):
            support[i, cols] = True
        support = torch.from_numpy(support)
        return Structure(group.to(self.device), support.to(self.device))

    def _replicas(self) -> "_Replicas":
        """The layout of :meth:`jacobian_expanded` (built from :meth:`structure`, cached while the
        terms and bodies stay as they are)."""
        key = (self.dim_expanded, tuple((t.name, t.kind, t.steps, t.bodies, t.window, t.components, t.split, id(t.fn),
                                         t.scale) for t in self.terms))
        if self._replica_cache is not None and self._replica_cache.key == key:
            return self._replica_cache
        st = self.structure()
        parts, row_slot = [], []
        first = row = 0
        for term in (t for kind in _STACKED for t in self.terms if t.kind == kind):
            for chunk in _chunks(term):
                width = len(chunk) * term.components
                groups = st.group[row:row + width].cpu()
                uniq, local = torch.unique(groups, return_inverse=True)
                n = int(uniq.numel())
                keep = local[None, :] == torch.arange(n)[:, None]  # (n, width): replica r keeps group r's rows
                parts.append((term, torch.tensor(chunk, device=self.device), first, n, keep.to(self.device)))
                row_slot.append(first + local)
                first += n
                row += width
        row_slot = torch.cat(row_slot) if row_slot else torch.zeros(0, dtype=torch.long)
        self._replica_cache = _Replicas(key, parts, first, row_slot.to(self.device), st.support)
        return self._replica_cache

    def jacobian_expanded(self, xe: torch.Tensor, index: Optional[torch.Tensor] = None,
                          max_rows: Optional[int] = None) -> torch.Tensor:
        """``(b, M, E)`` Jacobian of :meth:`evaluate_expanded`'s stacked residuals (cost, eq, ineq:
        the order of :meth:`structure`) at expanded coordinates ``xe (b, E)``, from one forward
        and one backward pass (the solver's ``jacobian``, "replicated" mode).

        Every (term chunk, Jacobian group of its rows) pair gets its own copy ("replica") of the
        b rows' variables: one leaf ``(K, b, E)``, K the number of such pairs (about the number of
        groups). A chunk whose rows fall into n groups is evaluated once, on its n replicas
        (``n b`` rows: a split learned term's chunk holds one group, so its network runs on the b
        rows, as in an evaluation); replica r keeps only group r's residuals (divided by the
        term's scale, as :meth:`evaluate_expanded` does). The sum of everything is one scalar,
        so one backward pass gives, in replica k, the gradient of the sum of its group's
        residuals in that chunk; residuals of a group depend on disjoint variables, so row m's
        gradient is that times its support. Replicas are not shared between chunks: two
        groups of different terms or components may touch the same variables, so a shared
        replica would add one's gradient to the other's rows. The same Jacobian as one
        backward pass per group (``solver._jacobian``: the same operations on the same rows);
        non-finite gradients are set to 0 as there, and rows that do not depend on ``xe``
        stay 0. Its evaluations are not counted in :attr:`timing` (the solver times them as
        its Jacobian's).

        Memory: the graph holds the network's activations for every row and step at once (about
        30 MB a sample for the 140 x 140 F_flow: ~30 GB for 16 problems of 60 steps). The rows are
        taken in pieces of at most ``max_rows`` (default :attr:`jacobian_rows`; None: all at once),
        and a piece that runs out of memory is split in halves and run again (down to one row;
        :attr:`jacobian_rows` then keeps the half, so later calls start from a piece that fits), so
        several planners can share a card; rows are independent, so the pieces give the same
        Jacobian.

        Args:
            xe: ``(b, E)`` expanded coordinates (no gradient needed; the graph is built here).
            index: ``(b,)`` problem indices of the rows (None: all B rows in order).
            max_rows: rows per forward and backward pass at most (None: :attr:`jacobian_rows`).
        Returns:
            ``(b, M, E)`` in the dtype of ``xe``.
        """
        b = xe.shape[0]
        if index is None:
            index = torch.arange(b, device=xe.device)
        limit = self.jacobian_rows if max_rows is None else max_rows
        if limit is not None and int(limit) < 1:
            raise ValueError(f"max_rows must be >= 1 or None, got {limit}")
        step = b if limit is None else min(b, int(limit))
        if step >= b:
            return self._jacobian_split(xe, index)
        return torch.cat([self._jacobian_split(xe[i:i + step], index[i:i + step]) for i in range(0, b, step)])

    def _jacobian_split(self, xe: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """:meth:`_jacobian_rows`, in two halves (recursively) where the rows do not fit in memory."""
        try:
            return self._jacobian_rows(xe, index)
        except torch.OutOfMemoryError:
            if xe.shape[0] <= 1:
                raise
        if xe.device.type == "cuda":
            torch.cuda.empty_cache()
        self.timing["jacobian_splits"] = self.timing.get("jacobian_splits", 0) + 1
        h = (xe.shape[0] + 1) // 2
        # later calls start from the piece that fits (the card is as full as it was)
        self.jacobian_rows = h if self.jacobian_rows is None else min(self.jacobian_rows, h)
        return torch.cat([self._jacobian_split(xe[:h], index[:h]), self._jacobian_split(xe[h:], index[h:])])

    def _jacobian_rows(self, xe: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """:meth:`jacobian_expanded` of the rows ``xe (b, E)`` in one forward and one backward pass."""
        rep = self._replicas()
        b, E = xe.shape
        M = int(rep.row_slot.numel())
        J = xe.new_zeros(b, M, E)
        if rep.slot_count == 0:
            return J
        K = rep.slot_count
        with torch.enable_grad():
            xr = xe.detach()[None].expand(K, b, E).clone().requires_grad_(True)
            rows = index.repeat(K)
            poses = self._poses_from_offsets(self._offsets_expanded(xr.reshape(K * b, E)), K * b, rows)
            total = None
            for term, steps, first, n, keep in rep.parts:
                lo, hi = first * b, (first + n) * b
                ctx = TermContext(self, {k: p[lo:hi] for k, p in poses.items()}, rows[lo:hi])
                v = (self._chunk_values(term, ctx, steps) / term.scale).reshape(n, b, -1)
                part = torch.where(keep[:, None, :], v, torch.zeros((), dtype=v.dtype, device=v.device)).sum()
                total = part if total is None else total + part
            if not total.requires_grad:
                return J
            (grad,) = torch.autograd.grad(total, xr, allow_unused=True)
        if grad is None:
            return J
        grad = torch.nan_to_num(grad.to(J.dtype), nan=0.0, posinf=0.0, neginf=0.0)  # (K, b, E)
        return grad[rep.row_slot].transpose(0, 1) * rep.support[None]

    def graph_bytes_per_row(self, x: torch.Tensor) -> int:
        """Bytes autograd keeps for one row's evaluation with a graph (the network's activations at
        every step, mostly): what the per-group Jacobian holds for every row of a trial evaluation,
        and a replicated Jacobian pass for every row of its piece. Measured by evaluating row 0 of
        ``x (B, D)`` once (shared tensors count once per use: an upper bound)."""
        total = [0]

        # the pack hook keeps only the size: returning the tensor itself would make every op that saves its own
        # output (sigmoid, relu, ...) a reference cycle through autograd's C++ nodes, which Python's collector
        # cannot see, so the whole measured graph (one row's activations at every step) leaked with each solve
        def pack(t):
            total[0] += t.numel() * t.element_size()
            return None

        def unpack(_):
            raise RuntimeError("graph_bytes_per_row's graph only measures: it has no backward pass")

        xe = self.expand(x[:1].to(torch.float64)).detach().requires_grad_(True)
        with torch.autograd.graph.saved_tensors_hooks(pack, unpack):
            ev = self.evaluate_expanded(xe, torch.zeros(1, dtype=torch.long, device=xe.device))
        del ev
        return int(total[0])

    def solve(self, x0: torch.Tensor, config: Optional[SolverConfig] = None,
              progress: Optional[Callable[[dict], None]] = None, jacobian: str = "auto",
              cuda_graph: bool = False) -> SolveResult:
        """Solve the B problems from ``x0 (B, D)`` with :func:`warp_sdf.planning.solver.solve`
        (evaluated and differentiated in expanded coordinates when some steps are held).

        Args:
            x0: ``(B, D)`` initial guesses.
            config: the :class:`SolverConfig`.
            progress: the solver's progress callback.
            jacobian: how the Jacobians are taken (:data:`JACOBIAN_MODES`): ``"groups"``, one
                backward pass per group of :meth:`structure` through the trial evaluation's
                graph; ``"replicated"``, :meth:`jacobian_expanded` at the accepted trial points
                (one forward and one backward pass; trial evaluations then build no graph);
                ``"auto"``, replicated on a CUDA device (where the per-group passes' many small
                launches dominate), groups elsewhere unless the B rows' graph would not fit in
                :data:`GRAPH_MEMORY_FRACTION` of the memory available (a paper-config 140 x 140
                model: ~1.8 GB a row of 60 steps). The two give the same Jacobian. Replicated,
                the rows go in pieces that fit in that memory (:attr:`jacobian_rows`, unless set).
            cuda_graph: on a CUDA device, the solver's inner step (the trial evaluation, the Jacobian, the
                update) is captured once as a CUDA graph and replayed (:func:`~warp_sdf.planning.solver.solve`'s
                ``cuda_graph``: every step evaluates the problems not done when its outer iteration began; the
                result's ``timing`` counts the replays and names a fallback). A replay runs no Python, so the counters the
                step advances (:attr:`timing`'s evaluations, the ``samples`` of the objects in :attr:`counted`)
                are advanced after every replay by what the captured step counted. Ignored on the CPU.
        """
        mode = _resolve_jacobian(jacobian, self.device)
        if jacobian == "auto" or mode == "replicated":
            per_row = max(1, self.graph_bytes_per_row(x0))
            budget = memory_budget(self.device)
            if self.batch * per_row > budget:  # the B rows' graph does not fit: replicated, in pieces that do
                mode = "replicated"
                if self.jacobian_rows is None:
                    self.jacobian_rows = max(1, budget // per_row)
        self.timing["jacobian_mode"] = mode
        fn = lambda xe, idx: self.evaluate_expanded(xe, idx)  # noqa: E731
        jac = self.jacobian_expanded if mode == "replicated" else None
        graphed = bool(cuda_graph) and self.device.type == "cuda"
        on_replay = None
        if graphed:
            fn, jac, on_replay = self._counting(fn, jac)
        return solve(fn, x0.to(torch.float64), config, x_scale=self.x_scale(), structure=self.structure(),
                     expansion=self.expansion() if self._held else None, progress=progress, jacobian=jac,
                     cuda_graph=graphed, on_replay=on_replay)

    def _counting(self, fn, jac):
        """``fn`` and ``jac`` wrapped to remember what their last call added to the counters (:attr:`timing`'s
        evaluations, the ``samples`` of :attr:`counted`), and a function that adds it all again: what a replay of
        the captured step (whose Python ran once, at the capture) would have counted."""
        last = {}

        def counts():
            return [self.timing["evaluations"]] + [getattr(o, "samples", 0) for o in self.counted]

        def counting(f, key):
            if f is None:
                return None

            def g(*args):
                before = counts()
                out = f(*args)
                last[key] = [b - a for a, b in zip(before, counts())]
                return out

            return g

        def on_replay():
            for delta in last.values():
                self.timing["evaluations"] += delta[0]
                for o, n in zip(self.counted, delta[1:]):
                    if n:
                        o.samples += n

        return counting(fn, "fn"), counting(jac, "jacobian"), on_replay


@dataclass
class _Replicas:
    """The layout of :meth:`TrajectoryProblem.jacobian_expanded`.

    Attributes:
        key: what it was built from (terms and layout).
        parts: per term chunk in stacked order, ``(term, steps (S_c,), first replica, replica
            count n, keep (n, S_c * components) bool)``.
        slot_count: K, the replicas of all chunks.
        row_slot: ``(M,)`` the replica whose gradient is each stacked residual's.
        support: ``(M, E)`` bool, :meth:`TrajectoryProblem.structure`'s.
    """

    key: tuple
    parts: list
    slot_count: int
    row_slot: torch.Tensor
    support: torch.Tensor


#: the share of the free memory a problem's autograd graph may take (:meth:`TrajectoryProblem.solve`)
GRAPH_MEMORY_FRACTION = 0.5

#: environment variable: a cap in GB on :func:`memory_budget`, for several planners sharing one card (each
#: would otherwise see the whole card free at its start and take half of it)
GRAPH_MEMORY_ENV = "WARP_SDF_GRAPH_MEMORY_GB"


def memory_budget(device) -> int:
    """Bytes a problem's graph may take on ``device``: :data:`GRAPH_MEMORY_FRACTION` of what is free
    (CUDA: the card's free memory plus what torch's cache holds unused; CPU: MemAvailable), at most
    ``$WARP_SDF_GRAPH_MEMORY_GB`` GB where that is set."""
    import os

    cap = os.environ.get(GRAPH_MEMORY_ENV, "").strip()
    if cap:
        try:
            cap_bytes = int(float(cap) * 2**30)
        except (ValueError, OverflowError):
            raise ValueError(f"${GRAPH_MEMORY_ENV} must be a finite number of GB, got {cap!r}") from None
        if cap_bytes <= 0:
            raise ValueError(f"${GRAPH_MEMORY_ENV} must be > 0 GB, got {cap!r}")
        return min(cap_bytes, _free_budget(device))
    return _free_budget(device)


def _free_budget(device) -> int:
    dev = torch.device(device)
    if dev.type == "cuda":
        free, _ = torch.cuda.mem_get_info(dev)
        free += torch.cuda.memory_reserved(dev) - torch.cuda.memory_allocated(dev)
    else:
        free = None
        try:
            with open("/proc/meminfo") as f:
                for line in f:
                    if line.startswith("MemAvailable:"):
                        free = int(line.split()[1]) * 1024
                        break
        except OSError:
            pass
        if free is None:
            import os

            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return int(GRAPH_MEMORY_FRACTION * free)


def check_jacobian_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`JACOBIAN_MODES`, else a ValueError naming them."""
    if mode not in JACOBIAN_MODES:
        raise ValueError(f"jacobian must be one of {JACOBIAN_MODES}, got {mode!r}")
    return mode


def _resolve_jacobian(mode: str, device) -> str:
    """``"groups"`` or ``"replicated"``: a :data:`JACOBIAN_MODES` entry on ``device`` ("auto": replicated on CUDA)."""
    if check_jacobian_mode(mode) == "auto":
        return "replicated" if torch.device(device).type == "cuda" else "groups"
    return mode


# ============================================================================ analytic terms


def collision_term(a: str, b: str, steps, *, scale: float, sharpness: Optional[float] = None,
                   kind: str = "eq", bound: float = 0.0, name: Optional[str] = None) -> Term:
    """H_coll (eq. 7) of bodies a and b at each step, fused with their poses, minus ``bound`` [m^2]
    (``kind="ineq"``: H_coll <= bound)."""

    def fn(ctx, st):
        return ws.collision(ctx.sdf(a), ctx.sdf(b), ctx.grid, sharpness=sharpness, q1=ctx.pose(a)[:, st],
                            q2=ctx.pose(b)[:, st], validate=VALIDATE_POSES) - bound

    return Term(name or f"coll_{a}_{b}", kind, fn, tuple(steps), (a, b), 0, scale)


def swept_collision_term(a: str, b: str, steps, *, scale: float, fractions=(0.25, 0.5, 0.75),
                         sharpness: Optional[float] = None, kind: str = "eq", bound: float = 0.0,
                         name: Optional[str] = None) -> Term:
    """H_coll between steps minus ``bound``: both bodies' SE(2) poses interpolated linearly between
    t-1 and t at ``fractions`` (the simulator moves the pusher along that segment) [m^2], one
    value per fraction."""
    fr = tuple(float(f) for f in fractions)
    on_device = {}  # (dtype, device) -> the fractions there, made once (no host-to-device copy per call)

    def fn(ctx, st):
        pa, pb = ctx.pose(a), ctx.pose(b)
        key = (pa.dtype, pa.device)
        if key not in on_device:
            on_device[key] = torch.tensor(fr, dtype=pa.dtype, device=pa.device)[None, None, :, None]
        f = on_device[key]
        qa = pa[:, st - 1, None] + f * (pa[:, st, None] - pa[:, st - 1, None])
        qb = pb[:, st - 1, None] + f * (pb[:, st, None] - pb[:, st - 1, None])
        return ws.collision(ctx.sdf(a), ctx.sdf(b), ctx.grid, sharpness=sharpness, q1=qa, q2=qb,
                            validate=VALIDATE_POSES) - bound

    return Term(name or f"swept_{a}_{b}", kind, fn, tuple(steps), (a, b), 1, scale, components=len(fr))


def contact_term(a: str, b: str, steps, *, scale: float, kind: str = "eq", name: Optional[str] = None) -> Term:
    """H_PoC (eq. 9) of bodies a and b at each step, fused with their poses [m]."""

    def fn(ctx, st):
        return ws.contact(ctx.sdf(a), ctx.sdf(b), ctx.grid, q1=ctx.pose(a)[:, st], q2=ctx.pose(b)[:, st],
                          validate=VALIDATE_POSES)

    return Term(name or f"poc_{a}_{b}", kind, fn, tuple(steps), (a, b), 0, scale)


def goal_term(a: str, phi_goal: torch.Tensor, steps, *, scale: float, sharpness: Optional[float] = None,
              kind: str = "eq", name: Optional[str] = None) -> Term:
    """H_g (eq. 8): the area of body a outside the goal region ``phi_goal`` (a world-frame SDF
    on the task grid) at each step [m^2]."""

    def fn(ctx, st):
        return ws.goal(ctx.sdf(a), phi_goal, ctx.grid, sharpness=sharpness, q1=ctx.pose(a)[:, st],
                       validate=VALIDATE_POSES)

    return Term(name or f"goal_{a}", kind, fn, tuple(steps), (a,), 0, scale)


def anchor_term(a: str, target: torch.Tensor, steps, *, scale: float, name: Optional[str] = None) -> Term:
    """Equality ``pose_t - target_t = 0`` of body a's SE(2) pose (x, y, theta), per problem:
    ``target`` is ``(B, N + 1, 3)`` world poses. For homotopy stages that hold a body on a path."""

    def fn(ctx, st):
        tg = target if ctx.index is None else target[ctx.index]
        return ctx.pose(a)[:, st] - tg[:, st].to(ctx.pose(a).dtype)

    return Term(name or f"anchor_{a}", "eq", fn, tuple(steps), (a,), 0, scale, components=3)


def step_length_term(a: str, steps, *, max_length: float, scale: float, name: Optional[str] = None) -> Term:
    """Inequality ``|xy_t - xy_{t-1}| - max_length <= 0`` on body a's translation [m]."""

    def fn(ctx, st):
        p = ctx.pose(a)
        d = p[:, st, :2] - p[:, st - 1, :2]
        return (d.square().sum(-1) + 1e-12).sqrt() - max_length

    return Term(name or f"step_{a}", "ineq", fn, tuple(steps), (a,), 1, scale)


def motion_cost_term(a: str, steps, *, scale: float, name: Optional[str] = None) -> Term:
    """Cost residuals ``xy_t - xy_{t-1}`` of body a (cost ``sum |dxy|^2 / scale^2``) [m]."""

    def fn(ctx, st):
        p = ctx.pose(a)
        return p[:, st, :2] - p[:, st - 1, :2]

    return Term(name or f"motion_{a}", "cost", fn, tuple(steps), (a,), 1, scale, components=2)


# ============================================================================ learned terms


def dynamics_term(dynamics: Dynamics, obj: str, pusher: str, steps, *, scale: float, eps: float = 1e-5,
                  name: str = "dynamics") -> Term:
    """The learned dynamics constraint at each step t: ``sqrt(H_F / |X| + eps^2) - eps = 0``, the RMS
    difference [m] between the object at t and the model's prediction from t-1 (:func:`h_dynamics`).

    The posed SDFs are rendered on the model's grid (its ``grid`` attribute, else the task grid)."""

    def fn(ctx, st):
        mgrid = getattr(dynamics, "grid", None) or ctx.grid
        o = ctx.rendered(obj, mgrid)
        p = ctx.rendered(pusher, mgrid)
        b, S = o.shape[0], st.numel()
        flat = (b * S, *mgrid.shape)
        h = h_dynamics(dynamics, o[:, st - 1].reshape(flat), p[:, st - 1].reshape(flat), p[:, st].reshape(flat),
                       o[:, st].reshape(flat))
        return ((h + eps * eps).sqrt() - eps).reshape(b, S)

    return Term(name, "eq", fn, tuple(steps), (obj, pusher), 1, scale, learned=True, split=True)
