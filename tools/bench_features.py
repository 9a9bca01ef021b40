#!/usr/bin/env python3
"""The feature bank: volpaint's CPU extraction against scipy.ndimage computing
the same filters, timed in one run on the same machine (ratios, not absolute
numbers, are what compare across machines).

    pip install scipy numpy nibabel
    tools/bench_features.py --volume data/colin27/ch2.nii.gz [--repeat 3]
        [--groups smooth,gradient-magnitude,laplacian,hessian]
        [--scales 0.7,1,1.6,3.5,5] [--threads 2] [--volpaint target/release/volpaint]

scipy side: the value normalised as volpaint does (p01/p99 affine, clamp to
[-0.5, 1.5]); per scale σ (mm, i.e. σ / spacing voxels per axis) with
truncate=4 (volpaint's ⌈4σ⌉ radius) and mode='nearest' (clamp-to-edge):
gaussian_filter (smooth), gaussian_gradient_magnitude, gaussian_laplace,
the six second derivatives by gaussian_filter(order=...) and
numpy.linalg.eigvalsh (Hessian eigenvalues), structure tensor (gradient at
σ, products smoothed at σ/2, eigvalsh) and DoG (σ·0.66 minus σ). scipy.ndimage
is single-threaded per call, so the features run on a thread pool of
--threads workers (ndimage releases the GIL). volpaint side: `volpaint
features --repeat N` (filtering, eigenvalues and fitting the per-feature
normalisation); best of N for both.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime
import os
import platform
import re
import subprocess
import time

import numpy as np


def normalised(v: np.ndarray) -> np.ndarray:
    finite = v[np.isfinite(v)]
    lo, hi = np.percentile(finite, [1, 99], method="nearest") if finite.size else (0.0, 1.0)
    if hi <= lo:
        lo, hi = float(finite.min()), float(finite.max())
    scale = 1.0 / (hi - lo) if hi > lo else 1.0
    n = np.clip((v.astype(np.float32) - np.float32(lo)) * np.float32(scale), -0.5, 1.5)
    return np.nan_to_num(n, nan=0.0).astype(np.float32)


def bank_tasks(n, spacing, groups, scales):
    """One callable per (group, scale): scipy's version of volpaint's bank."""
    from scipy import ndimage as ndi

    def sig(s):
        return [s / sp for sp in spacing]

    def smooth(s):
        return [ndi.gaussian_filter(n, sig(s), truncate=4.0, mode="nearest")]

    def gradmag(s):
        return [s * ndi.gaussian_gradient_magnitude(n, sig(s), truncate=4.0, mode="nearest")]

    def log(s):
        return [s * s * ndi.gaussian_laplace(n, sig(s), truncate=4.0, mode="nearest")]

    def hessian(s):
        orders = [(2, 0, 0), (0, 2, 0), (0, 0, 2), (1, 1, 0), (1, 0, 1), (0, 1, 1)]
        h = [ndi.gaussian_filter(n, sig(s), order=o, truncate=4.0, mode="nearest") for o in orders]
        m = np.stack(
            [np.stack([h[0], h[3], h[4]], -1), np.stack([h[3], h[1], h[5]], -1), np.stack([h[4], h[5], h[2]], -1)],
            -2,
        )
        return list(np.moveaxis(np.linalg.eigvalsh(m)[..., ::-1] * s * s, -1, 0))

    def structure_tensor(s):
        g = [ndi.gaussian_filter(n, sig(s), order=o, truncate=4.0, mode="nearest") * s
             for o in [(1, 0, 0), (0, 1, 0), (0, 0, 1)]]
        t = {}
        for a, b in [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]:
            t[a, b] = ndi.gaussian_filter(g[a] * g[b], sig(s / 2), truncate=4.0, mode="nearest")
        m = np.stack(
            [np.stack([t[0, 0], t[0, 1], t[0, 2]], -1), np.stack([t[0, 1], t[1, 1], t[1, 2]], -1),
             np.stack([t[0, 2], t[1, 2], t[2, 2]], -1)],
            -2,
        )
        return list(np.moveaxis(np.linalg.eigvalsh(m)[..., ::-1], -1, 0))

    def dog(s):
        return [ndi.gaussian_filter(n, sig(0.66 * s), truncate=4.0, mode="nearest")
                - ndi.gaussian_filter(n, sig(s), truncate=4.0, mode="nearest")]

    table = {
        "smooth": smooth,
        "gradient-magnitude": gradmag,
        "laplacian": log,
        "hessian": hessian,
        "structure-tensor": structure_tensor,
        "dog": dog,
    }
    return [(g, s, (lambda f=table[g], s=s: f(s))) for g in groups for s in scales]


def run_scipy(n, spacing, groups, scales, threads):
    t = time.perf_counter()
    tasks = bank_tasks(n, spacing, groups, scales)
    with cf.ThreadPoolExecutor(max_workers=threads) as pool:
        outs = list(pool.map(lambda task: task[2](), tasks))
    count = sum(len(o) for o in outs)
    return time.perf_counter() - t, count


def run_volpaint(binary, volume, groups, scales, repeat):
    out = subprocess.run(
        [binary, "features", "--volume", volume, "--features", ",".join(groups), "--scales",
         ",".join(str(s) for s in scales), "--repeat", str(repeat)],
        check=True, capture_output=True, text=True,
    ).stdout
    times = [float(m) for m in re.findall(r"in ([0-9.]+) s", out)]
    count = int(re.search(r": (\d+) bank features", out).group(1))
    return min(times), count


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--volume", required=True)
    ap.add_argument("--groups", default="smooth,gradient-magnitude,laplacian,hessian")
    ap.add_argument("--scales", default="0.7,1,1.6,3.5,5")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--volpaint", default="target/release/volpaint")
    ap.add_argument("--sklearn", metavar="LABELS",
                    help="instead of timing: train scikit-learn's RandomForest and RBF SVC on volpaint's "
                         "bank (value + the bank as `volpaint features --out` writes it) at the painted voxels "
                         "of LABELS (1 out, 2 in) and report Dice against --truth")
    ap.add_argument("--truth", help="truth mask (> 0) for --sklearn")
    a = ap.parse_args()
    if a.sklearn:
        return sklearn_on_bank(a)
    import nibabel as nib

    img = nib.load(a.volume)
    v = np.asarray(img.dataobj, dtype=np.float32)
    spacing = [float(z) for z in img.header.get_zooms()[:3]]
    groups = a.groups.split(",")
    scales = [float(s) for s in a.scales.split(",")]
    n = normalised(v)
    print(f"# {datetime.date.today()} {platform.node()} {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    print(f"# volume {a.volume}: {v.shape} at {spacing} mm; groups {groups}; scales {scales} mm")
    vp, count_vp = run_volpaint(a.volpaint, a.volume, groups, scales, a.repeat)
    runs = [run_scipy(n, spacing, groups, scales, a.threads) for _ in range(max(1, a.repeat))]
    sp, count_sp = min(r[0] for r in runs), runs[0][1]
    print(f"volpaint features: {count_vp} features, best of {a.repeat}: {vp:.3f} s")
    print(f"scipy.ndimage ({a.threads} threads): {count_sp} features, best of {a.repeat}: {sp:.3f} s")
    print(f"ratio scipy / volpaint: {sp / vp:.1f}x   (load average now {os.getloadavg()[0]:.2f})")


def sklearn_on_bank(a):
    """RandomForest (100 trees) and SVC (RBF, gamma 'scale') on the same bank
    features and strokes the Rust learners get."""
    import tempfile

    import nibabel as nib
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.svm import SVC

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bank.nii")
        subprocess.run([a.volpaint, "features", "--volume", a.volume, "--features", a.groups,
                        "--scales", a.scales, "--out", out], check=True, capture_output=True)
        bank = np.asarray(nib.load(out).dataobj, dtype=np.float32)
    v = normalised(np.asarray(nib.load(a.volume).dataobj, dtype=np.float32))
    if bank.ndim == 3:
        bank = bank[..., None]
    x = np.concatenate([v[..., None], bank], axis=-1).reshape(-1, bank.shape[-1] + 1)
    labels = np.asarray(nib.load(a.sklearn).dataobj).reshape(-1)
    truth = (np.asarray(nib.load(a.truth).dataobj) > 0).reshape(-1)
    painted = labels > 0
    y = labels[painted] >= 2
    print(f"# {datetime.date.today()} {platform.node()}: {x.shape[1]} inputs (value + bank), "
          f"{painted.sum()} painted voxels ({y.sum()} in)")
    rng = np.random.default_rng(0)
    idx = np.flatnonzero(painted)
    for name, model, cap in [("RandomForest(100)", RandomForestClassifier(100, n_jobs=2, random_state=0), None),
                             ("SVC(rbf, gamma=scale)", SVC(C=1.0, gamma="scale"), 4000)]:
        sel = idx if cap is None or idx.size <= cap else np.sort(rng.choice(idx, cap, replace=False))
        t = time.perf_counter()
        model.fit(x[sel], labels[sel] >= 2)
        fit_s = time.perf_counter() - t
        t = time.perf_counter()
        pred = np.zeros(x.shape[0], bool)
        if isinstance(model, SVC):
            # The fitted decision function in numpy (sklearn's predict is
            # per-sample slow on 7 M voxels): Σ αy·exp(-γ‖x - sv‖²) + b.
            sv = model.support_vectors_.astype(np.float64)
            coef = model.dual_coef_[0]
            gamma = model._gamma
            sv2 = np.sum(sv * sv, axis=1)
            for s0 in range(0, x.shape[0], 1 << 16):
                xc = x[s0:s0 + (1 << 16)].astype(np.float64)
                d2 = np.sum(xc * xc, axis=1)[:, None] + sv2[None, :] - 2.0 * xc @ sv.T
                dec = np.exp(-gamma * np.maximum(d2, 0.0)) @ coef + model.intercept_[0]
                pred[s0:s0 + (1 << 16)] = dec > 0
        else:
            for s0 in range(0, x.shape[0], 1 << 20):
                pred[s0:s0 + (1 << 20)] = model.predict(x[s0:s0 + (1 << 20)])
        dice = 2 * np.sum(pred & truth) / (pred.sum() + truth.sum())
        print(f"{name}: train {fit_s:.2f} s on {sel.size} samples, classify {time.perf_counter() - t:.1f} s, "
              f"Dice {dice:.4f}")


if __name__ == "__main__":
    main()
