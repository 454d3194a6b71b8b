"""``warp-sdf eval hang``: classifier metrics of H_hang checkpoints on a hang split, and the metrics themselves.

For every (scene, pose) sample of the split (default ``eval``), the model gives a
logit ``s`` (``p(success) = sigmoid(s)``, ``H_hang = softplus(-s)``). Reported per
checkpoint, against the label it was trained on (and against the other stored label
where the dataset has both ``success`` and ``by_handle``):

* at the checkpoint's threshold ``p >= t`` (equivalently ``H_hang <= -log t``, the
  threshold the planner uses; ``--threshold`` overrides it): accuracy, precision,
  recall, F1, the confusion counts, the predicted-positive rate;
* threshold-free: ROC-AUC (:func:`roc_auc`, the rank statistic: the probability
  that a random positive scores above a random negative, ties counting one half)
  and PR-AUC as average precision (:func:`average_precision`);
* the positive rate of the labels and the sample count;
* the same at a few other thresholds (``at_thresholds``).

Without ``--checkpoint`` the shipped checkpoint (:data:`SHIPPED_CHECKPOINT`). A
dataset whose kind, grid shape or grid size differs from the checkpoint's is
refused with a message naming both. Undefined numbers (precision with no predicted
positive, AUCs with one class) are null in the JSON, never NaN.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from warp_sdf.errors import UsageError
from warp_sdf.sim.storage import sha256_file

__all__ = [
    "SHIPPED_CHECKPOINT",
    "OTHER_THRESHOLDS",
    "roc_auc",
    "average_precision",
    "threshold_metrics",
    "classifier_metrics",
    "evaluate_hang",
    "print_table",
    "add_arguments",
    "run",
]

#: the H_hang checkpoint installed with the package (``warp-sdf eval hang`` without ``--checkpoint``)
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "hang_sdf.pt"

#: probability thresholds reported beside the checkpoint's own
OTHER_THRESHOLDS = (0.5, 0.8, 0.9, 0.95, 0.99)


# ---------------------------------------------------------------------------- metrics


def _as_arrays(scores, labels) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1).astype(bool)
    if s.shape != y.shape:
        raise ValueError(f"scores and labels must have the same length, got {s.shape} and {y.shape}")
    if not np.isfinite(s).all():
        raise ValueError("scores must be finite")
    return s, y


def _average_ranks(s: np.ndarray) -> np.ndarray:
    """1-based ranks of ``s`` in ascending order, tied values sharing their mean rank."""
    order = np.argsort(s, kind="mergesort")
    sorted_s = s[order]
    start = np.r_[0, np.flatnonzero(np.diff(sorted_s)) + 1]
    end = np.r_[start[1:], len(s)]  # group g holds sorted positions start[g] .. end[g]-1
    mean_rank = 0.5 * (start + 1 + end)  # mean of the 1-based ranks start+1 .. end
    ranks = np.empty(len(s), np.float64)
    ranks[order] = np.repeat(mean_rank, end - start)
    return ranks


def roc_auc(scores, labels) -> float | None:
    """Area under the ROC curve by the rank statistic (Mann-Whitney U).

    ``AUC = (sum of the positives' ranks - n_pos (n_pos + 1) / 2) / (n_pos n_neg)``
    with average ranks for ties: the probability that a random positive scores
    above a random negative, a tie counting one half.

    Args:
        scores: (N,) any monotone score (logit, probability).
        labels: (N,) bool.
    Returns:
        the AUC in [0, 1], or None when either class is absent.
    """
    s, y = _as_arrays(scores, labels)
    n_pos = int(y.sum())
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return None
    r = _average_ranks(s)
    return float((r[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def average_precision(scores, labels) -> float | None:
    """PR-AUC as average precision: ``sum_k (R_k - R_{k-1}) P_k``.

    The thresholds ``k`` are the distinct scores in descending order; ``P_k``,
    ``R_k`` are the precision and recall of predicting positive where
    ``score >= threshold_k`` (``R_0 = 0``). Tied scores enter together.

    Returns:
        in [0, 1], or None without positives.
    """
    s, y = _as_arrays(scores, labels)
    n_pos = int(y.sum())
    if n_pos == 0:
        return None
    order = np.argsort(-s, kind="mergesort")
    s_sorted, y_sorted = s[order], y[order]
    tp = np.cumsum(y_sorted)
    fp = np.cumsum(~y_sorted)
    last = np.r_[np.flatnonzero(np.diff(s_sorted)), len(s) - 1]  # end of each group of equal scores
    tp, fp = tp[last].astype(np.float64), fp[last].astype(np.float64)
    precision = tp / (tp + fp)
    recall = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def threshold_metrics(logits, labels, threshold: float) -> dict:
    """Metrics of predicting success where ``sigmoid(logit) >= threshold``.

    Args:
        logits: (N,) model logits.
        labels: (N,) bool.
        threshold: probability in (0, 1); the test is ``logit >= log(t / (1 - t))``.
    Returns:
        ``{"threshold", "h_threshold" (= -log t), "accuracy", "precision", "recall",
        "f1", "predicted_positive_rate", "tp", "fp", "tn", "fn"}``; a ratio whose
        denominator is zero is None.
    """
    s, y = _as_arrays(logits, labels)
    t = float(threshold)
    if not 0.0 < t < 1.0:
        raise ValueError(f"threshold must be a probability in (0, 1), got {threshold!r}")
    pred = s >= math.log(t / (1.0 - t))
    tp, fp = int((pred & y).sum()), int((pred & ~y).sum())
    fn, tn = int((~pred & y).sum()), int((~pred & ~y).sum())
    n = len(y)
    ratio = (lambda a, b: a / b if b else None)  # noqa: E731
    precision, recall = ratio(tp, tp + fp), ratio(tp, tp + fn)
    f1 = ratio(2 * tp, 2 * tp + fp + fn)
    return {"threshold": t, "h_threshold": -math.log(t), "accuracy": ratio(tp + tn, n), "precision": precision,
            "recall": recall, "f1": f1, "predicted_positive_rate": ratio(tp + fp, n),
            "tp": tp, "fp": fp, "tn": tn, "fn": fn}


def classifier_metrics(logits, labels, threshold: float, others=OTHER_THRESHOLDS) -> dict:
    """Everything ``eval hang`` reports for one label: :func:`threshold_metrics` at ``threshold``,
    ``roc_auc``, ``pr_auc`` (average precision), ``positive_rate``, ``count``, and
    ``at_thresholds`` (the threshold metrics at ``others``)."""
    s, y = _as_arrays(logits, labels)
    out = threshold_metrics(s, y, threshold)
    out.update({"roc_auc": roc_auc(s, y), "pr_auc": average_precision(s, y),
                "positive_rate": float(y.mean()) if len(y) else None, "count": int(len(y)),
                "at_thresholds": [threshold_metrics(s, y, t) for t in others]})
    return out


# ---------------------------------------------------------------------------- evaluation


def _grid_desc(g: dict) -> str:
    return f"half_extent={g.get('half_extent')} shape={list(g.get('shape') or [])}"


def check_match(ck, ds, data_root) -> dict:
    """Refuse a dataset whose kind or grid differs from a hang checkpoint's; returns the dataset's grid."""
    from warp_sdf.training.hang import grid_meta_of

    spec = ck.meta.get("model_spec") or {}
    if ds.kind != "hang":
        raise UsageError(f"{data_root} is a {ds.kind!r} dataset, but {ck.path} is a hang ({spec.get('kind')}) "
                         "checkpoint that needs a hang dataset")
    want, have = spec.get("grid"), grid_meta_of(ds)
    same = (isinstance(want, dict) and list(want.get("shape") or []) == have["shape"]
            and want.get("half_extent") is not None
            and math.isclose(float(want["half_extent"]), have["half_extent"], rel_tol=0, abs_tol=1e-9))
    if not same:
        raise UsageError(f"grid mismatch: checkpoint {ck.path} was trained on X_h {_grid_desc(want or {})}, "
                         f"but dataset {data_root} has X_h {_grid_desc(have)}")
    return have


def evaluate_hang(checkpoints: list[str], data: str, split: str = "eval", device: str = "cpu", batch_size: int = 32,
                  threshold: float | None = None, max_samples: int | None = None, seed: int = 0,
                  progress: bool = True) -> dict:
    """Classifier metrics of hang checkpoints on one split (see the module docstring).

    Args:
        checkpoints: hang checkpoint files.
        data: hang dataset directory.
        split: which stored split (``eval``: scenes never trained or validated on).
        device: where to render and run the models.
        batch_size: samples per batch.
        threshold: probability threshold for every checkpoint (None: each checkpoint's own).
        max_samples: a seeded random subset of this many samples (None: all).
        seed: seed of that subset.
        progress: progress bar.
    Returns:
        the JSON-able result (no NaN).
    """
    import torch

    from warp_sdf.sim.storage import json_safe
    from warp_sdf.training import checkpoint as ckpt
    from warp_sdf.training.hang import (ScenePoints, load_hang_model, manifest_sha256, open_hang_dataset,
                                        render_hang_batch)
    from warp_sdf.training.hang_models import HANG_REPRESENTATION
    from warp_sdf.training.train import resolve_device, run_provenance

    dev = resolve_device(device)
    ds = open_hang_dataset(data)
    if split not in ds.splits:
        raise UsageError(f"{data} has no {split!r} split (it has {', '.join(ds.splits)}); pass --split")
    if threshold is not None and not 0.0 < float(threshold) < 1.0:
        raise UsageError(f"--threshold must be a probability in (0, 1), got {threshold}")
    loaded = []
    for path in checkpoints:
        ck = ckpt.load_checkpoint(path, job="hang")
        grid_meta = check_match(ck, ds, data)
        model, spec = load_hang_model(ck, dev)
        loaded.append((path, ck, model, spec))
    hs = ds.hang_samples(split)
    n_all = len(hs)
    if n_all == 0:
        raise UsageError(f"{data}: the {split!r} split has no samples")
    idx = np.arange(n_all)
    if max_samples is not None and max_samples < n_all:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE7A1]))
        idx = np.sort(rng.choice(n_all, int(max_samples), replace=False))
    reps = {HANG_REPRESENTATION[spec["kind"]] for *_, spec in loaded}
    point_count = max([spec.get("point_count", 0) for *_, spec in loaded] + [0])
    points = ScenePoints(ds, [split], max(point_count, 1)) if "points" in reps else None
    labels_avail = ["success"] + (["by_handle"] if hs.has_by_handle else [])
    logits = {p: [] for p, *_ in loaded}
    lab = {k: [] for k in labels_avail}
    collision_free = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(idx), desc=f"eval hang ({split})", unit="sample", dynamic_ncols=True)
    with torch.no_grad():
        for i in range(0, len(idx), batch_size):
            raw = hs.read(idx[i:i + batch_size])
            if points is not None:
                raw.update(points.batch(raw["scene"]))
            inputs = render_hang_batch(raw, dev, reps, point_count=max(point_count, 1))
            for path, _ck, model, _spec in loaded:
                logits[path].append(model(inputs).double().cpu().numpy())
            for k in labels_avail:
                lab[k].append(raw[k].astype(bool))
            collision_free.append(raw["collision_free"].astype(bool))
            if bar is not None:
                bar.update(len(raw["scene"]))
    if bar is not None:
        bar.close()
    lab = {k: np.concatenate(v) for k, v in lab.items()}
    cf = np.concatenate(collision_free)
    models = []
    for path, ck, model, spec in loaded:
        s = np.concatenate(logits[path])
        t = float(threshold) if threshold is not None else float(spec.get("threshold", 0.5))
        trained = spec.get("label", "success")
        train_ds = ck.meta.get("dataset", {})
        row = {
            "checkpoint": str(path), "checkpoint_sha256": sha256_file(path), "model": spec["kind"],
            "label": trained, "step": ck.meta.get("step"), "parameters": spec.get("parameters"),
            "threshold": t, "threshold_source": "--threshold" if threshold is not None else "checkpoint",
            "trained_on": {"dataset_id": train_ds.get("id"), "seed": train_ds.get("seed"),
                           "manifest_sha256": train_ds.get("manifest_sha256")},
            "same_dataset_as_training": train_ds.get("id") == ds.manifest["id"],
            "same_seed_as_training": train_ds.get("seed") == ds.seed,
            "source": ck.meta.get("source"),
            "metrics": classifier_metrics(s, lab[trained], t) if trained in lab else None,
            "against": {k: classifier_metrics(s, v, t) for k, v in lab.items()},
            "collision_free_only": classifier_metrics(s[cf], lab[trained][cf], t) if trained in lab and cf.any() else None,
        }
        if trained not in lab:
            row["note"] = f"the dataset does not store {trained!r}; metrics against the labels it has"
        models.append(row)
    result = {
        "task": "eval hang",
        "metric": "binary classification of (scene, pose) samples: p(success) = sigmoid(logit), H_hang = "
                  "softplus(-logit); predicted success where p >= threshold (H_hang <= -log threshold); ROC-AUC by "
                  "the rank statistic, PR-AUC as average precision",
        "data": {"root": str(Path(data).resolve()), "id": ds.manifest["id"], "seed": ds.seed, "kind": ds.kind,
                 "manifest_sha256": manifest_sha256(ds), "config_name": ds.config.get("name"), "grid": grid_meta,
                 "split": split, "scenes": int(len(np.unique(hs.scene_of))), "labels": labels_avail},
        "samples": {"available": n_all, "evaluated": int(len(idx)), "subset_seed": seed if len(idx) < n_all else None,
                    "positives": {k: int(v.sum()) for k, v in lab.items()},
                    "positive_rate": {k: float(v.mean()) for k, v in lab.items()},
                    "collision_free": int(cf.sum())},
        "models": models,
        "device": str(dev),
        **run_provenance(),
    }
    return json_safe(result)


def _f(v, fmt="{:.3f}") -> str:
    return "-" if v is None else fmt.format(v)


def print_table(result: dict, file=sys.stdout) -> None:
    """The result as one line per checkpoint."""
    d, s = result["data"], result["samples"]
    rates = ", ".join(f"{k} {100 * v:.1f} %" for k, v in s["positive_rate"].items())
    print(f"eval hang on {d['root']} split {d['split']} (seed {d['seed']}): {s['evaluated']} samples of "
          f"{d['scenes']} scenes, positives {rates}", file=file)
    print(f"{'model':<26} {'label':<9} {'thresh':>6} {'acc':>6} {'prec':>6} {'recall':>6} {'ROC-AUC':>8} "
          f"{'PR-AUC':>7}", file=file)
    for m in result["models"]:
        for lab, r in m["against"].items():
            name = f"{m['model']} ({Path(m['checkpoint']).name})"
            mark = "" if lab == m["label"] else " *"
            print(f"{name:<26} {lab + mark:<9} {r['threshold']:6.2f} {_f(r['accuracy']):>6} {_f(r['precision']):>6} "
                  f"{_f(r['recall']):>6} {_f(r['roc_auc']):>8} {_f(r['pr_auc']):>7}", file=file)
    if any(lab != m["label"] for m in result["models"] for lab in m["against"]):
        print("* a label the model was not trained on", file=file)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``warp-sdf eval hang``."""
    parser.add_argument("--checkpoint", action="append", default=None, metavar="CKPT",
                        help=f"hang checkpoint (repeat for several rows; default: the shipped {SHIPPED_CHECKPOINT.name})")
    parser.add_argument("--data", required=True, metavar="DIR", help="hang dataset (warp-sdf datagen hang)")
    parser.add_argument("--split", default="eval", help="split to evaluate (default eval)")
    parser.add_argument("--json", required=True, metavar="OUT", help="write the result here")
    parser.add_argument("--threshold", type=float, default=None,
                        help="probability threshold p >= t for every checkpoint (default: each checkpoint's own)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--max-samples", type=int, default=None, help="a seeded random subset of this many samples")
    parser.add_argument("--seed", type=int, default=0, help="seed of the --max-samples subset")
    parser.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    """Entry point of ``warp-sdf eval hang``."""
    cks = args.checkpoint
    if not cks:
        if not SHIPPED_CHECKPOINT.exists():
            raise UsageError(f"no shipped hang checkpoint at {SHIPPED_CHECKPOINT}; pass --checkpoint CKPT")
        cks = [str(SHIPPED_CHECKPOINT)]
    if len(set(cks)) != len(cks):
        raise UsageError("--checkpoint: the same file is given twice")
    if args.batch_size < 1:
        raise UsageError("--batch-size must be >= 1")
    result = evaluate_hang(cks, args.data, split=args.split, device=args.device, batch_size=args.batch_size,
                           threshold=args.threshold, max_samples=args.max_samples, seed=args.seed,
                           progress=not args.no_progress)
    from warp_sdf.sim.storage import atomic_write_bytes

    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, (json.dumps(result, indent=1, allow_nan=False) + "\n").encode())
    print_table(result)
    print(f"wrote {out}")
    return 0
