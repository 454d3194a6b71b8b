"""A batched constrained solver on torch: augmented Lagrangian with an inner Gauss-Newton loop.

Solves B independent problems at once::

    min_x  sum_i c_i(x_b)^2   s.t.   h(x_b) = 0,   g(x_b) <= 0           (b = 1 .. B)

with per-problem multipliers ``lam`` (equalities), ``kap`` (inequalities) and penalty
``mu``. The problem is a callable ``fn(x, index) -> Evaluation`` evaluated on the *active*
rows only (``x`` is ``(b, D)``, ``index`` the ``(b,)`` problem indices of those rows), so
converged and pruned problems cost nothing: a planner's network runs only for the
problems still moving.

Method: the PHR augmented Lagrangian (Nocedal & Wright, sec. 17.3-17.4) written as a
sum of squares, so that the inner problem is a nonlinear least-squares problem::

    M_b(x) = sum c^2 + mu/2 sum (h + lam/mu)^2 + mu/2 sum max(0, g + kap/mu)^2   (+ const)

Outer iteration k: minimise M_b approximately (inner loop), then ``lam <- lam + mu h``,
``kap <- max(0, kap + mu g)``, and ``mu <- mu_growth * mu`` (capped at ``mu_max``) for
the problems whose violation did not fall below ``violation_shrink`` times the previous.

Inner loop: Levenberg-Marquardt, i.e. damped Gauss-Newton on the residual vector ``R`` of
``M = |R|^2``, in coordinates scaled by ``x_scale`` (metres and radians move at their own
scale) and with a trust-region cap ``max_step`` on the largest scaled coordinate of a
step. Per problem the step solves ``(J^T J + S + d D) dz = -J^T R`` with
``D = diag(J^T J) + damping_iso * mean(diag(J^T J))`` (Marquardt's scaling with an
isotropic floor, so that a coordinate the linear model barely sees cannot take a huge
step); it is accepted when M decreases, and d adapts to the ratio of actual to predicted
decrease (Nielsen's rule). ``S`` is NL2SOL's structured secant estimate of the curvature
Gauss-Newton leaves out (``sum_i R_i Hess R_i``, large here: an RMS error, a shifted
multiplier term) (Dennis, Gay & Welsch 1981), used whenever it predicted the previous
step's decrease better than plain Gauss-Newton (``secant``). Why Gauss-Newton:
the merit is a sum of squares, so J^T J is a good curvature model and the inner loop
needs few iterations, which is what a planner whose cost is a network evaluation needs.
(Adam was tried first: it moves every coordinate by about its step size per iteration,
so it needs hundreds of iterations, and its precision is floored by the step size,
which keeps the multipliers from settling: on the unit tests' circle projection it
ended 0.19 from the solution after 1000 steps where this loop is within 1e-5 after
about 100. L-BFGS would need line-search evaluations and stalls on the kinks of the
hard-minimum contact term.) Jacobians come from
backward passes, one per *group* of residuals whose supports (the variables each
depends on) are disjoint (:class:`Structure`): a trajectory's residual at step t
depends on steps t-1 and t only, so a handful of backward passes give the whole
Jacobian however long the trajectory. Without a structure every residual is its own
group (exact, M backward passes: fine for small problems). A rejected trial point
costs one forward evaluation; the Jacobian is only needed where a step is accepted.
Alternatively the problem computes its Jacobian itself (``jacobian``: e.g.
:meth:`~warp_sdf.planning.problem.TrajectoryProblem.jacobian_expanded`, one forward and
one backward pass for all groups); the trial evaluations then build no graph and the
Jacobian is taken for the accepted rows only.

On a GPU the gathered steps are host-bound (thousands of small launches, a few waits for the device each): with
``fixed_shape`` an outer iteration's steps all evaluate the same batch of problems and update it with masks, and with
``cuda_graph`` that step is captured once and replayed (:class:`_StepGraph`; :class:`HostRoundTrips` finds what a
capture would refuse).

Stopping rule, per problem:

* inner loop: at most ``inner_iterations`` trial steps; stops earlier when an accepted
  step decreased M, or the Gauss-Newton model predicts a decrease, by less than
  ``inner_rtol * M + inner_atol``, or the step
  ``max |dz|`` fell below ``step_tol``, or the damping exceeded ``damping_max``;
* outer loop: *converged* when the maximum violation ``max(|h|, max(g, 0))`` is at most
  ``violation_tol`` and the cost changed by less than ``cost_rtol`` relative since the
  previous outer iteration, or (``stop_when_feasible``) as soon as an accepted step makes
  the problem feasible; otherwise it runs ``outer_iterations`` outer iterations.
  Converged problems stop changing.
* pruning (optional): after outer iteration ``k`` of ``prune = ((k, keep), ...)`` only
  the ``keep`` best problems of the batch (feasible first, by cost; then by violation,
  :func:`rank_problems`) stay active; the others are frozen and flagged ``pruned``; with
  ``enough_feasible = n`` all stop once n have converged feasible.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import torch

__all__ = ["Evaluation", "Structure", "SolverConfig", "SolveResult", "solve", "max_violation", "rank_problems",
           "HostRoundTrips", "release_graph_memory"]

@dataclass
class Evaluation:
    """What a problem returns for its active rows.

    Attributes:
        cost: ``(b, m_c)`` cost residuals c; the objective is ``sum c^2``.
        eq: ``(b, m_eq)`` equality residuals h (feasible: 0); ``m_eq`` may be 0.
        ineq: ``(b, m_in)`` inequality values g (feasible: <= 0); ``m_in`` may be 0.
        blocks: optional list of ``(b, m_k)`` tensors whose concatenation is the stacked
            ``[cost, eq, ineq]`` (e.g. one per term, before they were concatenated). The
            Jacobian's backward passes then start from the block of each group: a backward
            pass from a slice of a concatenation would traverse every block's graph (with
            zero gradients), not only its own.
    """

    cost: torch.Tensor
    eq: torch.Tensor
    ineq: torch.Tensor
    blocks: Optional[list] = None

    def stacked(self) -> torch.Tensor:
        """``(b, m_c + m_eq + m_in)``: cost, eq, ineq side by side (the residual order of :class:`Structure`)."""
        return torch.cat([self.cost, self.eq, self.ineq], dim=1)


@dataclass
class Structure:
    """Sparsity of the Jacobian of the stacked residuals ``[cost, eq, ineq]`` (shared by all problems).

    Attributes:
        group: ``(M,)`` int64: residuals of one group must depend on disjoint variables,
            so one backward pass of their sum gives each of their gradients.
        support: ``(M, D)`` bool: the variables each residual may depend on.
    """

    group: torch.Tensor
    support: torch.Tensor

    @staticmethod
    def dense(m: int, d: int, device=None) -> "Structure":
        """Every residual its own group, full support (exact for any problem; M backward passes)."""
        return Structure(torch.arange(m, device=device), torch.ones(m, d, dtype=torch.bool, device=device))


@dataclass
class SolverConfig:
    """Augmented-Lagrangian solver settings (the method is in the module docstring).

    Attributes:
        outer_iterations: multiplier updates at most.
        inner_iterations: trial steps (evaluations) per outer iteration at most.
        mu0, mu_growth, mu_max: initial penalty, its growth factor, its cap.
        violation_shrink: the violation must fall below this fraction of the previous
            outer iteration's, else the penalty grows.
        violation_tol: a problem is feasible when its maximum violation is at most this.
        cost_rtol: outer convergence: relative change of the cost between outer iterations.
        stop_when_feasible: stop a problem as soon as an accepted step makes it feasible.
        damping0: initial Levenberg-Marquardt damping (relative to the scaled J^T J).
        damping_restart: each outer iteration starts with the damping clamped to
            ``[damping0, damping_restart]``.
        damping_iso: the damping term is ``d * (diag(J^T J) + damping_iso * mean(diag))``.
        damping_max: the inner loop of a problem stops when its damping exceeds this.
        secant: keep the structured secant estimate S of the curvature Gauss-Newton misses
            and use the model ``J^T J + S`` whenever it predicted the last step better.
        max_step: cap on each scaled coordinate of a step (|dx_i| <= max_step * x_scale_i).
        step_tol: inner stop when the largest scaled step coordinate is below this.
        inner_rtol, inner_atol: inner stop when an accepted step decreases M by less
            than ``inner_rtol * M + inner_atol``.
        prune: ``((after_outer_iteration, keep), ...)``.
        enough_feasible: when this many problems have converged (feasible), the others
            stop too and are flagged ``pruned`` (0: never).
    """

    outer_iterations: int = 10
    inner_iterations: int = 20
    mu0: float = 1.0
    mu_growth: float = 4.0
    mu_max: float = 1e8
    violation_shrink: float = 0.25
    violation_tol: float = 1e-6
    cost_rtol: float = 1e-6
    stop_when_feasible: bool = False
    damping0: float = 1e-3
    damping_restart: float = 1e3
    damping_iso: float = 0.1
    damping_max: float = 1e10
    secant: bool = True
    max_step: float = 1.0
    step_tol: float = 1e-9
    inner_rtol: float = 1e-10
    inner_atol: float = 0.0
    prune: tuple = ()
    enough_feasible: int = 0

    def __post_init__(self):
        if self.outer_iterations < 1 or self.inner_iterations < 1:
            raise ValueError("outer_iterations and inner_iterations must be >= 1")
        if not (self.mu0 > 0 and self.mu_growth >= 1 and self.max_step > 0 and self.damping0 > 0):
            raise ValueError("mu0 > 0, mu_growth >= 1, max_step > 0 and damping0 > 0 required")
        for k, keep in self.prune:
            if int(k) < 1 or int(keep) < 1:
                raise ValueError(f"prune entries are (after_outer_iteration >= 1, keep >= 1), got {(k, keep)}")


@dataclass
class SolveResult:
    """Per-problem outcome of :func:`solve`.

    Attributes:
        x: ``(B, D)`` final iterate (the last accepted point).
        cost: ``(B,)`` objective ``sum c^2`` at x.
        violation: ``(B,)`` ``max(|h|, max(g, 0))`` at x.
        eq, ineq: ``(B, m_eq)``, ``(B, m_in)`` constraint values at x.
        iterations: ``(B,)`` trial steps taken (forward evaluations).
        outer: ``(B,)`` outer iterations done.
        feasible: ``(B,)`` violation <= violation_tol.
        converged: ``(B,)`` stopped by the convergence rule (not by the iteration cap).
        pruned: ``(B,)`` frozen by pruning.
        lam, kap, mu: final multipliers and penalties.
        seconds: wall time of the solve.
        evaluations: problem rows evaluated (trial points), summed over iterations.
        backward_passes: backward passes run (Jacobian groups times accepted iterations; with
            a ``jacobian`` callable, one per call).
        history: one dict per outer iteration.
        timing: seconds in the problem's forward evaluations (``forward_s``), in the
            Jacobian (``backward_s``: the backward passes, or the ``jacobian`` callable, its
            own forward pass included) and in the solver's own work (``solver_s``: linear
            algebra, bookkeeping).
    """

    x: torch.Tensor
    cost: torch.Tensor
    violation: torch.Tensor
    eq: torch.Tensor
    ineq: torch.Tensor
    iterations: torch.Tensor
    outer: torch.Tensor
    feasible: torch.Tensor
    converged: torch.Tensor
    pruned: torch.Tensor
    lam: torch.Tensor
    kap: torch.Tensor
    mu: torch.Tensor
    seconds: float = 0.0
    evaluations: int = 0
    backward_passes: int = 0
    history: list = field(default_factory=list)
    timing: dict = field(default_factory=dict)


def max_violation(eq: torch.Tensor, ineq: torch.Tensor) -> torch.Tensor:
    """``(b,)`` ``max(|h|, max(g, 0))`` per row (0 for a problem without constraints)."""
    out = torch.zeros(eq.shape[0], dtype=eq.dtype, device=eq.device)
    if eq.shape[1]:
        out = torch.maximum(out, eq.abs().amax(dim=1))
    if ineq.shape[1]:
        out = torch.maximum(out, ineq.clamp_min(0).amax(dim=1))
    return out


def rank_problems(violation: torch.Tensor, cost: torch.Tensor, tol: float) -> torch.Tensor:
    """Problem indices best first: the feasible ones (violation <= tol) by cost, then the rest by violation."""
    feasible = violation <= tol
    primary = torch.where(feasible, torch.zeros_like(violation), violation)
    secondary = torch.where(feasible, cost, torch.zeros_like(cost))
    order = torch.argsort(secondary, stable=True)
    return order[torch.argsort(primary[order], stable=True)]


def _check_eval(ev, b: int):
    if not isinstance(ev, Evaluation):
        raise TypeError(f"the problem must return an Evaluation, got {type(ev).__name__}")
    for name in ("cost", "eq", "ineq"):
        t = getattr(ev, name)
        if t.dim() != 2 or t.shape[0] != b:
            raise ValueError(f"Evaluation.{name} must be (b, m) with b={b}, got {tuple(t.shape)}")


class _AL:
    """The augmented Lagrangian's residual map from the raw values [c, h, g] (and their Jacobian)."""

    def __init__(self, mc: int, me: int, mi: int):
        self.mc, self.me, self.mi = mc, me, mi

    def split(self, v):
        mc, me = self.mc, self.me
        return v[:, :mc], v[:, mc:mc + me], v[:, mc + me:]

    def residual(self, v, lam, kap, mu):
        """(b, M) R with M(x) = |R|^2, and the (b, M) factor dR/dv (diagonal)."""
        c, h, g = self.split(v)
        s = (0.5 * mu)[:, None].sqrt()
        shifted = g + kap / mu[:, None]
        act = (shifted > 0).to(v.dtype)
        r = torch.cat([c, s * (h + lam / mu[:, None]), s * shifted * act], dim=1)
        d = torch.cat([torch.ones_like(c), s.expand_as(h), s * act], dim=1)
        return r, d


def _values(ev: Evaluation, dtype):
    return ev.stacked().to(dtype)


def _block_map(ev: Evaluation, groups, m: int):
    """For each group, (block index, columns in that block) when ``ev.blocks`` holds it whole, else None."""
    if not ev.blocks:
        return [None] * len(groups)
    widths = [int(t.shape[1]) for t in ev.blocks]
    if sum(widths) != m:
        raise ValueError(f"Evaluation.blocks have {sum(widths)} columns, the stacked values {m}")
    starts = torch.tensor([0] + widths).cumsum(0)
    out = []
    for rows in groups:
        k = int(torch.searchsorted(starts, rows.min().cpu(), right=True)) - 1
        lo, hi = int(starts[k]), int(starts[k + 1])
        out.append((k, rows - lo) if int(rows.max()) < hi else None)
    return out


def _jacobian(vals: torch.Tensor, blocks, xa: torch.Tensor, groups, where, support: torch.Tensor) -> torch.Tensor:
    """(b, M, D) Jacobian of vals (b, M) w.r.t. xa (b, D), one backward pass per group (from
    the group's own block when ``where`` gives it)."""
    b, m = vals.shape
    J = torch.zeros(b, m, xa.shape[1], dtype=vals.dtype, device=vals.device)
    for k, rows in enumerate(groups):
        out = vals[:, rows].sum() if where[k] is None else blocks[where[k][0]][:, where[k][1]].sum()
        if not out.requires_grad:
            continue
        (grad,) = torch.autograd.grad(out, xa, retain_graph=k + 1 < len(groups), allow_unused=True)
        if grad is None:
            continue
        grad = torch.nan_to_num(grad.to(vals.dtype), nan=0.0, posinf=0.0, neginf=0.0)
        J[:, rows, :] = grad[:, None, :] * support[rows][None]
    return J


def _checked_jacobian(J, b: int, m: int, e: int, dtype) -> torch.Tensor:
    """A ``jacobian`` callable's answer, checked to be ``(b, M, E)``, detached, in the solver's dtype."""
    if not isinstance(J, torch.Tensor) or tuple(J.shape) != (b, m, e):
        raise ValueError(f"the jacobian callable must return a (b, M, E) = ({b}, {m}, {e}) tensor, got "
                         f"{tuple(J.shape) if isinstance(J, torch.Tensor) else type(J).__name__}")
    return J.detach().to(dtype)


@dataclass
class _Trial:
    """A Levenberg-Marquardt trial step of some rows and what the model predicts of it (:func:`_lm_step`)."""

    R: torch.Tensor  # (b, M) residuals at x
    Jr: torch.Tensor  # (b, M, D) dR/dz (scaled coordinates)
    grad: torch.Tensor  # (b, D) J_r^T R
    merit: torch.Tensor  # (b,) |R|^2
    dz: torch.Tensor  # (b, D) the step, scaled coordinates
    big: torch.Tensor  # (b,) its largest coordinate
    pred_gn: torch.Tensor  # (b,) decrease predicted by Gauss-Newton
    pred_aug: torch.Tensor  # (b,) ... by Gauss-Newton plus the secant term
    predicted: torch.Tensor  # (b,) the prediction of the model in use
    step: torch.Tensor  # (b, D) the step in x


def _lm_step(cfg: SolverConfig, al: _AL, V, J, lam, kap, mu, scale, damping, S, use_s) -> _Trial:
    """The damped (Gauss-Newton + secant) step of the rows given, from their values V and Jacobian J (the method in
    the module docstring)."""
    dt = V.dtype
    R, dR = al.residual(V, lam, kap, mu)
    merit = R.square().sum(1)
    Jr = J * dR[:, :, None] * scale[:, None, :]  # dR/dz
    A = Jr.transpose(1, 2) @ Jr
    grad = (Jr.transpose(1, 2) @ R[:, :, None]).squeeze(2)  # half the gradient of M in z
    H = A + S * use_s[:, None, None].to(dt)
    diag = torch.diagonal(A, dim1=1, dim2=2)
    # Marquardt's scaling (damping times diag(J^T J)) plus an isotropic part: a coordinate with a small diagonal
    # and a large gradient would otherwise take a huge step along a direction the linear model cannot see the
    # end of
    reg = damping[:, None] * (diag + cfg.damping_iso * diag.mean(1, keepdim=True) + 1e-30)
    dz, info = torch.linalg.solve_ex(H + torch.diag_embed(reg), -grad[:, :, None])
    dz = torch.where((info == 0)[:, None], dz.squeeze(2), torch.zeros_like(grad))
    dz = torch.nan_to_num(dz, nan=0.0, posinf=0.0, neginf=0.0)
    big = dz.abs().amax(1)
    dz = dz * torch.clamp(cfg.max_step / big.clamp_min(1e-300), max=1.0)[:, None]
    big = dz.abs().amax(1)
    lin = (R + (Jr @ dz[:, :, None]).squeeze(2)).square().sum(1)
    curv = (dz[:, None, :] @ S @ dz[:, :, None]).reshape(-1)
    pred_gn = merit - lin
    pred_aug = merit - lin - curv
    predicted = torch.where(use_s, pred_aug, pred_gn)
    return _Trial(R, Jr, grad, merit, dz, big, pred_gn, pred_aug, predicted, dz * scale)


def _secant_update(S, Jr_new, Jr_old, r1, s_, grad):
    """NL2SOL's structured secant update (Dennis, Gay & Welsch 1981) of ``S ~ sum_i R_i Hess(R_i)`` for rows that
    took the step ``s_`` (scaled), from the scaled Jacobians before and after it, the new residuals ``r1 (b, M, 1)``
    and the old ``J_r^T R``: the updated ``S``."""
    y = (Jr_new.transpose(1, 2) @ r1).squeeze(2) - grad
    ysharp = ((Jr_new - Jr_old).transpose(1, 2) @ r1).squeeze(2)
    Ss = (S @ s_[:, :, None]).squeeze(2)
    sSs = (s_ * Ss).sum(1)
    tau = torch.where(sSs.abs() > 1e-300, ((s_ * ysharp).sum(1).abs() / sSs.abs().clamp_min(1e-300))
                      .clamp(max=1.0), torch.ones_like(sSs))
    S = S * tau[:, None, None]
    Ss = Ss * tau[:, None]
    ys = (y * s_).sum(1)
    good = ys > 1e-12 * y.norm(dim=1) * s_.norm(dim=1)
    w = ysharp - Ss
    ys_ = torch.where(good, ys, torch.ones_like(ys))[:, None, None]
    upd = (w[:, :, None] * y[:, None, :] + y[:, :, None] * w[:, None, :]) / ys_ \
        - (w * s_).sum(1)[:, None, None] * (y[:, :, None] * y[:, None, :]) / ys_ ** 2
    return torch.where(good[:, None, None], S + upd, S)


def _gain(rho):
    """Nielsen's factor on the damping after an accepted step with gain ratio ``rho``."""
    return torch.clamp(1 - (2 * rho - 1) ** 3, min=1 / 3)


def _inner_stop(cfg: SolverConfig, tr: _Trial, ok, actual, damping):
    """``(b,)`` the rows whose inner loop ends after this trial step (damping: after its update)."""
    floor = cfg.inner_rtol * tr.merit + cfg.inner_atol
    small = (ok & (actual <= floor)) | ((tr.pred_gn <= floor) & (tr.pred_aug <= floor))
    return small | (tr.big <= cfg.step_tol) | (damping > cfg.damping_max)


class HostRoundTrips:
    """A context that lists the torch operations that would stop a CUDA graph capture or make it wrong: those that
    wait for the device to hand a value to the host (``.item()``, ``bool(t)``, ``nonzero``, boolean-mask indexing,
    ``unique``) and those that copy host data in (``torch.tensor(list)``, a CPU tensor moved to another device).
    It works on any device, so a CPU run finds what a capture on a card would refuse (Warp launches are not seen:
    the ops' CUDA paths are written without host reads). ``found`` holds ``(op, detail)`` in call order.

    Example::

        with HostRoundTrips() as audit:
            problem.evaluate_expanded(xe, index)
        assert not audit.found, audit.found
    """

    _SYNC = ("aten._local_scalar_dense", "aten.nonzero.", "aten.masked_select", "aten.unique", "aten._unique",
             "aten.is_nonzero", "aten.equal", "aten.lift_fresh")

    def __init__(self):
        self.found = []
        self._mode = None

    def __enter__(self):
        from torch.utils._python_dispatch import TorchDispatchMode

        found = self.found
        sync = self._SYNC

        class _Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                kwargs = kwargs or {}
                name = str(func)
                if name.startswith(sync):
                    found.append((name, ""))
                elif name.startswith(("aten.index.", "aten.index_put")):
                    idx = args[1] if len(args) > 1 else ()
                    if any(isinstance(t, torch.Tensor) and t.dtype == torch.bool for t in (idx or ())):
                        found.append((name, "a boolean mask (nonzero inside)"))
                elif name.startswith(("aten._to_copy", "aten.copy_")):
                    src = args[1] if name.startswith("aten.copy_") else args[0]
                    dst = kwargs.get("device") if name.startswith("aten._to_copy") else args[0].device
                    if isinstance(src, torch.Tensor) and dst is not None and torch.device(dst) != src.device:
                        found.append((name, f"{src.device} -> {dst}"))
                return func(*args, **kwargs)

        self._mode = _Mode()
        self._mode.__enter__()
        return self

    def __exit__(self, *exc):
        self._mode.__exit__(*exc)
        return False


#: the words of the warning :func:`solve` gives where its inner step's CUDA graph could not be used
SOLVER_GRAPH_FALLBACK = "the solver's step has no CUDA graph"


class _StepGraph:
    """The fixed-shape inner step (a function that updates the solver's state tensors in place) as a CUDA graph.

    The first call keeps a copy of the state and runs the step eagerly on a side stream (warm-up: lazy
    initialisation, the ops' caches filled for these shapes, as torch's capture recipe asks), and keeps the state it
    gives. The second call (a solve whose inner loops end after one step captures nothing) puts the first copy back,
    captures the step (a capture runs nothing) and replays it: the replay must give the eager step's state (masks
    equal, floating-point state within ``rtol`` relative), else the eager state is put back, a warning is given and
    every later call steps eagerly; then it replays again, for the second step. Later calls replay. So a solve pays
    one eager step, one capture and one replay more than its steps. Where the capture itself fails (an op that
    synchronises or copies from the host), the same fallback."""

    def __init__(self, step, state: list, inputs: list = (), rtol: float = 1e-3):
        if state[0].device.type != "cuda":
            raise ValueError(f"cuda_graph needs x0 on a CUDA device, got {state[0].device}")
        self.step, self.state, self.rtol = step, state, rtol
        # what the step reads and writes (state) and what it only reads, which the caller may change between two
        # steps (e.g. the multipliers at the end of an outer iteration): both are copied around the first step
        self.kept = list(state) + list(inputs)
        self.calls = self.replays = 0
        self.graph = None
        self.failed = None  # the reason, once the graph was given up
        self.pinned = ()
        self._before = self._after = None  # the state around the first (eager) step

    def __call__(self) -> bool:
        """One step; True when it was a replay."""
        self.calls += 1
        if self.graph is not None:
            self.graph.replay()
            self.replays += 1
            return True
        if self.failed is not None:
            self.step()
            return False
        if self.calls == 1:
            self._before = [t.clone() for t in self.kept]
            _on_side_stream(self.step)
            self._after = [t.clone() for t in self.kept]
            return False
        if not self._capture():
            self.step()
            return False
        self.graph.replay()  # the second step
        self.replays += 1
        return True

    def _capture(self) -> bool:
        """Capture the step from the state before the first step, check its replay against the first step, and
        leave the state after the first step; False (with the warning) where that fails."""
        import warnings

        from warp_sdf import _inputs

        before, expected = self._before, self._after
        self._before = self._after = None
        now = [t.clone() for t in self.kept]
        prev = torch.cuda.current_stream()
        try:
            for t, s in zip(self.kept, before):
                t.copy_(s)
            graph = torch.cuda.CUDAGraph()
            _capture_into(graph, self.step)
            pinned = _inputs.cached_tensors()  # kept while the graph lives (no cache eviction can free them)
            graph.replay()
            worst = 0.0
            for t, e in zip(self.state, expected):
                if not t.is_floating_point():
                    if not torch.equal(t, e):
                        raise RuntimeError("the replay's masks differ from the eager step's")
                    continue
                err = float(torch.nan_to_num(t - e, nan=0.0).norm() / torch.nan_to_num(e, nan=0.0).norm().clamp_min(1e-30))
                worst = max(worst, err)
            if worst > self.rtol:
                raise RuntimeError(f"the replay differs from the eager step ({worst:.1e} relative)")
        except Exception as e:  # e.g. an op that synchronises: eager steps are still right
            torch.cuda.set_stream(prev)  # a capture that fails in its end leaves its stream current
            for t, x in zip(self.kept, now):
                t.copy_(x)
            self.failed = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}" if str(e) else type(e).__name__
            warnings.warn(f"{SOLVER_GRAPH_FALLBACK} ({self.failed}); stepping eagerly", RuntimeWarning, stacklevel=4)
            return False
        for t, x in zip(self.kept, now):  # the state now, as the eager step and the caller left it
            t.copy_(x)
        self.graph, self.pinned = graph, pinned
        return True

    def close(self):
        """Drop the graph: its memory goes back to the solver graphs' shared pool (:func:`_capture_into`), which the
        next solve's capture takes from."""
        self._before = self._after = None
        self.graph = None
        self.pinned = ()


_POOLS: dict = {}


def release_graph_memory() -> None:
    """Give back the memory the CUDA graphs of the solver and the shooting keep in their shared pool (the last graph
    captured and what it allocated: GBs with a 140 x 140 model), e.g. for other processes on the card. The next
    capture starts a new pool."""
    import gc

    if not _POOLS:
        return
    _POOLS.clear()
    gc.collect()  # a graph still referenced from a dead frame
    torch.cuda.empty_cache()


def _on_side_stream(fn, device=None):
    """``fn()`` on a new side stream that waits for the current one, which then waits for it (torch's recipe for the
    eager warm-up before a capture): its result."""
    prev = torch.cuda.current_stream(device)
    side = torch.cuda.Stream(device=device)
    side.wait_stream(prev)
    with torch.cuda.stream(side):
        out = fn()
    prev.wait_stream(side)
    return out


def _capture_into(graph, step):
    """Capture ``step()`` into ``graph`` (and give what it returned) on a side stream, in one memory pool shared by the solver's (and the
    shooting's) graphs of the device. ``torch.cuda.graph`` would synchronise the device and empty the allocator's cache before every capture
    (32 ms a capture on an H200, 2026-12-25, ten captures a scene). The solves' graphs live one after the other, so
    each capture reuses the memory of the previous solve's graph; that graph is kept (not replayed) until this
    capture has ended: a shared pool whose last graph is gone is given up by the allocator, and capturing into it
    again fails an internal assertion (``use_count > 0``, torch 2.11, measured on an H200)."""
    dev = torch.cuda.current_device()
    if dev not in _POOLS:
        _POOLS[dev] = {"pool": torch.cuda.graph_pool_handle(), "stream": torch.cuda.Stream(), "last": None}
    entry = _POOLS[dev]
    stream = entry["stream"]
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        graph.capture_begin(pool=entry["pool"], capture_error_mode="global")
        try:
            out = step()
        except BaseException:
            try:
                graph.capture_end()
            except Exception:  # the step's error is the one to report
                pass
            if entry["last"] is None:  # no graph holds the pool: a new one for the next capture
                entry["pool"] = torch.cuda.graph_pool_handle()
            raise
        graph.capture_end()
    torch.cuda.current_stream().wait_stream(stream)
    entry["last"] = graph  # keeps the pool in use until the next capture into it has ended
    return out


def solve(fn: Callable[[torch.Tensor, torch.Tensor], Evaluation], x0: torch.Tensor,
          config: SolverConfig | None = None, *, x_scale: Optional[torch.Tensor] = None,
          structure: Optional[Structure] = None, expansion: Optional[torch.Tensor] = None,
          progress: Optional[Callable[[dict], None]] = None,
          jacobian: Optional[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = None,
          fixed_shape: bool = False, cuda_graph: bool = False,
          on_replay: Optional[Callable[[], None]] = None) -> SolveResult:
    """Solve B constrained problems in one batch.

    Args:
        fn: ``fn(x (b, D), index (b,) int64) -> Evaluation`` for the active rows; row b of
            the output may depend on ``x[b]`` only, differentiably.
        x0: ``(B, D)`` initial guesses (floating point).
        config: :class:`SolverConfig`.
        x_scale: ``(D,)`` or ``(B, D)`` typical size of a step in each coordinate
            (default ones): the damping and ``max_step`` act on ``x / x_scale``.
        structure: the Jacobian's sparsity (:class:`Structure`); dense when None. With an
            ``expansion`` it describes the expanded coordinates.
        expansion: optional ``(E, D)`` matrix P: ``fn`` is evaluated at ``P x`` (E expanded
            coordinates) and the Jacobian taken there is mapped back with P. For variables
            shared by several residuals (e.g. a pose held over steps): in the expanded
            coordinates every residual keeps its own copy, so the Jacobian needs as few
            backward passes as without the sharing.
        progress: called after every trial step with a dict: ``outer``, ``inner``,
            ``active`` (rows evaluated), ``best_violation``, ``best_cost``, ``evaluations``.
        jacobian: optional ``jacobian(x_expanded (b, E), index (b,)) -> (b, M, E)``: the
            Jacobian of ``fn``'s stacked values (:meth:`Evaluation.stacked`) at the (expanded)
            coordinates, computed by the problem. Then ``fn`` runs under ``torch.no_grad``, the
            structure's groups are not used, and the Jacobian is asked for the accepted rows
            of each trial step only (one call, counted as one backward pass). None: one
            backward pass per group through the trial evaluation's graph.
        fixed_shape: every inner step of an outer iteration evaluates the same rows (``fn`` and the Jacobian):
            the problems not done when the outer iteration began, whatever is still active, with the state updated
            with masks instead of gathered to the active rows: no step waits for the device (no boolean indexing,
            no ``nonzero``) but the one test whether any row is still active, and every step of the batch is the
            same sequence of operations on the same shapes. A new batch is formed only where problems finished or
            were pruned (a new CUDA graph then). The same iterates as the default (which evaluates the active rows
            of every step only: what a CPU wants, where a row costs its network).
        cuda_graph: (CUDA, implies ``fixed_shape``) the inner step is captured once as a CUDA graph and replayed
            (:class:`_StepGraph`): the host launches one graph per step instead of the step's thousands of
            small kernels. ``fn`` and ``jacobian`` must then be capturable: no host synchronisation, no
            host-to-device copy, the same launches whatever the values (the ops' CUDA paths are). Where the
            capture fails or the replay differs from an eager step, a warning
            (:data:`SOLVER_GRAPH_FALLBACK`) and eager fixed-shape steps.
        on_replay: called after every replay of the graph (a replay runs no Python: e.g. a problem's counters of
            evaluations, which its ``fn`` counts, are advanced here).
    Returns:
        :class:`SolveResult`.
    """
    cfg = config or SolverConfig()
    if not isinstance(x0, torch.Tensor) or x0.dim() != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a (B, D) floating-point tensor, got {getattr(x0, 'shape', type(x0))}")
    fixed_shape = bool(fixed_shape or cuda_graph)
    t_start = time.perf_counter()
    B, D = x0.shape
    dev, dt = x0.device, x0.dtype
    scale = torch.ones(D, dtype=dt, device=dev) if x_scale is None else torch.as_tensor(x_scale, dtype=dt, device=dev)
    scale = scale.expand(B, D).clone()
    all_idx = torch.arange(B, device=dev)
    x = x0.detach().clone()
    if expansion is not None:
        P = torch.as_tensor(expansion, dtype=dt, device=dev)
        if P.dim() != 2 or P.shape[1] != D:
            raise ValueError(f"expansion must be (E, D={D}), got {tuple(P.shape)}")
        E = P.shape[0]

        def expand(xr):
            return xr @ P.T

        def back(Je):
            return Je @ P
    else:
        E = D

        def expand(xr):
            return xr.clone()

        def back(Je):
            return Je

    def leaf(xr):
        # the point fn is evaluated at: a leaf of the graph the per-group backward passes start from
        xe = expand(xr)
        return xe if jacobian is not None else xe.requires_grad_(True)

    def evaluating():
        return torch.no_grad() if jacobian is not None else contextlib.nullcontext()

    timer = {"forward_s": 0.0, "backward_s": 0.0, "step_s": 0.0}
    # first evaluation: sizes, and values + Jacobian at x0
    xa = leaf(x)
    t1 = time.perf_counter()
    with evaluating():
        ev = fn(xa, all_idx)
    timer["forward_s"] += time.perf_counter() - t1
    _check_eval(ev, B)
    mc, me, mi = ev.cost.shape[1], ev.eq.shape[1], ev.ineq.shape[1]
    M = mc + me + mi
    al = _AL(mc, me, mi)
    if structure is None:
        structure = Structure.dense(M, E, dev)
    if tuple(structure.support.shape) != (M, E) or tuple(structure.group.shape) != (M,):
        raise ValueError(f"structure must have group (M,) and support (M, E) with M={M}, E={E}, got "
                         f"{tuple(structure.group.shape)}, {tuple(structure.support.shape)}")
    vals = _values(ev, dt)
    backward_passes = 0
    if jacobian is None:
        support = structure.support.to(dev)
        gid = structure.group.to(dev)
        groups = [(gid == g).nonzero().squeeze(1) for g in torch.unique(gid).tolist()]
        where = _block_map(ev, groups, M)

    def jacobian_rows(ev, vals, xa, index, ok=None):
        # (rows ok (None: all), M, D) at the evaluated point xa: the per-group passes go through
        # fn's graph there (all its rows); the callable evaluates the rows ok only
        if jacobian is None:
            Jg = back(_jacobian(vals, ev.blocks, xa, groups, where, support))
            return Jg if ok is None else Jg[ok]
        if ok is not None:
            xa, index = xa[ok], index[ok]
        return back(_checked_jacobian(jacobian(xa, index), xa.shape[0], M, E, dt))

    passes = 1 if jacobian is not None else len(groups)
    t1 = time.perf_counter()
    J = jacobian_rows(ev, vals, xa, all_idx)
    timer["backward_s"] += time.perf_counter() - t1
    backward_passes += passes
    V = vals.detach().clone()  # raw values at the current x of every problem
    J = J.clone()  # the solver's own (fixed shape: updated in place)

    lam = torch.zeros(B, me, dtype=dt, device=dev)
    kap = torch.zeros(B, mi, dtype=dt, device=dev)
    mu = torch.full((B,), float(cfg.mu0), dtype=dt, device=dev)
    viol = max_violation(*al.split(V)[1:])
    prev_viol = viol.clone()
    prev_cost = al.split(V)[0].square().sum(1)

    done = torch.zeros(B, dtype=torch.bool, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    pruned = torch.zeros(B, dtype=torch.bool, device=dev)
    inner_active = torch.zeros(B, dtype=torch.bool, device=dev)
    iterations = torch.zeros(B, dtype=torch.long, device=dev)
    outer_done = torch.zeros(B, dtype=torch.long, device=dev)
    damping = torch.full((B,), float(cfg.damping0), dtype=dt, device=dev)
    nu = torch.full((B,), 2.0, dtype=dt, device=dev)
    S = torch.zeros(B, D, D, dtype=dt, device=dev)  # secant estimate of sum_i R_i Hess(R_i), scaled coords
    secant_on = torch.zeros(B, dtype=torch.bool, device=dev)
    prune = {int(k): int(keep) for k, keep in cfg.prune}
    evaluations = B
    history = []

    def feasible_now(acc_rows, V, converged, done, inner_active, pruned, others=0):
        # stop_when_feasible / enough_feasible after accepted steps (a mask of the rows given; ``others``: the
        # problems converged outside them)
        _, h_a, g_a = al.split(V)
        now = acc_rows & (max_violation(h_a, g_a) <= cfg.violation_tol)
        converged.logical_or_(now)
        done.logical_or_(now)
        inner_active.logical_and_(~now)
        if cfg.enough_feasible:
            rest = ~done & (converged.sum() + others >= cfg.enough_feasible)
            pruned.logical_or_(rest)
            done.logical_or_(rest)
            inner_active.logical_and_(~rest)

    full = {"x": x, "V": V, "J": J, "S": S, "secant_on": secant_on, "damping": damping, "nu": nu,
            "inner_active": inner_active, "done": done, "converged": converged, "pruned": pruned,
            "iterations": iterations, "lam": lam, "kap": kap, "mu": mu, "scale": scale}

    class Rows:
        """The fixed-shape steps' batch: the problems not done at the start of an outer iteration, in buffers of
        their own (a CUDA graph reads and writes these addresses), gathered from the solver's state and scattered
        back; a new batch (and graph) where fewer problems are left than the batch holds, so that pruned and
        converged problems cost no evaluation."""

        STATE = ("x", "V", "J", "S", "secant_on", "damping", "nu", "inner_active", "done", "converged", "pruned",
                 "iterations")
        INPUTS = ("lam", "kap", "mu", "scale")

        def __init__(self, rows):
            self.rows = rows
            self.t = {k: full[k][rows].clone() for k in self.STATE + self.INPUTS}
            self.others = converged.sum() - converged[rows].sum()  # converged problems outside the batch
            self.evaluated = torch.zeros((), dtype=torch.long, device=dev)  # rows that were active, summed
            self.graph = _StepGraph(self.step, [self.t[k] for k in self.STATE] + [self.evaluated],
                                    inputs=[self.t[k] for k in self.INPUTS] + [self.others]) if cuda_graph else None

        def gather(self):
            for k in self.STATE + self.INPUTS:
                self.t[k].copy_(full[k][self.rows])
            self.others.copy_(converged.sum() - converged[self.rows].sum())

        def scatter(self):
            for k in self.STATE:
                full[k][self.rows] = self.t[k]

        def step(self):
            # one trial step of every row of the batch, in place and with masks: no step waits for the device
            t = self.t
            x, V, J, S, secant_on, damping, nu = (t[k] for k in ("x", "V", "J", "S", "secant_on", "damping", "nu"))
            lam, kap, mu, scale = (t[k] for k in self.INPUTS)
            act = t["inner_active"].clone()
            with torch.no_grad():
                tr = _lm_step(cfg, al, V, J, lam, kap, mu, scale, damping, S, secant_on)
                x_trial = x + torch.where(act[:, None], tr.step, torch.zeros_like(tr.step))
                xa = leaf(x_trial)
            with evaluating():
                ev = fn(xa, self.rows)
            vals = _values(ev, dt)
            with torch.no_grad():
                R_new, dR_new = al.residual(vals.detach(), lam, kap, mu)
                merit_new = R_new.square().sum(1)
                actual = tr.merit - merit_new
                ok = act & torch.isfinite(merit_new) & (actual > 0) & (tr.predicted > 0)
                rho = actual / tr.predicted.clamp_min(1e-300)
            Jn = jacobian_rows(ev, vals, xa, self.rows)  # every row: which are accepted is not known on the host
            with torch.no_grad():
                okc = ok[:, None]
                if cfg.secant:
                    Jr_new = Jn * dR_new[:, :, None] * scale[:, None, :]
                    S_new = _secant_update(S, Jr_new, tr.Jr, R_new[:, :, None], tr.dz, tr.grad)
                    S.copy_(torch.where(ok[:, None, None], S_new, S))
                    better = (tr.pred_aug - actual).abs() < (tr.pred_gn - actual).abs()
                    secant_on.copy_(torch.where(ok, better, secant_on))
                x.copy_(torch.where(okc, x_trial, x))
                V.copy_(torch.where(okc, vals.detach(), V))
                J.copy_(torch.where(ok[:, None, None], Jn, J))
                rej = act & ~ok
                damping.copy_(torch.where(ok, damping * _gain(rho), torch.where(rej, damping * nu, damping)))
                nu.copy_(torch.where(ok, torch.full_like(nu, 2.0), torch.where(rej, nu * 2, nu)))
                t["inner_active"].logical_and_(~(act & _inner_stop(cfg, tr, ok, actual, damping)))
                if cfg.stop_when_feasible:
                    feasible_now(ok, V, t["converged"], t["done"], t["inner_active"], t["pruned"], self.others)
                t["iterations"].add_(act.long())
                self.evaluated.add_(act.sum())

        def close(self):
            if self.graph is not None:
                self.graph.close()

    batches = []  # every batch made (their evaluation counts), the last one in use

    def evaluated_rows():
        return evaluations + sum(int(b.evaluated) for b in batches)

    def report(k, i, rows, V=V, x=x, index=None):
        # the progress callback: the best of the rows that were active in this step (rows of V and x; their
        # problem indices ``index[rows]``)
        with torch.no_grad():
            c_a, h_a, g_a = al.split(V[rows])
            v_a, cost_a = max_violation(h_a, g_a), c_a.square().sum(1)
            best = rank_problems(v_a, cost_a, cfg.violation_tol)[0]
        problem = rows[best] if index is None else index[rows[best]]
        progress({"outer": k, "inner": i, "active": int(rows.numel()), "best_violation": float(v_a[best]),
                  "best_cost": float(cost_a[best]), "evaluations": evaluated_rows(),
                  "x_best": x[rows[best]].detach().clone(), "problem": int(problem)})

    try:
        for k in range(cfg.outer_iterations):
            active = ~done
            if not bool(active.any()):
                break
            inner_active.copy_(active)
            # the damping is carried over between outer iterations (it has learnt the scale of the
            # curvature the model misses), within bounds
            damping[active] = damping[active].clamp(cfg.damping0, cfg.damping_restart)
            nu[active] = 2.0
            if fixed_shape:
                live = active.nonzero().squeeze(1)
                if batches and batches[-1].rows.numel() == live.numel():  # the same problems (none revives)
                    batches[-1].gather()
                else:
                    if batches:
                        batches[-1].close()
                    batches.append(Rows(live))
                batch = batches[-1]
            for i in range(cfg.inner_iterations) if fixed_shape else ():
                b_act = batch.t["inner_active"]
                rows = b_act.nonzero().squeeze(1) if progress is not None else None
                if rows is not None and rows.numel() == 0 or rows is None and not bool(b_act.any()):
                    break
                t1 = time.perf_counter()
                if batch.graph is not None:
                    if batch.graph() and on_replay is not None:
                        on_replay()
                else:
                    batch.step()
                timer["step_s"] += time.perf_counter() - t1
                backward_passes += passes
                if progress is not None:
                    report(k, i, rows, batch.t["V"], batch.t["x"], batch.rows)
            if fixed_shape:
                batch.scatter()
            for i in range(cfg.inner_iterations) if not fixed_shape else ():
                idx = inner_active.nonzero().squeeze(1)
                if idx.numel() == 0:
                    break
                with torch.no_grad():
                    tr = _lm_step(cfg, al, V[idx], J[idx], lam[idx], kap[idx], mu[idx], scale[idx], damping[idx],
                                  S[idx], secant_on[idx])
                x_trial = x[idx] + tr.step
                xa = leaf(x_trial)
                t1 = time.perf_counter()
                with evaluating():
                    ev = fn(xa, idx)
                timer["forward_s"] += time.perf_counter() - t1
                vals = _values(ev, dt)
                evaluations += int(idx.numel())
                iterations[idx] += 1
                with torch.no_grad():
                    R_new, dR_new = al.residual(vals.detach(), lam[idx], kap[idx], mu[idx])
                    merit_new = R_new.square().sum(1)
                    actual = tr.merit - merit_new
                    ok = torch.isfinite(merit_new) & (actual > 0) & (tr.predicted > 0)
                    rho = actual / tr.predicted.clamp_min(1e-300)
                t1 = time.perf_counter()
                Jn = jacobian_rows(ev, vals, xa, idx, ok) if bool(ok.any()) else None  # (accepted rows, M, D)
                timer["backward_s"] += time.perf_counter() - t1
                if Jn is not None:
                    backward_passes += passes
                with torch.no_grad():
                    acc = idx[ok]
                    if acc.numel():
                        if cfg.secant:
                            # the secant update of S, and the choice of model for the next step: the one that
                            # predicted this step's actual decrease better
                            Jr_new = Jn * dR_new[ok][:, :, None] * scale[acc][:, None, :]
                            S[acc] = _secant_update(S[acc], Jr_new, tr.Jr[ok], R_new[ok][:, :, None], tr.dz[ok],
                                                    tr.grad[ok])
                            err_gn = (tr.pred_gn[ok] - actual[ok]).abs()
                            err_aug = (tr.pred_aug[ok] - actual[ok]).abs()
                            secant_on[acc] = err_aug < err_gn
                        x[acc] = x_trial[ok]
                        V[acc] = vals.detach()[ok]
                        J[acc] = Jn
                        damping[acc] = damping[acc] * _gain(rho[ok])
                        nu[acc] = 2.0
                    rej = idx[~ok]
                    if rej.numel():
                        damping[rej] = damping[rej] * nu[rej]
                        nu[rej] = nu[rej] * 2
                    inner_active[idx[_inner_stop(cfg, tr, ok, actual, damping[idx])]] = False
                    if cfg.stop_when_feasible and acc.numel():
                        # feasible now: done, without waiting for the end of the outer iteration
                        mask = torch.zeros(B, dtype=torch.bool, device=dev)
                        mask[acc] = True
                        feasible_now(mask, V, converged, done, inner_active, pruned)
                if progress is not None:
                    report(k, i, idx)

            idx = (active & ~done).nonzero().squeeze(1)
            with torch.no_grad():
                c, h, g = al.split(V[idx])
                v = max_violation(h, g)
                cost = c.square().sum(1)
                if me:
                    lam[idx] = lam[idx] + mu[idx, None] * h
                if mi:
                    kap[idx] = (kap[idx] + mu[idx, None] * g).clamp_min(0)
                grow = (v > cfg.violation_shrink * prev_viol[idx]) & (v > cfg.violation_tol)
                mu[idx] = torch.where(grow, (mu[idx] * cfg.mu_growth).clamp_max(cfg.mu_max), mu[idx])
                feas = v <= cfg.violation_tol
                small = (cost - prev_cost[idx]).abs() <= cfg.cost_rtol * (cost.abs() + prev_cost[idx].abs() + 1e-300)
                stop = feas & (small | cfg.stop_when_feasible)
                converged[idx[stop]] = True
                done[idx[stop]] = True
                prev_viol[idx], prev_cost[idx], viol[idx] = v, cost, v
                outer_done[idx] += 1
                if cfg.enough_feasible and int(converged.sum()) >= cfg.enough_feasible:
                    rest = ~done
                    pruned[rest] = True
                    done[rest] = True
                if (k + 1) in prune:
                    live = (~pruned & ~converged).nonzero().squeeze(1)
                    allc = al.split(V)[0].square().sum(1)
                    order = live[rank_problems(viol[live], allc[live], cfg.violation_tol)]
                    drop = order[prune[k + 1]:]
                    pruned[drop] = True
                    done[drop] = True
            history.append({"outer": k, "active": int(idx.numel()), "best_violation": float(viol.min()),
                            "mu_max": float(mu.max()), "evaluations": evaluated_rows(),
                            "seconds": time.perf_counter() - t_start})
    finally:
        if batches:
            batches[-1].close()

    c, h, g = al.split(V)
    viol = max_violation(h, g)
    total = time.perf_counter() - t_start
    timing = {"forward_s": timer["forward_s"], "backward_s": timer["backward_s"],
              "solver_s": total - timer["forward_s"] - timer["backward_s"] - timer["step_s"]}
    if fixed_shape:
        # a fixed-shape step's evaluation, Jacobian and bookkeeping are one launch sequence (one replay): timed whole
        timing["step_s"] = timer["step_s"]
    if cuda_graph:
        graphs = [b.graph for b in batches]
        timing.update(graph_replays=sum(g.replays for g in graphs), graph_captures=sum(g.replays > 0 for g in graphs),
                      graph_batches=len(graphs),
                      graph_fallback=next((g.failed for g in graphs if g.failed is not None), None))
    return SolveResult(x=x, cost=c.square().sum(1), violation=viol, eq=h.clone(), ineq=g.clone(),
                       iterations=iterations, outer=outer_done, feasible=viol <= cfg.violation_tol,
                       converged=converged, pruned=pruned, lam=lam, kap=kap, mu=mu,
                       seconds=total, evaluations=evaluated_rows(), backward_passes=backward_passes,
                       history=history, timing=timing)
