"""Is the per-step rotation of a push predictable from what a dynamics model sees?

An MLP on hand features in the object's frame at t-1 (footprint vertices, the pusher's radius, position
and step), trained on the contact samples of one push dataset and tested on another's; prints R^2 and the
rotation gain sum(pred * true) / sum(true^2) every 10 epochs (docs/results.md, Table 2: R^2 0.98 on
push-eval-s1 after training on push_s0_4k).

    python tools/rot_learnable.py TRAIN_DATASET EVAL_DATASET
"""
import sys

import numpy as np, torch
torch.manual_seed(0); torch.set_num_threads(1)
from warp_sdf.training.dynamics import open_push_dataset
def feats(ds, n, seed):
    p = ds.push_pairs(history=1); rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(p), min(n, len(p)), replace=False)); r = p.read(idx)
    keep = r['contact'].astype(bool)
    q = r['object_pose'][keep].astype(np.float64); px = r['pusher_xy'][keep].astype(np.float64)
    fp = np.nan_to_num(r["footprint"][keep].astype(np.float64).reshape(len(q), -1)); rad = r['pusher_radius'][keep][:, None]
    c, s = np.cos(q[:, 0, 2]), np.sin(q[:, 0, 2])
    def body(v):  # world vector -> object frame at t-1
        return np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], 1)
    rel = body(px[:, 0] - q[:, 0, :2]); step = body(px[:, 1] - px[:, 0])
    X = np.concatenate([rel, step, fp, rad], 1) * 10
    d = q[:, 1, 2] - q[:, 0, 2]; y = np.arctan2(np.sin(d), np.cos(d))
    return torch.tensor(X, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
Xtr, ytr = feats(open_push_dataset(sys.argv[1]), 60000, 0)
Xte, yte = feats(open_push_dataset(sys.argv[2]), 8000, 1)
net = torch.nn.Sequential(torch.nn.Linear(Xtr.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
                          torch.nn.Linear(256, 1))
opt = torch.optim.Adam(net.parameters(), 1e-3)
for ep in range(60):
    perm = torch.randperm(len(Xtr))
    for i in range(0, len(Xtr), 256):
        b = perm[i:i + 256]; loss = (net(Xtr[b]).squeeze(1) - ytr[b]).square().mean()
        opt.zero_grad(); loss.backward(); opt.step()
    if ep % 10 == 9:
        with torch.no_grad():
            pr = net(Xte).squeeze(1)
        r2 = 1 - (pr - yte).square().mean() / yte.var()
        gain = (pr * yte).sum() / (yte * yte).sum()
        print(f'epoch {ep}: test R2 {r2:.3f} gain {gain:.2f} mean|err| {(pr - yte).abs().mean():.4f} mean|y| {yte.abs().mean():.4f}', flush=True)
