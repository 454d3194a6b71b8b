"""The batched augmented-Lagrangian solver on analytic problems with closed-form solutions.

Every test solves a whole batch of different problems at once and compares each
problem's solution (and multipliers) with its closed form.
"""

from __future__ import annotations

import pytest
import torch

from warp_sdf.planning.solver import Evaluation, SolverConfig, Structure, max_violation, rank_problems, solve


def _circle(p):
    """min |x - p|^2 s.t. |x|^2 = 1: x* = p / |p|, lam* = |p| - 1 (for h = |x|^2 - 1)."""

    def fn(x, idx):
        return Evaluation(cost=x - p[idx], eq=(x.square().sum(1) - 1)[:, None], ineq=x[:, :0])

    return fn


def _qp(a, w, b):
    """min 1/2 |x - a|^2 s.t. w.x <= b: x* = a - s w, s = max(0, w.a - b) / |w|^2 = kap*."""

    def fn(x, idx):
        return Evaluation(cost=(x - a[idx]) / 2 ** 0.5, eq=x[:, :0], ineq=((w[idx] * x).sum(1) - b[idx])[:, None])

    return fn


def test_projection_onto_circle_batch():
    g = torch.Generator().manual_seed(1)
    B = 12
    p = torch.randn(B, 2, generator=g, dtype=torch.float64) * 2
    p[0] = torch.tensor([0.3, -0.2], dtype=torch.float64)  # inside the circle: lam* < 0
    x0 = torch.randn(B, 2, generator=g, dtype=torch.float64)
    x0 = torch.where((x0 * p).sum(1, keepdim=True) < 0, -x0, x0)  # same half-plane as p (else the saddle can attract)
    res = solve(_circle(p), x0, SolverConfig(outer_iterations=15))
    x_ref = p / p.norm(dim=1, keepdim=True)
    torch.testing.assert_close(res.x, x_ref, atol=2e-5, rtol=0)
    torch.testing.assert_close(res.lam[:, 0], p.norm(dim=1) - 1, atol=1e-3, rtol=0)
    assert bool(res.feasible.all())
    assert float(res.violation.max()) <= 1e-6
    torch.testing.assert_close(res.cost, (x_ref - p).square().sum(1), atol=1e-4, rtol=0)


def test_qp_with_inequality_batch():
    g = torch.Generator().manual_seed(2)
    B, D = 16, 5
    a = torch.randn(B, D, generator=g, dtype=torch.float64)
    w = torch.randn(B, D, generator=g, dtype=torch.float64)
    b = torch.randn(B, generator=g, dtype=torch.float64) * 0.5
    s = ((w * a).sum(1) - b).clamp_min(0) / w.square().sum(1)
    assert 3 <= int((s > 0).sum()) <= B - 3  # both active and inactive constraints in the batch
    res = solve(_qp(a, w, b), torch.zeros(B, D, dtype=torch.float64), SolverConfig())
    torch.testing.assert_close(res.x, a - s[:, None] * w, atol=1e-5, rtol=0)
    torch.testing.assert_close(res.kap[:, 0], s, atol=5e-4, rtol=0)
    assert bool(res.feasible.all())
    # an inactive constraint: solved in the first inner loops (Gauss-Newton is exact on a quadratic);
    # convergence is declared once the cost stopped changing between two outer iterations
    assert int(res.outer[s == 0].max()) <= 3 < int(res.outer[s > 0].max())


def test_batch_equals_one_by_one():
    g = torch.Generator().manual_seed(3)
    B, D = 6, 4
    a = torch.randn(B, D, generator=g, dtype=torch.float64)
    w = torch.randn(B, D, generator=g, dtype=torch.float64)
    b = torch.randn(B, generator=g, dtype=torch.float64) * 0.5
    x0 = torch.randn(B, D, generator=g, dtype=torch.float64)
    cfg = SolverConfig()
    batch = solve(_qp(a, w, b), x0, cfg)
    for i in range(B):
        one = solve(_qp(a[i:i + 1], w[i:i + 1], b[i:i + 1]), x0[i:i + 1], cfg)
        torch.testing.assert_close(batch.x[i], one.x[0], atol=1e-9, rtol=0)
        assert int(batch.iterations[i]) == int(one.iterations[0])


def test_converged_problems_stop_changing():
    """A problem that starts at its solution stops after one outer iteration; the others run on."""
    g = torch.Generator().manual_seed(4)
    B, D = 5, 3
    a = torch.randn(B, D, generator=g, dtype=torch.float64)
    w = torch.randn(B, D, generator=g, dtype=torch.float64)
    b = (w * a).sum(1) + 1.0  # every constraint inactive at a
    b[1:] = (w[1:] * a[1:]).sum(1) - 1.0  # active for problems 1..4
    x0 = torch.randn(B, D, generator=g, dtype=torch.float64)
    x0[0] = a[0]
    seen = []
    res = solve(_qp(a, w, b), x0, SolverConfig(), progress=lambda info: seen.append(info["active"]))
    torch.testing.assert_close(res.x[0], a[0], atol=0, rtol=0)  # never moved
    assert int(res.outer[0]) == 1 and int(res.outer[1:].min()) > 1
    assert bool(res.converged[0])
    assert max(seen) == B and min(seen) < B  # later steps evaluated fewer rows


def test_pruning_keeps_the_best():
    g = torch.Generator().manual_seed(5)
    B = 8
    p = torch.randn(B, 2, generator=g, dtype=torch.float64) * 2
    x0 = p / p.norm(dim=1, keepdim=True) + 0.3 * torch.randn(B, 2, generator=g, dtype=torch.float64)
    cfg = SolverConfig(prune=((1, 3),), stop_when_feasible=False)
    res = solve(_circle(p), x0, cfg)
    assert int((~res.pruned).sum()) == 3
    assert int(res.outer[res.pruned].max()) == 1
    # the survivors are solved
    keep = ~res.pruned
    torch.testing.assert_close(res.x[keep], (p / p.norm(dim=1, keepdim=True))[keep], atol=2e-5, rtol=0)


def _chain(n, target):
    """A trajectory-like problem: min sum_t |x_t - x_{t-1}|^2 s.t. x_0 = 0 ... fixed start 0,
    x_n = target (eq), |x_t - x_{t-1}| <= 0.4 (ineq, per step). Straight line at equal steps."""

    def fn(x, idx):
        prev = torch.cat([torch.zeros_like(x[:, :1]), x[:, :-1]], 1)
        d = x - prev
        return Evaluation(cost=d, eq=(x[:, -1:] - target[idx, None]), ineq=d.abs() - 0.4)

    # residuals: n cost (step t depends on t-1, t), 1 eq (x_n), n ineq (t-1, t)
    M = 2 * n + 1
    support = torch.zeros(M, n, dtype=torch.bool)
    group = torch.zeros(M, dtype=torch.long)
    for t in range(n):
        for base, gbase in ((0, 0), (n + 1, 3)):
            support[base + t, t] = True
            if t:
                support[base + t, t - 1] = True
            group[base + t] = gbase + t % 2
    support[n, n - 1] = True
    group[n] = 2
    return fn, Structure(group, support)


def test_structured_jacobian_matches_dense():
    n = 10
    target = torch.tensor([1.0, 2.0, -3.0], dtype=torch.float64)
    fn, structure = _chain(n, target)
    x0 = torch.zeros(3, n, dtype=torch.float64)
    cfg = SolverConfig()
    sparse = solve(fn, x0, cfg, structure=structure)
    dense = solve(fn, x0, cfg)
    ref = target[:, None] * torch.arange(1, n + 1, dtype=torch.float64) / n
    torch.testing.assert_close(sparse.x, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(sparse.x, dense.x, atol=1e-8, rtol=0)
    assert sparse.backward_passes * 4 < dense.backward_passes  # 5 groups instead of 21 residuals


def _row_jacobian(fn):
    """A ``jacobian`` callable for ``fn``: the exact Jacobian of each row's stacked values (autograd, row by row)."""

    def jacobian(x, idx):
        with torch.enable_grad():
            return torch.stack([torch.autograd.functional.jacobian(lambda xi: fn(xi[None], i[None]).stacked()[0], xi)
                                for xi, i in zip(x, idx)])

    return jacobian


def test_jacobian_callable_gives_the_iterates_of_the_backward_passes():
    """With the problem's own Jacobian the iterates are those of the per-group backward passes; the
    trial evaluations build no graph, and the Jacobian is asked once per accepted step, for the
    accepted rows only."""
    n = 8
    g = torch.Generator().manual_seed(6)
    target = torch.randn(4, generator=g, dtype=torch.float64) * 2
    fn, structure = _chain(n, target)
    x0 = 0.1 * torch.randn(4, n, generator=g, dtype=torch.float64)
    cfg = SolverConfig(outer_iterations=6)
    grad_on, asked = [], []

    def traced(x, idx):
        grad_on.append(torch.is_grad_enabled())
        return fn(x, idx)

    def jacobian(x, idx):
        asked.append(idx.clone())
        return _row_jacobian(fn)(x, idx)

    ref = solve(fn, x0, cfg, structure=structure)
    res = solve(traced, x0, cfg, structure=structure, jacobian=jacobian)
    torch.testing.assert_close(res.x, ref.x, atol=1e-12, rtol=0)
    torch.testing.assert_close(res.violation, ref.violation, atol=1e-12, rtol=0)
    torch.testing.assert_close(res.cost, ref.cost, atol=1e-12, rtol=0)
    assert torch.equal(res.iterations, ref.iterations)
    assert not any(grad_on)
    assert res.backward_passes == len(asked) and ref.backward_passes == 5 * len(asked)  # 5 groups per Jacobian
    assert asked[0].tolist() == list(range(4))
    # accepted rows only: fewer rows than the trial points the problem was evaluated at
    assert sum(len(a) for a in asked) < res.evaluations


def test_jacobian_callable_of_the_wrong_shape_raises():
    fn, structure = _chain(4, torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="jacobian callable must return"):
        solve(fn, torch.zeros(2, 4, dtype=torch.float64), jacobian=lambda x, idx: torch.zeros(x.shape[0], 3, 4))


def test_infeasible_problem_reports_its_violation():
    """|x|^2 = 1 and x_0 >= 2 cannot both hold: not feasible, violation stays near its least value."""

    def fn(x, idx):
        return Evaluation(cost=x * 0.0, eq=(x.square().sum(1) - 1)[:, None], ineq=(2.0 - x[:, :1]))

    res = solve(fn, torch.tensor([[1.5, 0.5], [0.5, -0.5]], dtype=torch.float64), SolverConfig(outer_iterations=6))
    assert not bool(res.feasible.any())
    # no point has a max violation below 0.697 (|x0^2 - 1| = 2 - x0 at x0 = (sqrt(13) - 1) / 2, x1 = 0);
    # the AL ends near a compromise of the two (its multipliers grow without bound)
    assert 0.69 <= float(res.violation.min()) <= 1.0
    x = res.x
    again = torch.maximum((x.square().sum(1) - 1).abs(), (2.0 - x[:, 0]).clamp_min(0))
    torch.testing.assert_close(res.violation, again, atol=1e-12, rtol=0)
    assert torch.isfinite(res.x).all()


def test_rank_and_violation_helpers():
    eq = torch.tensor([[0.0, -0.3], [0.01, 0.0], [0.0, 0.0]])
    ineq = torch.tensor([[-1.0], [0.2], [0.05]])
    torch.testing.assert_close(max_violation(eq, ineq), torch.tensor([0.3, 0.2, 0.05]))
    order = rank_problems(torch.tensor([0.3, 0.0, 0.0, 0.1]), torch.tensor([1.0, 5.0, 2.0, 0.0]), tol=1e-3)
    assert order.tolist() == [2, 1, 3, 0]


def test_bad_evaluation_shapes_raise():
    def fn(x, idx):
        return Evaluation(cost=x.sum(1), eq=x[:, :0], ineq=x[:, :0])

    with pytest.raises(ValueError, match="cost"):
        solve(fn, torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="x0"):
        solve(fn, torch.zeros(2, dtype=torch.float64))


def _same_result(a, b, atol=1e-12):
    torch.testing.assert_close(a.x, b.x, atol=atol, rtol=0)
    torch.testing.assert_close(a.violation, b.violation, atol=atol, rtol=0)
    torch.testing.assert_close(a.lam, b.lam, atol=atol * 1e3, rtol=0)
    torch.testing.assert_close(a.kap, b.kap, atol=atol * 1e3, rtol=0)
    for name in ("iterations", "outer", "converged", "pruned", "feasible"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.evaluations == b.evaluations


@pytest.mark.parametrize("case", ["circle", "qp", "chain", "chain_jacobian", "feasible_stop"])
def test_fixed_shape_steps_give_the_iterates_of_the_gathered_ones(case):
    """fixed_shape (every row evaluated at every step, the state updated with masks: what a CUDA graph replays)
    gives the iterates of the default, which evaluates the active rows only: the same masks, counts and
    points, with rows that start solved, pruning, and stopping when enough are feasible."""
    g = torch.Generator().manual_seed(7)
    kw = {}
    if case == "circle":
        B = 8
        p = torch.randn(B, 2, generator=g, dtype=torch.float64) * 2
        x0 = p / p.norm(dim=1, keepdim=True) + 0.3 * torch.randn(B, 2, generator=g, dtype=torch.float64)
        x0[0] = p[0] / p[0].norm()  # starts solved
        fn, cfg = _circle(p), SolverConfig(prune=((2, 5),), outer_iterations=8)
    elif case == "qp":
        B, D = 10, 4
        a, w = (torch.randn(B, D, generator=g, dtype=torch.float64) for _ in range(2))
        b = torch.randn(B, generator=g, dtype=torch.float64) * 0.5
        fn, x0, cfg = _qp(a, w, b), torch.randn(B, D, generator=g, dtype=torch.float64), SolverConfig()
    else:
        n = 8
        target = torch.randn(5, generator=g, dtype=torch.float64) * 2
        fn, kw["structure"] = _chain(n, target)
        x0 = 0.1 * torch.randn(5, n, generator=g, dtype=torch.float64)
        x0[1] = target[1] * torch.arange(1, n + 1, dtype=torch.float64) / n  # starts solved
        cfg = SolverConfig(outer_iterations=6)
        if case == "chain_jacobian":
            kw["jacobian"] = _row_jacobian(fn)
        if case == "feasible_stop":
            cfg = SolverConfig(outer_iterations=6, stop_when_feasible=True, violation_tol=1e-3, enough_feasible=2)
    seen = {True: [], False: []}
    ref = solve(fn, x0, cfg, progress=lambda i: seen[False].append((i["active"], i["problem"])), **kw)
    res = solve(fn, x0, cfg, fixed_shape=True, progress=lambda i: seen[True].append((i["active"], i["problem"])), **kw)
    _same_result(res, ref)
    assert seen[True] == seen[False]
    if case == "feasible_stop":
        assert int(ref.converged.sum()) == 2 and bool(ref.pruned.any())


def test_fixed_shape_steps_evaluate_the_problems_left_at_each_outer_iteration():
    """The fixed-shape steps hand fn the same rows at every step of an outer iteration: the problems not done when it
    began (a problem solved early drops out at the next one, not within it), in order; the count of evaluations stays
    that of the active rows."""
    g = torch.Generator().manual_seed(4)
    B, D = 5, 3
    a = torch.randn(B, D, generator=g, dtype=torch.float64)
    w = torch.randn(B, D, generator=g, dtype=torch.float64)
    b = (w * a).sum(1) + 1.0
    b[1:] = (w[1:] * a[1:]).sum(1) - 1.0  # problem 0's constraint inactive at its minimum, the others' active
    x0 = torch.randn(B, D, generator=g, dtype=torch.float64)
    x0[0] = a[0]  # starts solved: converged after the first outer iteration
    seen = []
    inner = _qp(a, w, b)

    def fn(x, idx):
        seen.append(idx.tolist())
        assert x.shape[0] == idx.numel()
        return inner(x, idx)

    res = solve(fn, x0, SolverConfig(), fixed_shape=True)
    steps = seen[1:]  # after the first evaluation at x0
    assert steps[0] == list(range(B)) and 0 not in steps[-1]
    assert all(set(b) <= set(a) for a, b in zip(steps, steps[1:]))  # batches only shrink
    assert all(b == sorted(b) for b in steps)
    assert res.evaluations < B * len(steps) + B


def test_cuda_graph_needs_a_cuda_device():
    with pytest.raises(ValueError, match="cuda_graph needs x0 on a CUDA device"):
        solve(_circle(torch.ones(2, 2, dtype=torch.float64)), torch.zeros(2, 2, dtype=torch.float64), cuda_graph=True)
