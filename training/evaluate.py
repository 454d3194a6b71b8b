"""``warp-sdf eval dynamics``: one-step prediction error on an evaluation dataset (paper Table 2).

For every sample (t-1, t) of the evaluation dataset that ``push_pairs`` keeps (object
and pusher wholly inside X_h; the rest are counted as skipped), the model predicts
the object's SDF at t on X_h and is compared with the rendered truth:

    rmse_mm(sample) = 1000 * sqrt(mean over the nodes of X_h of (phi1_t - F[...])^2)

reported as mean +- std over samples (the paper's numbers), median, and pooled
(``sqrt`` of the mean squared error over all samples and nodes), for contact steps
(the pusher touched the object during step t) and no-contact steps separately, for
each checkpoint and for the identity model ``phi1_t = phi1_{t-1}`` on the same samples.

Beside the SDF error, the rigid motion each prediction implies (``pose``): the SE(2) pose
whose rendering of the object fits the prediction best (Gauss-Newton from the pose at
t-1, :func:`warp_sdf.planning.problem.fit_se2`), compared with the true pose at t:
translation and rotation errors, and the *gains* ``sum(pred . true) / sum(true . true)``
of the predicted step against the true one (1: the model moves the object as far as the
simulator does, 0: the identity), for translation and rotation, on contact steps. A
planner that executes many steps open loop needs the gains near 1; the SDF error alone
hides a model that translates well but hardly turns the object.

With ``--open-loop K`` (``open_loop``), each model is also *executed open loop* over K
consecutive steps of one push, as the planner executes it (``planning.push.rollout_push``):
from the recorded pose at the window's first row, each step predicts from a clean
rendering of the model's own current pose and the recorded pusher positions, and the
pose fitted to the prediction is the next one. The final pose against Newton's:
translation and rotation errors, and the gains of the whole window's displacement. The
one-step numbers sample single steps; this is their sum as a planner sees it, where a
gain below 1 compounds instead of averaging out.

Without ``--checkpoint`` the shipped F_flow checkpoint is used
(:data:`SHIPPED_CHECKPOINT`). A dataset whose kind or grid does not match a
checkpoint is refused with a message naming both. The JSON holds no NaN (missing
numbers are null).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

import warp_sdf as ws

from warp_sdf.errors import UsageError
from warp_sdf.sim.storage import sha256_file
from warp_sdf.training import checkpoint as ckpt
from warp_sdf.training.data import grid_of, render_push_batch

__all__ = ["SHIPPED_CHECKPOINT", "EVALUATORS", "evaluate_dynamics", "add_arguments", "run"]

#: the F_flow checkpoint installed with the package (``warp-sdf eval dynamics`` without ``--checkpoint``)
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "dynamics_flow.pt"


def _stats(rmse_mm: np.ndarray, mse_sum: float) -> dict:
    n = int(rmse_mm.size)
    if n == 0:
        return {"count": 0, "rmse_mean_mm": None, "rmse_std_mm": None, "rmse_median_mm": None, "rmse_pooled_mm": None}
    return {"count": n, "rmse_mean_mm": float(rmse_mm.mean()), "rmse_std_mm": float(rmse_mm.std()),
            "rmse_median_mm": float(np.median(rmse_mm)), "rmse_pooled_mm": float(math.sqrt(mse_sum / n) * 1e3)}


def _row(rmse: np.ndarray, mse: np.ndarray, contact: np.ndarray) -> dict:
    return {"contact": _stats(rmse[contact], float(mse[contact].sum())),
            "no_contact": _stats(rmse[~contact], float(mse[~contact].sum())),
            "all": _stats(rmse, float(mse.sum()))}


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def _pose_step(pred: torch.Tensor, sdf_body: torch.Tensor, grid: ws.Grid, q_prev: torch.Tensor,
               iterations: int = 6) -> torch.Tensor:
    """``(B, 3)`` step ``(dx, dy, dtheta)`` from ``q_prev`` to the pose that best explains ``pred``."""
    from warp_sdf.planning.problem import fit_se2

    q, _ = fit_se2(sdf_body, grid, pred.to(sdf_body.dtype), q_prev.to(sdf_body.dtype), iterations)
    d = q - q_prev.to(q.dtype)
    return torch.cat([d[:, :2], _wrap(d[:, 2:])], 1)


def _pose_row(step_pred: np.ndarray, step_true: np.ndarray, contact: np.ndarray) -> dict:
    """Pose errors and gains of predicted steps against true ones, on contact steps."""
    p, t = step_pred[contact], step_true[contact]
    if not len(p):
        return {"count": 0}
    et = np.linalg.norm(p[:, :2] - t[:, :2], axis=1) * 1e3
    er = np.abs(np.arctan2(np.sin(p[:, 2] - t[:, 2]), np.cos(p[:, 2] - t[:, 2])))
    tt, tr = float((t[:, :2] ** 2).sum()), float((t[:, 2] ** 2).sum())
    return {"count": int(len(p)), "translation_error_mean_mm": float(et.mean()),
            "translation_error_median_mm": float(np.median(et)),
            "rotation_error_mean_rad": float(er.mean()), "rotation_error_median_rad": float(np.median(er)),
            "translation_gain": float((p[:, :2] * t[:, :2]).sum() / tt) if tt > 0 else None,
            "rotation_gain": float((p[:, 2] * t[:, 2]).sum() / tr) if tr > 0 else None,
            "true_rotation_mean_abs_rad": float(np.abs(t[:, 2]).mean())}


def _grid_desc(g: dict) -> str:
    return f"lo={list(g['lo'])} hi={list(g['hi'])} shape={list(g['shape'])}"


def _check_match(ck, ds, data_root) -> dict:
    from warp_sdf.training.dynamics import _grid_meta

    spec = ck.meta.get("model_spec") or {}
    if ds.kind != "push":
        raise UsageError(f"{data_root} is a {ds.kind!r} dataset, but {ck.path} is a dynamics ({spec.get('kind')}) "
                         "checkpoint that needs a push dataset")
    # the grid of the data it was trained on (a coarser model grid is resampled to it)
    want = (ck.meta.get("dataset") or {}).get("grid") or spec.get("grid")
    have = _grid_meta(grid_of(ds.config))
    same = want is not None and want["shape"] == have["shape"] and all(
        math.isclose(a, b, abs_tol=1e-9) for k in ("lo", "hi") for a, b in zip(want[k], have[k]))
    if not same:
        raise UsageError(f"grid mismatch: checkpoint {ck.path} was trained on X_h {_grid_desc(want) if want else '?'}, "
                         f"but dataset {data_root} has X_h {_grid_desc(have)}")
    return have


def open_loop_poses(model, model_grid: ws.Grid, raw: dict, data_grid: ws.Grid, device,
                    iterations: int = 4) -> torch.Tensor:
    """A model executed open loop along recorded pusher positions (see the module docstring).

    Args:
        model: a history-1 SDF model (``object_sdf`` / ``pusher_sdf`` inputs).
        model_grid: its grid (the body-frame SDFs are resampled to it, as the planner does).
        raw: ``push_pairs(history=K).read(...)``: windows of K + 1 rows of one push.
        data_grid: the dataset's X_h.
        device: where to run.
        iterations: Gauss-Newton steps of each pose fit.
    Returns:
        ``(B, K + 1, 3)`` float64 model poses, row 0 the recorded start.
    """
    from warp_sdf.planning.problem import fit_se2

    f64 = dict(device=device, dtype=torch.float64)
    phi_o = torch.as_tensor(raw["sdf_object"]).to(**f64)
    phi_p = torch.as_tensor(raw["sdf_pusher"]).to(**f64)
    if model_grid != data_grid:
        phi_o, phi_p = ws.resample(phi_o, data_grid, model_grid), ws.resample(phi_p, data_grid, model_grid)
    pxy = torch.as_tensor(raw["pusher_xy"]).to(**f64)
    q_p = torch.cat([pxy, torch.zeros_like(pxy[..., :1])], -1)  # (B, K + 1, 3)
    pushers = ws.transform(phi_p[:, None], model_grid, q_p)  # (B, K + 1, H, W)
    params = list(model.parameters())
    dtype = params[0].dtype if params else torch.float32
    q = torch.as_tensor(raw["object_pose"][:, 0]).to(**f64)
    out = [q]
    for t in range(1, pxy.shape[1]):
        obj = ws.transform(phi_o, model_grid, q)
        pred = model({"object_sdf": obj[:, None].to(dtype), "pusher_sdf": pushers[:, t - 1:t + 1].to(dtype)})
        q, _ = fit_se2(phi_o, model_grid, pred.to(phi_o.dtype), q, iterations)
        out.append(q)
    return torch.stack(out, 1)


def _open_loop_row(q_model: np.ndarray, q_true: np.ndarray) -> dict:
    """Final-pose errors and whole-window gains of open-loop executions ``(B, K + 1, 3)``."""
    p, t = q_model[:, -1] - q_model[:, 0], q_true[:, -1] - q_true[:, 0]
    p[:, 2], t[:, 2] = np.arctan2(np.sin(p[:, 2]), np.cos(p[:, 2])), np.arctan2(np.sin(t[:, 2]), np.cos(t[:, 2]))
    row = _pose_row(p, t, np.ones(len(p), bool))
    row["translation_error_p90_mm"] = float(np.percentile(np.linalg.norm(p[:, :2] - t[:, :2], axis=1) * 1e3, 90))
    er = np.abs(np.arctan2(np.sin(p[:, 2] - t[:, 2]), np.cos(p[:, 2] - t[:, 2])))
    row["rotation_error_p90_rad"] = float(np.percentile(er, 90))
    row["true_translation_mean_mm"] = float(np.linalg.norm(t[:, :2], axis=1).mean() * 1e3)
    return row


def evaluate_dynamics(checkpoints: list[str], data: str, device: str = "cpu", batch_size: int = 64,
                      max_samples: int | None = None, seed: int = 0, rerun: str | None = None,
                      rerun_samples: int = 4, progress: bool = True, open_loop: int = 0,
                      open_loop_samples: int = 256) -> dict:
    """Table 2 for some checkpoints on one push dataset (see the module docstring).

    Args:
        checkpoints: checkpoint files (dynamics job).
        data: evaluation push dataset (a seed never used for training).
        device: where to run the models and the rendering.
        batch_size: samples per batch.
        max_samples: evaluate a seeded random subset of this many samples (None: all).
        seed: seed of that subset.
        rerun: write a recording of a few contact samples (true, predicted, identity, error SDFs).
        rerun_samples: how many.
        progress: progress bar.
        open_loop: K > 0: also execute each model open loop over windows of K steps of one push
            (module docstring); history-1 models only.
        open_loop_samples: how many windows (a seeded subset).
    Returns:
        the JSON-able result.
    """
    from warp_sdf.training.dynamics import (REPRESENTATION, grid_from_meta, load_dynamics_model, manifest_sha256,
                                            open_push_dataset)
    from warp_sdf.training.train import resolve_device, run_provenance

    dev = resolve_device(device)
    ds = open_push_dataset(data)
    loaded = []
    for path in checkpoints:
        ck = ckpt.load_checkpoint(path, job="dynamics")
        grid_meta = _check_match(ck, ds, data)
        model, spec = load_dynamics_model(ck, dev)
        loaded.append((path, ck, model, spec))
    grid = grid_of(ds.config)
    histories = sorted({spec["history"] for _, _, _, spec in loaded})
    if len(histories) != 1:
        raise UsageError(f"checkpoints with different histories {histories} cannot share one sample set; "
                         "evaluate them in separate runs")
    pairs = ds.push_pairs(history=histories[0])
    n_all = len(pairs)
    if n_all == 0:
        raise UsageError(f"{data}: no evaluation samples ({pairs.candidates} candidates, skipped {pairs.skipped})")
    idx = np.arange(n_all)
    if max_samples is not None and max_samples < n_all:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE7A1]))
        idx = np.sort(rng.choice(n_all, int(max_samples), replace=False))
    reps = tuple(sorted({REPRESENTATION[spec["kind"]] for _, _, _, spec in loaded}))
    point_count = max([spec.get("point_count", 128) for _, _, _, spec in loaded] + [1])
    rmse = {p: [] for p, *_ in loaded}
    model_grids = {p: grid_from_meta(spec["grid"]) for p, _ck, _m, spec in loaded}
    mse = {p: [] for p, *_ in loaded}
    rmse_id, mse_id, contact_all = [], [], []
    steps_pred = {p: [] for p, *_ in loaded}
    steps_true = []
    rec, shown = None, 0
    if rerun:
        from warp_sdf import viz

        rec = viz.new_recording(rerun, application_id="warp_sdf_eval_dynamics")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(idx), desc="eval dynamics", unit="sample", dynamic_ncols=True)
    with torch.no_grad():
        for i in range(0, len(idx), batch_size):
            raw = pairs.read(idx[i:i + batch_size])
            inputs, target, contact = render_push_batch(raw, grid, dev, reps, point_count)
            prev = inputs["object_sdf"][:, -1]
            e_id = (prev - target).square().flatten(1).mean(1).double()
            mse_id.append(e_id.cpu())
            rmse_id.append(e_id.sqrt().cpu() * 1e3)
            contact_all.append(contact.bool().cpu())
            q_all = torch.as_tensor(raw["object_pose"], dtype=torch.float64, device=dev)
            q_prev = q_all[:, -2]
            d_true = q_all[:, -1] - q_prev
            steps_true.append(torch.cat([d_true[:, :2], _wrap(d_true[:, 2:])], 1).cpu())
            sdf_body = torch.as_tensor(raw["sdf_object"], dtype=torch.float64, device=dev)
            preds = {}
            for path, _ck, model, spec in loaded:
                mgrid = model_grids[path]
                if mgrid.shape != grid.shape:
                    # a coarser model: its own inputs, its prediction resampled to X_h (the same target)
                    own, _, _ = render_push_batch(raw, grid, dev, reps, point_count, model_grid=mgrid)
                    pred = ws.resample(model(own), mgrid, grid)
                else:
                    pred = model(inputs)
                preds[path] = pred
                steps_pred[path].append(_pose_step(pred, sdf_body, grid, q_prev).cpu())
                e = (pred - target).square().flatten(1).mean(1).double()
                mse[path].append(e.cpu())
                rmse[path].append(e.sqrt().cpu() * 1e3)
            if rec is not None and shown < rerun_samples:
                shown = _record(rec, raw, inputs, target, contact, preds, loaded, grid, shown, rerun_samples, i)
            if bar is not None:
                bar.update(len(target))
    if bar is not None:
        bar.close()
    if rec is not None:
        rec.flush()
    c = torch.cat(contact_all).numpy()
    id_rmse, id_mse = torch.cat(rmse_id).numpy(), torch.cat(mse_id).numpy()
    identity = _row(id_rmse, id_mse, c)
    st = torch.cat(steps_true).numpy()
    identity["pose"] = _pose_row(np.zeros_like(st), st, c)
    models = []
    for path, ck, model, spec in loaded:
        r, m = torch.cat(rmse[path]).numpy(), torch.cat(mse[path]).numpy()
        row = _row(r, m, c)
        ic, mc = identity["contact"]["rmse_mean_mm"], row["contact"]["rmse_mean_mm"]
        train_ds = ck.meta.get("dataset", {})
        models.append({
            "checkpoint": str(path), "checkpoint_sha256": sha256_file(path), "model": spec["kind"],
            "step": ck.meta.get("step"), "parameters": spec.get("parameters"),
            "trained_on": {"dataset_id": train_ds.get("id"), "seed": train_ds.get("seed"),
                           "manifest_sha256": train_ds.get("manifest_sha256")},
            "same_dataset_as_training": train_ds.get("id") == ds.manifest["id"],
            "same_seed_as_training": train_ds.get("seed") == ds.seed,
            "source": ck.meta.get("source"),
            **row,
            "ratio_to_identity_contact": (mc / ic) if (mc is not None and ic) else None,
            "pose": _pose_row(torch.cat(steps_pred[path]).numpy(), st, c),
        })
    loop = None
    if open_loop:
        loop = _open_loop(ds, loaded, model_grids, grid, dev, int(open_loop), int(open_loop_samples), seed,
                          batch_size, progress)
        for m, (path, *_rest) in zip(models, loaded):
            m["open_loop"] = loop["models"][path]
    result = {
        "task": "eval dynamics",
        "metric": "one-step RMSE of the object's SDF on X_h [mm]: per sample sqrt(mean over nodes of squared "
                  "error), mean/std/median over samples, pooled = sqrt(mean over samples and nodes)",
        "data": {"root": str(Path(data).resolve()), "id": ds.manifest["id"], "seed": ds.seed, "kind": ds.kind,
                 "manifest_sha256": manifest_sha256(ds), "config_name": ds.config.get("name"), "grid": grid_meta,
                 "scenes": len(ds), "history": histories[0]},
        "samples": {"candidates": int(pairs.candidates), "skipped": dict(pairs.skipped),
                    "skipped_total": int(sum(pairs.skipped.values())), "available": n_all,
                    "evaluated": int(len(idx)), "contact": int(c.sum()), "no_contact": int((~c).sum()),
                    "subset_seed": seed if len(idx) < n_all else None},
        "identity": identity,
        "models": models,
        **({"open_loop": {k: v for k, v in loop.items() if k != "models"}} if loop else {}),
        "device": str(dev),
        **run_provenance(),
    }
    return _no_nan(result)


def _open_loop(ds, loaded, model_grids, grid, dev, k: int, n: int, seed: int, batch_size: int, progress: bool) -> dict:
    if k < 1 or n < 1:
        raise UsageError(f"--open-loop needs K >= 1 steps and --open-loop-samples >= 1, got {k} and {n}")
    if any(spec["history"] != 1 or spec["kind"] not in ("flow", "direct", "rigid") for *_x, spec in loaded):
        raise UsageError("--open-loop executes SDF models of history 1 (flow, direct, rigid), as the planner does")
    windows = ds.push_pairs(history=k)
    if len(windows) == 0:
        raise UsageError(f"{ds.root}: no window of {k} steps inside one push and X_h")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0E11, k]))
    idx = np.sort(rng.choice(len(windows), min(n, len(windows)), replace=False))
    q_true, q_model = [], {p: [] for p, *_ in loaded}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(idx), desc=f"open loop ({k} steps)", unit="window", dynamic_ncols=True)
    bs = max(1, batch_size // 2)
    with torch.no_grad():
        for i in range(0, len(idx), bs):
            raw = windows.read(idx[i:i + bs])
            q_true.append(raw["object_pose"].astype(np.float64))
            for path, _ck, model, _spec in loaded:
                q_model[path].append(open_loop_poses(model, model_grids[path], raw, grid, dev).cpu().numpy())
            if bar is not None:
                bar.update(len(raw["scene"]))
    if bar is not None:
        bar.close()
    qt = np.concatenate(q_true)
    identity = np.repeat(qt[:, :1], qt.shape[1], axis=1)
    return {"steps": k, "windows": int(len(idx)), "available": int(len(windows)), "identity": _open_loop_row(identity, qt),
            "models": {p: _open_loop_row(np.concatenate(v), qt) for p, v in q_model.items()}}


def _record(rec, raw, inputs, target, contact, preds, loaded, grid, shown, limit, offset) -> int:
    from warp_sdf import viz

    for b in torch.nonzero(contact).flatten().tolist():
        if shown >= limit:
            break
        base = f"eval/sample_{shown:02d}"
        rec.set_time("sample", sequence=shown)
        viz.log_sdf_image(rec, f"{base}/true_t", target[b])
        viz.log_sdf_image(rec, f"{base}/identity_t-1", inputs["object_sdf"][b, -1])
        viz.log_sdf_image(rec, f"{base}/pusher_t", inputs["pusher_sdf"][b, -1])
        for path, _ck, _m, spec in loaded:
            name = f"{spec['kind']}_{Path(path).stem}"
            viz.log_sdf_image(rec, f"{base}/{name}/predicted", preds[path][b])
            viz.log_sdf_image(rec, f"{base}/{name}/error", preds[path][b] - target[b])
        shown += 1
    return shown


def _no_nan(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _no_nan(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_no_nan(v) for v in obj]
    return obj


def _fmt(s: dict) -> str:
    if not s["count"]:
        return "      -      "
    return f"{s['rmse_mean_mm']:6.2f} +- {s['rmse_std_mm']:4.2f}"


def print_table(result: dict, file=sys.stdout) -> None:
    """The result as Table 2 (mean +- std [mm] over samples)."""
    s = result["samples"]
    print(f"one-step RMSE [mm] on {result['data']['root']} (seed {result['data']['seed']}): "
          f"{s['evaluated']} samples ({s['contact']} contact, {s['no_contact']} no contact), "
          f"{s['skipped_total']} skipped {s['skipped']}", file=file)
    print(f"{'model':<28} {'contact':>15} {'no contact':>15}  ratio(contact)", file=file)
    for m in result["models"]:
        r = m["ratio_to_identity_contact"]
        ratio = f"{r:.3f}" if r is not None else "-"
        print(f"{m['model'] + ' (' + Path(m['checkpoint']).name + ')':<28} {_fmt(m['contact']):>15} "
              f"{_fmt(m['no_contact']):>15}  {ratio}", file=file)
    print(f"{'identity phi_t = phi_t-1':<28} {_fmt(result['identity']['contact']):>15} "
          f"{_fmt(result['identity']['no_contact']):>15}", file=file)
    print("the rigid step each prediction implies, contact steps (fit to the prediction vs the true pose at t):",
          file=file)
    print(f"{'model':<28} {'transl. err [mm]':>16} {'rot. err [rad]':>15} {'transl. gain':>13} {'rot. gain':>10}",
          file=file)
    named = [(m["model"] + " (" + Path(m["checkpoint"]).name + ")", m.get("pose")) for m in result["models"]]
    for name, p in named + [("identity", result["identity"].get("pose"))]:
        if not p or not p.get("count"):
            continue
        g = lambda v: f"{v:.2f}" if v is not None else "-"
        print(f"{name:<28} {p['translation_error_mean_mm']:16.2f} {p['rotation_error_mean_rad']:15.4f} "
              f"{g(p['translation_gain']):>13} {g(p['rotation_gain']):>10}", file=file)
    loop = result.get("open_loop")
    if loop:
        print(f"open loop over {loop['steps']} steps of one push ({loop['windows']} windows; Newton moves the object "
              f"{loop['identity']['true_translation_mean_mm']:.1f} mm and "
              f"{loop['identity']['true_rotation_mean_abs_rad']:.3f} rad on average): final pose", file=file)
        print(f"{'model':<28} {'transl. err [mm]':>16} {'p90':>6} {'rot. err [rad]':>15} {'p90':>6} {'transl. gain':>13} "
              f"{'rot. gain':>10}", file=file)
        rows = [(m["model"] + " (" + Path(m["checkpoint"]).name + ")", m["open_loop"]) for m in result["models"]]
        for name, p in rows + [("identity", loop["identity"])]:
            g = lambda v: f"{v:.2f}" if v is not None else "-"  # noqa: E731
            print(f"{name:<28} {p['translation_error_mean_mm']:16.2f} {p['translation_error_p90_mm']:6.1f} "
                  f"{p['rotation_error_mean_rad']:15.4f} {p['rotation_error_p90_rad']:6.3f} "
                  f"{g(p['translation_gain']):>13} {g(p['rotation_gain']):>10}", file=file)


def add_dynamics_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", action="append", default=None, metavar="CKPT",
                        help=f"dynamics checkpoint (repeat for several rows; default: the shipped "
                             f"{SHIPPED_CHECKPOINT.name})")
    parser.add_argument("--data", required=True, metavar="DIR", help="evaluation push dataset (an unseen seed)")
    parser.add_argument("--json", required=True, metavar="OUT", help="write the result here")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--max-samples", type=int, default=None, help="a seeded random subset of this many samples")
    parser.add_argument("--seed", type=int, default=0, help="seed of the --max-samples subset")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd", help="record a few predicted vs true SDFs")
    parser.add_argument("--rerun-samples", type=int, default=4)
    parser.add_argument("--open-loop", type=int, default=0, metavar="K",
                        help="also execute each model open loop over K steps of one push, as the planner does "
                             "(final-pose errors and gains; 0: off)")
    parser.add_argument("--open-loop-samples", type=int, default=256, metavar="N",
                        help="windows of --open-loop (a seeded subset)")
    parser.add_argument("--no-progress", action="store_true")


def run_dynamics(args) -> int:
    cks = args.checkpoint
    if not cks:
        if not SHIPPED_CHECKPOINT.exists():
            raise UsageError(f"no shipped checkpoint at {SHIPPED_CHECKPOINT}; pass --checkpoint CKPT")
        cks = [str(SHIPPED_CHECKPOINT)]
    if len(set(cks)) != len(cks):
        raise UsageError("--checkpoint: the same file is given twice")
    result = evaluate_dynamics(cks, args.data, device=args.device, batch_size=args.batch_size,
                               max_samples=args.max_samples, seed=args.seed, rerun=args.rerun,
                               rerun_samples=args.rerun_samples, progress=not args.no_progress,
                               open_loop=args.open_loop, open_loop_samples=args.open_loop_samples)
    from warp_sdf.sim.storage import atomic_write_bytes

    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, (json.dumps(result, indent=1, allow_nan=False) + "\n").encode())
    print_table(result)
    print(f"wrote {out}")
    return 0


#: subcommand -> (add_arguments, run); the hang job adds its entry.
EVALUATORS = {"dynamics": (add_dynamics_arguments, run_dynamics),
              "hang": (lambda parser: _hang_eval().add_arguments(parser), lambda args: _hang_eval().run(args))}


def _hang_eval():
    from warp_sdf.training import hang_eval

    return hang_eval


def add_arguments(parser: argparse.ArgumentParser, subcommand: str) -> None:
    """Arguments of ``warp-sdf eval <subcommand>``."""
    if subcommand not in EVALUATORS:
        raise UsageError(f"warp-sdf eval {subcommand}: not provided here (have: {', '.join(sorted(EVALUATORS))})")
    EVALUATORS[subcommand][0](parser)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's, all cores; 1 beside other jobs)")


def run(args) -> int:
    """Entry point of ``warp-sdf eval <subcommand>``; returns the exit code."""
    threads = getattr(args, "threads", None)
    if threads is None:
        return EVALUATORS[args.subcommand][1](args)
    if threads < 1:
        raise UsageError(f"--threads must be >= 1, got {threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        return EVALUATORS[args.subcommand][1](args)
    finally:
        torch.set_num_threads(before)
