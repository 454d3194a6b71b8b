"""Can one shooting step of the push planner run as a CUDA graph? A probe for issue 14 (plan < 2 s on a GPU).

    python3 scripts/cuda_graph_probe.py [--model rigid_pose] [--restarts 4] [--steps 30] [--repeats 20] [--json OUT]
        [--part shoot|jacobian|both]

One step of ``warp_sdf.planning.push.shoot_push`` on a synthetic scene (a box, a pusher, a goal square on the
model's grid): the pusher SDF rendered along the path (``ws.transform``), the model's open-loop execution over
``--steps`` steps, H_coll of every step and H_g of the last, and the backward pass into the path. On the GPU
this is a chain of some thousands of small launches (torch and Warp), which is what bounds the planner there.
The probe times it eagerly, then captures it with ``torch.cuda.graph`` (Warp launches go on torch's current
stream, so they are recorded with the torch kernels) and times the replays, and checks that a replay gives
the eager gradient. On a CPU it times the eager step only (there is no CUDA graph to try).

``--part jacobian``: the planner's one-pass Jacobian (``TrajectoryProblem._jacobian_rows``, every term of
problem (2) on its replicas, forward and backward) at all 16 rows of the two-push node of a generated L-shape
scene, eager against a replay (the solver's other half of its time on a GPU).

Prints a table and writes JSON: eager and replay ms per step, the speed-up, the gradient agreement, or the
error that stopped the capture (that is the answer too: what would have to change).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch

import warp_sdf as ws


def build(model: str, device: str, restarts: int, steps: int):
    from warp_sdf.planning.commands import load_model

    dyn = load_model(model, device)
    g = dyn.grid
    gen = torch.Generator().manual_seed(0)
    phi_o = ws.sdf_box(g, half_extents=(0.04, 0.03)).to(device)
    phi_p = ws.sdf_sphere(g, radius=0.015).to(device)
    goal = ws.transform(ws.sdf_box(g, half_extents=(0.08, 0.08)), g, torch.tensor([[0.2, 0.0, 0.0]])).to(device)[0]
    q0 = torch.tensor([[0.0, 0.0, 0.2]]).expand(restarts, 3).contiguous().to(device)
    start = ws.transform(phi_o, g, q0, validate=False).detach()
    p0 = torch.tensor([-0.07, 0.0]).expand(restarts, 1, 2).to(device)
    ramp = torch.linspace(0.0, 0.012 * steps, steps)[None, :, None] * torch.tensor([1.0, 0.0])
    off0 = (ramp + 0.002 * torch.randn(restarts, steps, 2, generator=gen)).to(device)
    a = 4.0 / min(g.spacing)

    def loss_of(off):
        path = torch.cat([p0, p0 + off], 1)
        q = torch.cat([path, torch.zeros_like(path[..., :1])], -1)
        pushers = ws.transform(phi_p, g, q.contiguous(), validate=False)
        phi, phis = start, []
        for t in range(1, steps + 1):
            phi = dyn(phi, pushers[:, t - 1], pushers[:, t])
            phis.append(phi)
        coll = torch.relu(ws.collision(torch.stack(phis, 1), pushers[:, 1:], g, sharpness=a) - 1e-5).sum(1)
        return (ws.goal(phi, goal, g, sharpness=a) + coll).sum()

    return dyn, off0, loss_of


def eager_step(loss_of, off):
    off.grad = None
    loss = loss_of(off)
    loss.backward()
    return loss.detach(), off.grad.detach().clone()


def build_jacobian(model: str, device: str):
    from warp_sdf.planning.commands import load_model
    from warp_sdf.planning.pipeline import config_for
    from warp_sdf.planning.push import build_push_problem
    from warp_sdf.planning.scenes import sample_push_scene

    dyn = load_model(model, device)
    cfg = config_for(dyn)
    spec = build_push_problem(sample_push_scene(11, 1, kind="l_shape"), dyn, 2, cfg, device=device)
    prob = spec.problem
    xe = prob.expand(spec.x0.to(device=device, dtype=torch.float64)).detach()
    index = torch.arange(xe.shape[0], device=device)
    return dyn, prob, xe, index


def probe_jacobian(args, sync) -> dict:
    dyn, prob, xe, index = build_jacobian(args.model, args.device)
    J_e = prob._jacobian_rows(xe, index)  # compiles the kernels
    out = {"part": "jacobian", "model": dyn.describe(), "device": args.device, "rows": int(xe.shape[0]),
           "shape": list(J_e.shape), "eager_ms": timed(lambda: prob._jacobian_rows(xe, index), args.repeats, sync)}
    if args.device.startswith("cuda"):
        out["card"] = torch.cuda.get_device_name()
        try:
            x_s, i_s = xe.clone(), index.clone()
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(2):
                    prob._jacobian_rows(x_s, i_s)
            torch.cuda.current_stream().wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                J_s = prob._jacobian_rows(x_s, i_s)
            x_s.copy_(xe + 1e-4)  # a replay reads its inputs from the static buffers
            graph.replay()
            sync()
            J_e2 = prob._jacobian_rows(xe + 1e-4, index)
            out["replay_ms"] = timed(graph.replay, args.repeats, sync)
            out["speedup"] = out["eager_ms"] / out["replay_ms"]
            out["jac_rel_err"] = float((J_s - J_e2).norm() / J_e2.norm().clamp_min(1e-30))
        except Exception as e:
            out["capture_error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
    return out


def timed(fn, repeats, sync):
    ts = []
    for _ in range(repeats):
        sync()
        t = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t)
    return min(ts) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="rigid_pose")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--restarts", type=int, default=4)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", default=None)
    ap.add_argument("--part", default="shoot", choices=["shoot", "jacobian", "both"])
    args = ap.parse_args(argv)
    cuda = args.device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    results = []
    if args.part in ("shoot", "both"):
        results.append(probe_shoot(args, cuda, sync))
    if args.part in ("jacobian", "both"):
        try:
            results.append(probe_jacobian(args, sync))
        except Exception as e:  # the shooting part's answer is kept
            results.append({"part": "jacobian", "model": args.model, "device": args.device, "eager_ms": float("nan"),
                            "error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"})
    print(f"{'part':<9} {'device':<6} {'model':<44} {'eager ms':>9} {'replay ms':>10} {'speed-up':>9} {'err':>9}")
    for out in results:
        err = out.get("grad_rel_err", out.get("jac_rel_err", float("nan")))
        print(f"{out['part']:<9} {out['device']:<6} {out['model'][:44]:<44} {out['eager_ms']:>9.1f} "
              f"{out.get('replay_ms', float('nan')):>10.2f} {out.get('speedup', float('nan')):>9.1f} {err:>9.1e}")
        if "capture_error" in out:
            print(f"{out['part']}: capture failed:", out["capture_error"], file=sys.stderr)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results if len(results) > 1 else results[0], f, indent=1)
    return 0


def probe_shoot(args, cuda, sync) -> dict:
    dyn, off0, loss_of = build(args.model, args.device, args.restarts, args.steps)
    off = off0.clone().requires_grad_(True)
    loss_e, grad_e = eager_step(loss_of, off)  # compiles the kernels
    out = {"part": "shoot", "model": dyn.describe(), "device": args.device, "restarts": args.restarts, "steps": args.steps,
           "eager_ms": timed(lambda: eager_step(loss_of, off), args.repeats, sync)}
    if cuda:
        out["card"] = torch.cuda.get_device_name()
        try:
            static = off0.clone().requires_grad_(True)
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):  # warm-up on a side stream, as torch's capture recipe asks
                for _ in range(3):
                    eager_step(loss_of, static)
            torch.cuda.current_stream().wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            static.grad = None
            with torch.cuda.graph(graph):
                loss_g = loss_of(static)
                loss_g.backward()
            graph.replay()
            sync()
            out["replay_ms"] = timed(graph.replay, args.repeats, sync)
            out["speedup"] = out["eager_ms"] / out["replay_ms"]
            out["loss_rel_err"] = float((loss_g - loss_e).abs() / loss_e.abs().clamp_min(1e-30))
            out["grad_rel_err"] = float((static.grad - grad_e).norm() / grad_e.norm().clamp_min(1e-30))
        except Exception as e:  # the probe's answer: what stops the capture
            out["capture_error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
    return out


if __name__ == "__main__":
    sys.exit(main())
