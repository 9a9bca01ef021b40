#!/usr/bin/env python3
"""scikit-learn baseline for volpaint's BENCHMARKS.md, run on the same machine.

Computes volpaint's 11 per-voxel features (the contract in the module doc of
src/features/mod.rs), trains sklearn's RBF SVC and a logistic 11-8-1 MLP on
painted labels, classifies the whole volume, and reports training and
classification times, support-vector counts and Dice against a truth mask.

Modes:
  --volume V --labels L [--truth T (--truth-label K | --truth-positive)]
      train on the paint in L, classify V, time it, Dice against T.
  --synthetic 256
      timing only: a 256^3 two-tissue volume, classify with MLP 11-8-1 and
      SVCs with ~100 and ~800 support vectors, plus plain numpy forward
      passes of the same models as a reference.
  --make-colin27-labels OUT --volume ch2.nii.gz --truth ch2bet.nii.gz
      seeded disk strokes on the three mid slices (in: inside the eroded
      brain; out: half within 12 voxels of the brain, half anywhere).
  --make-test-volume DIR
      a small two-tissue volume (anisotropic) with labels and truth.
  --self-test
      checks the feature code against an independent implementation and the
      numpy forward passes against sklearn.

Features, in volpaint's order: value, gradient magnitude, the six face
neighbours (-x, +x, -y, +y, -z, +z; clamp-to-edge), position (x, y, z) as
index / (dim - 1). Value n = clip((v - offset) * scale, -0.5, 1.5) with offset
= p01, scale = 1 / (p99 - p01) (nearest-rank percentiles of the finite
values; min/max when p99 == p01); NaN -> 0. The gradient is the central
difference of n per mm (0.5 / spacing, one-sided at borders through the
clamp), magnitude times the smallest spacing. All in float32 in the same
operation order as the Rust code, so the features agree bit for bit.
Volume arrays from nibabel are indexed [x, y, z]; volpaint's linear voxel
index is x fastest, i.e. numpy's Fortran order.

The SVC's classification with --classify-limit-voxels N runs sklearn on the
first N voxels only and extrapolates linearly (labelled "extrapolated");
the whole-volume decision for Dice then comes from a numpy evaluation of the
same fitted model (support vectors, dual coefficients, gamma, intercept),
checked against sklearn on those N voxels.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import nibabel as nib
import numpy as np
import sklearn
from sklearn.exceptions import ConvergenceWarning
from sklearn.neural_network import MLPClassifier
from sklearn.svm import SVC

FEATURE_NAMES = [
    "value", "gradient", "n-x", "n+x", "n-y", "n+y", "n-z", "n+z",
    "pos-x", "pos-y", "pos-z",
]
N_FEATURES = len(FEATURE_NAMES)
NORM_MIN = np.float32(-0.5)
NORM_MAX = np.float32(1.5)
LABEL_OUT = 1
# Voxels per classification chunk: 1M voxels x 11 features x 4 bytes = 46 MB
# of features (92 MB once sklearn converts to float64).
CHUNK_VOXELS = 1 << 20
# Rows per chunk in the numpy RBF evaluation: the chunk's kernel matrix is
# rows x n_SV float32 (32768 x 1000 SVs = 131 MB).
RBF_CHUNK_ROWS = 1 << 15
SVC_NUMPY_NOTE = "float32 BLAS matmul + exp"
SUBSAMPLE_SEED = 0x766F_6C70_6169_6E74  # "volpaint", as in src/paint/samples.rs
DEFAULT_MAX_SAMPLES_MLP = 20_000  # volpaint's LearnerChoice::default_max_samples
DEFAULT_MAX_SAMPLES_SVM = 4_000


class BenchError(Exception):
    """A user-facing error (bad input file, missing option)."""


# --------------------------------------------------------------------------
# Features


@dataclass(frozen=True)
class ChannelNorm:
    offset: np.float32
    scale: np.float32


def nearest_rank_stats(values: np.ndarray) -> dict:
    """min, max, 1st and 99th percentiles (nearest rank) of the finite values,
    as volpaint's IntensityStats: rank = clamp(ceil(q * n), 1, n)."""
    v = values.ravel()
    finite = v[np.isfinite(v)]
    n = finite.size
    if n == 0:
        return {"min": 0.0, "max": 0.0, "p01": 0.0, "p99": 0.0,
                "non_finite": int(v.size)}
    ranks = [min(max(math.ceil(q * n), 1), n) - 1 for q in (0.01, 0.99)]
    part = np.partition(finite, ranks)
    return {
        "min": float(finite.min()),
        "max": float(finite.max()),
        "p01": float(part[ranks[0]]),
        "p99": float(part[ranks[1]]),
        "non_finite": int(v.size - n),
    }


def channel_norm(stats: dict) -> ChannelNorm:
    """ChannelNorm::from_stats: p01/p99, else min/max, else offset min, scale 1."""
    for lo, hi in ((stats["p01"], stats["p99"]), (stats["min"], stats["max"])):
        if hi > lo:
            offset = np.float32(lo)
            with np.errstate(over="ignore"):
                scale = np.float32(1.0 / (hi - lo))  # f64 division, then f32
            if np.isfinite(offset) and np.isfinite(scale) and scale > 0:
                return ChannelNorm(offset, scale)
    offset = np.float32(stats["min"])
    return ChannelNorm(offset if np.isfinite(offset) else np.float32(0), np.float32(1))


def normalise(values: np.ndarray, norm: ChannelNorm) -> np.ndarray:
    """n = clamp((v - offset) * scale) in f32; NaN -> 0, +-Inf -> the limits."""
    with np.errstate(invalid="ignore", over="ignore"):
        t = (values.astype(np.float32, copy=False) - norm.offset) * norm.scale
    t = np.clip(t, NORM_MIN, NORM_MAX)
    t[np.isnan(t)] = 0.0
    return t


class FeatureExtractor:
    """volpaint's 11 scalar features of a volume (grid position mode)."""

    def __init__(self, data_xyz: np.ndarray, spacing_mm, norm: ChannelNorm | None = None):
        if data_xyz.ndim != 3:
            raise BenchError(f"expected a 3-D scalar volume, got shape {data_xyz.shape}")
        self.dims = tuple(int(d) for d in data_xyz.shape)
        self.stats = nearest_rank_stats(data_xyz)
        self.norm = norm or channel_norm(self.stats)
        # Fortran order: x fastest, volpaint's linear index.
        self.flat = normalise(np.asarray(data_xyz).ravel(order="F"), self.norm)
        spacing = np.asarray(spacing_mm, dtype=np.float32)
        if spacing.shape != (3,) or not np.all(np.isfinite(spacing) & (spacing > 0)):
            raise BenchError(f"invalid voxel spacing {spacing_mm}")
        self.spacing_mm = spacing
        self.half_inv_spacing = np.float32(0.5) / spacing  # f32, as in Rust
        self.gradient_scale = np.float32(spacing.min())
        self.position_scale = [
            np.float32(1) / np.float32(d - 1) if d > 1 else np.float32(0)
            for d in self.dims
        ]

    @property
    def voxel_count(self) -> int:
        return self.flat.size

    def at(self, linear: np.ndarray) -> np.ndarray:
        """Features of the voxels at `linear` indices, (len, 11) float32."""
        nx, ny, nz = self.dims
        linear = np.asarray(linear, dtype=np.int64)
        x = linear % nx
        y = (linear // nx) % ny
        z = linear // (nx * ny)
        f = self.flat
        # Neighbour offsets with clamp-to-edge: the step is 0 at a border.
        dxm = np.where(x > 0, 1, 0)
        dxp = np.where(x < nx - 1, 1, 0)
        dym = np.where(y > 0, nx, 0)
        dyp = np.where(y < ny - 1, nx, 0)
        dzm = np.where(z > 0, nx * ny, 0)
        dzp = np.where(z < nz - 1, nx * ny, 0)
        out = np.empty((linear.size, N_FEATURES), dtype=np.float32)
        out[:, 0] = f[linear]
        for col, idx in ((2, linear - dxm), (3, linear + dxp), (4, linear - dym),
                         (5, linear + dyp), (6, linear - dzm), (7, linear + dzp)):
            out[:, col] = f[idx]
        h = self.half_inv_spacing
        gx = (out[:, 3] - out[:, 2]) * h[0]
        gy = (out[:, 5] - out[:, 4]) * h[1]
        gz = (out[:, 7] - out[:, 6]) * h[2]
        out[:, 1] = np.sqrt(gx * gx + gy * gy + gz * gz) * self.gradient_scale
        for col, (i, s) in enumerate(zip((x, y, z), self.position_scale), start=8):
            out[:, col] = i.astype(np.float32) * s
        return out

    def chunks(self, limit: int | None = None, size: int = CHUNK_VOXELS):
        """(start, stop) linear ranges covering the first `limit` voxels."""
        total = self.voxel_count if limit is None else min(limit, self.voxel_count)
        for start in range(0, total, size):
            yield start, min(start + size, total)

    def range(self, start: int, stop: int) -> np.ndarray:
        return self.at(np.arange(start, stop, dtype=np.int64))


def features_by_padding(data_xyz: np.ndarray, spacing_mm) -> np.ndarray:
    """An independent whole-volume implementation (edge padding instead of
    index arithmetic) for --self-test; (n_voxels, 11) in linear order."""
    stats = nearest_rank_stats(data_xyz)
    n = normalise(data_xyz, channel_norm(stats))
    p = np.pad(n, 1, mode="edge")
    c = p[1:-1, 1:-1, 1:-1]
    nb = [p[:-2, 1:-1, 1:-1], p[2:, 1:-1, 1:-1], p[1:-1, :-2, 1:-1],
          p[1:-1, 2:, 1:-1], p[1:-1, 1:-1, :-2], p[1:-1, 1:-1, 2:]]
    s = np.asarray(spacing_mm, dtype=np.float32)
    h = np.float32(0.5) / s
    g = [(nb[1] - nb[0]) * h[0], (nb[3] - nb[2]) * h[1], (nb[5] - nb[4]) * h[2]]
    grad = np.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]) * np.float32(s.min())
    grids = np.meshgrid(*[np.arange(d, dtype=np.float32) for d in n.shape], indexing="ij")
    pos = [gr * (np.float32(1) / np.float32(d - 1) if d > 1 else np.float32(0))
           for gr, d in zip(grids, n.shape)]
    cols = [c, grad, *nb, *pos]
    return np.stack([a.ravel(order="F") for a in cols], axis=1)


# --------------------------------------------------------------------------
# Volumes


def load_volume(path: str):
    """(data [x, y, z] float32, spacing_mm, image) with NIfTI scaling applied."""
    try:
        img = nib.load(path)
        shape = img.shape
        while len(shape) > 3 and shape[-1] == 1:
            shape = shape[:-1]
        if len(shape) != 3:
            raise BenchError(f"{path}: expected a 3-D scalar volume, got shape {img.shape}")
        data = np.asarray(img.get_fdata(dtype=np.float32)).reshape(shape)
    except BenchError:
        raise
    except Exception as e:  # nibabel raises several unrelated types (RGB, I/O, format)
        raise BenchError(f"{path}: cannot read as a scalar volume ({e})") from e
    units = img.header.get_xyzt_units()[0]
    unit_mm = {"meter": 1000.0, "micron": 0.001}.get(units, 1.0)
    spacing = [float(z) * unit_mm for z in img.header.get_zooms()[:3]]
    return data, spacing, img


def load_labels(path: str, dims) -> np.ndarray:
    data, _, _ = load_volume(path)
    if tuple(data.shape) != tuple(dims):
        raise BenchError(f"{path}: label grid {data.shape} differs from the volume's {tuple(dims)}")
    if np.any((data < 0) | (data > 255) | (data != np.round(data))):
        raise BenchError(f"{path}: labels must be integers 0..255")
    return data.astype(np.uint8)


def save_like(path: str, data: np.ndarray, img) -> None:
    out = nib.Nifti1Image(data, img.affine)
    out.header.set_xyzt_units(*img.header.get_xyzt_units())
    out.header.set_zooms(img.header.get_zooms()[:3])
    nib.save(out, path)


# --------------------------------------------------------------------------
# Training samples


def gather_sample_indices(labels_xyz: np.ndarray, material: int, max_samples: int | None,
                          seed: int = SUBSAMPLE_SEED):
    """volpaint's gather_sample_indices: label material+1 is "in", label 1 and
    every other material's label are "out"; balanced deterministic subsample
    (each class up to half the budget, the rest to the other class). The
    random choice differs from volpaint's (Pcg64 there, numpy here)."""
    flat = labels_xyz.ravel(order="F")
    label_in = material + 1
    inside = np.flatnonzero(flat == label_in)
    outside = np.flatnonzero((flat >= LABEL_OUT) & (flat != label_in))
    if max_samples is not None and inside.size + outside.size > max_samples:
        n_in, n_out = inside.size, outside.size
        take_in = min(n_in, max(max_samples // 2, max_samples - n_out))
        take_out = min(n_out, max_samples - take_in)
        rng = np.random.default_rng(seed % (1 << 63))
        inside = np.sort(rng.choice(inside, take_in, replace=False))
        outside = np.sort(rng.choice(outside, take_out, replace=False))
    return inside, outside


def training_set(ext: FeatureExtractor, inside, outside):
    """Features and labels in ascending voxel order (as volpaint's)."""
    idx = np.concatenate([inside, outside])
    y = np.concatenate([np.ones(inside.size, np.int8), np.zeros(outside.size, np.int8)])
    order = np.argsort(idx, kind="stable")
    return ext.at(idx[order]), y[order]


# --------------------------------------------------------------------------
# Models and numpy forward passes


def make_svc() -> SVC:
    return SVC(kernel="rbf", C=1.0, gamma="scale")


def make_mlp(max_iter: int = 500) -> MLPClassifier:
    return MLPClassifier(hidden_layer_sizes=(8,), activation="logistic",
                         max_iter=max_iter, random_state=0)


def fit_timed(model, x, y):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        t0 = time.perf_counter()
        model.fit(x, y)
        seconds = time.perf_counter() - t0
    converged = not any(issubclass(w.category, ConvergenceWarning) for w in caught)
    return seconds, converged


def svc_numpy_decision(svc: SVC, x: np.ndarray) -> np.ndarray:
    """decision_function of a fitted binary RBF SVC with plain numpy (float32):
    sum_i a_i exp(-gamma |x - sv_i|^2) + b, via |x|^2 + |sv|^2 - 2 x.sv."""
    sv = svc.support_vectors_.astype(np.float32)
    coef = svc.dual_coef_[0].astype(np.float32)
    gamma = np.float32(svc._gamma)
    b = np.float32(svc.intercept_[0])
    sv_sq = np.einsum("ij,ij->i", sv, sv)
    out = np.empty(x.shape[0], dtype=np.float32)
    for s in range(0, x.shape[0], RBF_CHUNK_ROWS):
        xc = x[s:s + RBF_CHUNK_ROWS]
        d2 = xc @ sv.T
        d2 *= np.float32(-2)
        d2 += sv_sq
        d2 += np.einsum("ij,ij->i", xc, xc)[:, None]
        np.maximum(d2, 0, out=d2)  # rounding can make tiny distances negative
        d2 *= -gamma
        np.exp(d2, out=d2)
        out[s:s + RBF_CHUNK_ROWS] = d2 @ coef + b
    # sklearn stores dual_coef_/intercept_ with the sign that makes this
    # equal decision_function (> 0 means classes_[1], "in"); --self-test checks.
    return out


def mlp_numpy_proba(mlp: MLPClassifier, x: np.ndarray) -> np.ndarray:
    """P(in) of a fitted 11-8-1 logistic MLP: sigmoid(sigmoid(x W1 + b1) W2 + b2)."""
    w1, w2 = (w.astype(np.float32) for w in mlp.coefs_)
    b1, b2 = (b.astype(np.float32) for b in mlp.intercepts_)
    h = x @ w1
    h += b1
    np.negative(h, out=h)
    np.exp(h, out=h)
    h += 1
    np.reciprocal(h, out=h)
    o = h @ w2[:, 0] + b2[0]
    return 1 / (1 + np.exp(-o))


# --------------------------------------------------------------------------
# Whole-volume classification


def classify(ext: FeatureExtractor, fn, limit: int | None = None):
    """Applies fn(features) -> per-voxel values to the first `limit` voxels
    (all without), in chunks. Returns (values, feature_s, classify_s,
    classify_cpu_s): wall seconds, and the process's CPU seconds for fn (all
    threads; on a shared machine CPU time is the steadier number for
    single-threaded code)."""
    total = ext.voxel_count if limit is None else min(limit, ext.voxel_count)
    values = np.empty(total, dtype=np.float32)
    feature_s = classify_s = classify_cpu_s = 0.0
    for start, stop in ext.chunks(limit):
        t0 = time.perf_counter()
        x = ext.range(start, stop)
        t1, c1 = time.perf_counter(), time.process_time()
        values[start:stop] = fn(x)
        t2, c2 = time.perf_counter(), time.process_time()
        feature_s += t1 - t0
        classify_s += t2 - t1
        classify_cpu_s += c2 - c1
    return values, feature_s, classify_s, classify_cpu_s


def timing_entry(name, seconds, voxels, total_voxels, note="", cpu_s=None):
    """Wall (and CPU) seconds for `voxels` voxels, scaled linearly to the
    whole volume when fewer were measured ("extrapolated")."""
    factor = total_voxels / voxels if voxels else float("nan")
    return {
        "name": name,
        "measured_voxels": int(voxels),
        "measured_s": seconds,
        "measured_cpu_s": cpu_s,
        "whole_volume_s": seconds * factor,
        "whole_volume_cpu_s": None if cpu_s is None else cpu_s * factor,
        "extrapolated": voxels < total_voxels,
        "mvoxels_per_s": voxels / seconds / 1e6 if seconds > 0 else float("nan"),
        "note": note,
    }


def dice(pred: np.ndarray, truth: np.ndarray) -> float:
    a, b = int(pred.sum()), int(truth.sum())
    if a + b == 0:
        return 1.0
    return 2.0 * int(np.logical_and(pred, truth).sum()) / (a + b)


def time_svc(ext, svc, limit, label):
    """sklearn decision_function (limited + extrapolated when `limit`), the
    numpy evaluation of the same model, and their agreement."""
    total = ext.voxel_count
    sk_vals, _, sk_s, sk_cpu = classify(ext, lambda x: svc.decision_function(x), limit)
    sk_entry = timing_entry(f"sklearn SVC {label} decision_function", sk_s, sk_vals.size,
                            total, "libsvm, single-threaded", sk_cpu)
    np_vals, _, np_s, np_cpu = classify(ext, lambda x: svc_numpy_decision(svc, x), limit)
    np_entry = timing_entry(f"numpy RBF {label} (same model)", np_s, np_vals.size, total,
                            SVC_NUMPY_NOTE, np_cpu)
    n = sk_vals.size
    agree = {
        "compared_voxels": int(n),
        "max_abs_diff": float(np.max(np.abs(sk_vals - np_vals[:n]))) if n else 0.0,
        "sign_disagreements": int(np.sum((sk_vals > 0) != (np_vals[:n] > 0))),
    }
    return sk_vals, np_vals, [sk_entry, np_entry], agree


def time_mlp(ext, mlp, limit=None):
    total = ext.voxel_count
    sk_vals, _, sk_s, sk_cpu = classify(ext, lambda x: mlp.predict_proba(x)[:, 1], limit)
    sk = timing_entry("sklearn MLP 11-8-1 predict_proba", sk_s, sk_vals.size, total,
                      "float32 input, BLAS", sk_cpu)
    np_vals, _, np_s, np_cpu = classify(ext, lambda x: mlp_numpy_proba(mlp, x), limit)
    npe = timing_entry("numpy MLP 11-8-1 forward", np_s, np_vals.size, total,
                       "float32 x@W1 -> sigmoid -> @W2 -> sigmoid", np_cpu)
    agree = {
        "compared_voxels": int(sk_vals.size),
        "max_abs_diff": float(np.max(np.abs(sk_vals - np_vals))),
        "threshold_disagreements": int(np.sum((sk_vals > 0.5) != (np_vals > 0.5))),
    }
    return sk_vals, np_vals, [sk, npe], agree


# --------------------------------------------------------------------------
# Machine info and output


def machine_info() -> dict:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    info = {
        "cpu_model": cpu,
        "cpu_count": os.cpu_count(),
        "usable_cores": usable,
        "load_average_1_5_15": list(os.getloadavg()),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scikit_learn": sklearn.__version__,
        "nibabel": nib.__version__,
        "platform": platform.platform(),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    try:
        from threadpoolctl import threadpool_info
        info["blas"] = [{k: p.get(k) for k in ("internal_api", "version", "num_threads")}
                        for p in threadpool_info()]
    except ImportError:
        pass
    return info


def print_table(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(f"  {'what':<44} {'measured wall':>17} {'whole vol. wall':>16} "
          f"{'whole vol. CPU':>14} {'Mvox/s':>7}")
    for r in rows:
        meas = f"{r['measured_s']:.3f} s/{r['measured_voxels'] / 1e6:.2f}M"
        extr = " (extr.)" if r["extrapolated"] else ""
        whole = f"{r['whole_volume_s']:.2f} s{extr}"
        cpu = "-" if r["whole_volume_cpu_s"] is None else f"{r['whole_volume_cpu_s']:.2f} s"
        print(f"  {r['name']:<44} {meas:>17} {whole:>16} {cpu:>14} {r['mvoxels_per_s']:>7.2f}")
    print("  (extr.: measured on the first voxels, scaled linearly to the whole volume;"
          " CPU: all threads)")


def write_json(path: str | None, result: dict) -> None:
    if path:
        tmp = f"{path}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
        print(f"\nwrote {path}")


# --------------------------------------------------------------------------
# Modes


def run_volume(args) -> dict:
    data, spacing, _ = load_volume(args.volume)
    t0 = time.perf_counter()
    ext = FeatureExtractor(data, spacing)
    normalise_s = time.perf_counter() - t0
    labels = load_labels(args.labels, ext.dims)
    truth = None
    if args.truth:
        tdata, _, _ = load_volume(args.truth)
        if tuple(tdata.shape) != ext.dims:
            raise BenchError(f"{args.truth}: truth grid {tdata.shape} differs from {ext.dims}")
        mask = tdata > 0 if args.truth_positive else tdata == args.truth_label
        truth = mask.ravel(order="F")
    total = ext.voxel_count
    print(f"volume {args.volume}: {ext.dims} spacing {ext.spacing_mm.tolist()} mm, "
          f"{total / 1e6:.2f}M voxels; p01 {ext.stats['p01']} p99 {ext.stats['p99']}")

    result = {"mode": "volume", "machine": machine_info(), "volume": args.volume,
              "labels": args.labels, "truth": args.truth, "dims": list(ext.dims),
              "spacing_mm": ext.spacing_mm.tolist(), "material": args.material,
              "normalisation": {"offset": float(ext.norm.offset), "scale": float(ext.norm.scale),
                                "stats": ext.stats},
              "normalise_s": normalise_s}
    models = {}
    for name, make, max_samples in (("svc", make_svc, args.max_samples_svm),
                                    ("mlp", lambda: make_mlp(args.mlp_max_iter),
                                     args.max_samples_mlp)):
        inside, outside = gather_sample_indices(labels, args.material, max_samples)
        if inside.size == 0:
            raise BenchError(f"no 'in' paint (label {args.material + 1}) in {args.labels}")
        if outside.size == 0:
            raise BenchError(f"no 'out' paint (label 1 or another material) in {args.labels}")
        x, y = training_set(ext, inside, outside)
        model = make()
        fit_s, converged = fit_timed(model, x, y)
        entry = {"samples_in": int(inside.size), "samples_out": int(outside.size),
                 "train_s": fit_s, "converged": converged}
        if name == "svc":
            entry["support_vectors"] = int(model.n_support_.sum())
            entry["gamma"] = float(model._gamma)
        else:
            entry["iterations"] = int(model.n_iter_)
            entry["max_iter"] = args.mlp_max_iter
        models[name] = (model, entry)
        print(f"{name}: {inside.size} in + {outside.size} out samples, trained in "
              f"{fit_s:.2f} s" + (f", {entry['support_vectors']} SVs" if name == "svc" else
                                  f", {entry['iterations']} iterations")
              + ("" if converged else " (not converged)"))

    svc, svc_entry = models["svc"]
    limit = args.classify_limit_voxels
    sk_vals, np_vals, svc_rows, svc_agree = time_svc(ext, svc, limit, f"({svc_entry['support_vectors']} SVs)")
    if sk_vals.size < total:
        # The rest of the volume from the numpy evaluation of the same model.
        if np_vals.size < total:
            rest, _, rest_s, rest_cpu = classify(ext, lambda x: svc_numpy_decision(svc, x))
            svc_rows[1] = timing_entry(svc_rows[1]["name"], rest_s, total, total,
                                       SVC_NUMPY_NOTE, rest_cpu)
            np_vals = rest
        svc_pred = np_vals > 0
        svc_entry["dice_source"] = "numpy evaluation of the fitted SVC (sklearn ran on a prefix)"
    else:
        svc_pred = sk_vals > 0
        svc_entry["dice_source"] = "sklearn decision_function"
    svc_entry["numpy_vs_sklearn"] = svc_agree

    mlp, mlp_entry = models["mlp"]
    mlp_vals, _, mlp_rows, mlp_agree = time_mlp(ext, mlp)
    mlp_entry["numpy_vs_sklearn"] = mlp_agree
    mlp_pred = mlp_vals > 0.5

    _, feature_s, _, _ = classify(ext, lambda x: x[:, 0])
    rows = [timing_entry("feature extraction (numpy gather)", feature_s, total, total)]
    rows += svc_rows + mlp_rows
    if truth is not None:
        svc_entry["dice"] = dice(svc_pred, truth)
        mlp_entry["dice"] = dice(mlp_pred, truth)
    svc_entry["in_voxels"] = int(svc_pred.sum())
    mlp_entry["in_voxels"] = int(mlp_pred.sum())
    result["models"] = {"svc": svc_entry, "mlp": mlp_entry}
    result["timings"] = rows
    result["machine"]["load_average_after"] = list(os.getloadavg())

    print_table(f"classification of {ext.dims} ({total / 1e6:.2f}M voxels)", rows)
    print("\nmodel   train_s  SVs    in-voxels  Dice")
    for name, e in (("SVC", svc_entry), ("MLP", mlp_entry)):
        d = f"{e['dice']:.4f}" if "dice" in e else "-"
        print(f"  {name}  {e['train_s']:7.2f}  {e.get('support_vectors', '-'):>5}  "
              f"{e['in_voxels']:>9}  {d}")
    print(f"  SVC numpy vs sklearn: {svc_agree}; MLP: {mlp_agree}")
    return result


def two_tissue(dims, seed=0, spacing_mm=(1.0, 1.0, 1.0)):
    """uint8 volume: a bright ellipsoid (tissue A, mean 160) in tissue B (mean
    90) inside air (mean 10), Gaussian noise sd 12; truth 1 = A, 2 = B."""
    rng = np.random.default_rng(seed)
    axes = [np.linspace(-1, 1, d, dtype=np.float32) for d in dims]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    r_outer = gx**2 / 0.85**2 + gy**2 / 0.8**2 + gz**2 / 0.75**2
    r_inner = (gx - 0.1)**2 / 0.45**2 + gy**2 / 0.4**2 + (gz + 0.05)**2 / 0.35**2
    truth = np.zeros(dims, np.uint8)
    truth[r_outer <= 1] = 2
    truth[r_inner <= 1] = 1
    mean = np.choose(truth, [np.float32(10), np.float32(160), np.float32(90)])
    vol = mean + rng.normal(0, 12, dims).astype(np.float32)
    return np.clip(np.round(vol), 0, 255).astype(np.uint8), truth


def disk_labels(shape, strokes, rng, radius=2):
    """Paints disks of `radius` voxels at random points of each mask on the
    three mid slices (x, y and z normal), the count split over the slices.
    strokes: [(mask, label, count)]."""
    labels = np.zeros(shape, np.uint8)
    slices = [s // 2 for s in shape]
    r = radius
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    disk = du**2 + dv**2 <= r * r
    du, dv = du[disk], dv[disk]
    for mask, label, count in strokes:
        per_axis = [count // 3 + (1 if a < count % 3 else 0) for a in range(3)]
        for axis in range(3):
            sl = [slice(None)] * 3
            sl[axis] = slices[axis]
            m2 = mask[tuple(sl)]
            cand = np.argwhere(m2)
            if cand.size == 0 or per_axis[axis] == 0:
                continue
            picks = cand[rng.choice(len(cand), min(per_axis[axis], len(cand)), replace=False)]
            for u, v in picks:
                uu = np.clip(u + du, 0, m2.shape[0] - 1)
                vv = np.clip(v + dv, 0, m2.shape[1] - 1)
                lab2 = labels[tuple(sl)]  # a view
                lab2[uu, vv] = label
    return labels


def make_test_volume(out_dir: str) -> None:
    from scipy import ndimage
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    dims, spacing = (64, 64, 48), (1.0, 1.0, 1.333)
    vol, truth = two_tissue(dims, seed=1)
    affine = np.diag([*spacing, 1.0])
    rng = np.random.default_rng(2)
    a = truth == 1
    a_in = ndimage.binary_erosion(a, iterations=3)
    not_a = ndimage.binary_erosion(~a, iterations=3)
    labels = disk_labels(dims, [(a_in, 2, 18), (not_a, 1, 18)], rng)
    for name, arr in (("volume", vol), ("labels", labels), ("truth", truth)):
        img = nib.Nifti1Image(arr, affine)
        img.header.set_xyzt_units("mm")
        nib.save(img, str(d / f"{name}.nii.gz"))
    print(f"wrote {d}/volume.nii.gz, labels.nii.gz (2 = in, 1 = out), "
          f"truth.nii.gz (1 = inner tissue, use --truth-label 1)")


def make_colin27_labels(args) -> None:
    """Seeded strokes for Colin27: 30 "in" disks inside the brain eroded by 3
    voxels (a radius-2 disk stays inside), 30 "out" disks more than 3 voxels
    from the brain, half of them within 12 voxels of it, on the mid slices."""
    from scipy import ndimage
    if not args.volume or not args.truth:
        raise BenchError("--make-colin27-labels needs --volume and --truth (ch2bet.nii.gz)")
    data, _, img = load_volume(args.volume)
    tdata, _, _ = load_volume(args.truth)
    if tdata.shape != data.shape:
        raise BenchError(f"truth grid {tdata.shape} differs from the volume's {data.shape}")
    brain = tdata > 0 if args.truth_label is None else tdata == args.truth_label
    inside = ndimage.binary_erosion(brain, iterations=3)
    dist = ndimage.distance_transform_edt(~brain)  # voxels to the nearest brain voxel
    near = (dist > 3) & (dist <= 12)
    anywhere = dist > 3
    rng = np.random.default_rng(args.seed)
    labels = disk_labels(data.shape, [(inside, 2, 30), (near, 1, 15), (anywhere, 1, 15)],
                         rng)
    save_like(args.make_colin27_labels, labels, img)
    print(f"wrote {args.make_colin27_labels}: {int((labels == 2).sum())} in, "
          f"{int((labels == 1).sum())} out voxels")


def synthetic_svc(x_pool, y_pool, target_sv, rng):
    """An SVC whose support-vector count lands near `target_sv`: fit on
    m samples with a fraction p of labels flipped (each flip tends to become
    a bounded SV), bisecting on p."""
    m = max(4 * target_sv, 1000)
    idx = rng.choice(len(x_pool), m, replace=False)
    x, y0 = x_pool[idx], y_pool[idx]
    u = rng.random(m)
    best = None
    lo, hi = 0.0, 0.5
    for _ in range(10):
        p = (lo + hi) / 2
        y = np.where(u < p, 1 - y0, y0)
        svc = make_svc()
        fit_s, _ = fit_timed(svc, x, y)
        n_sv = int(svc.n_support_.sum())
        if best is None or abs(n_sv - target_sv) < abs(best[1] - target_sv):
            best = (svc, n_sv, fit_s, p)
        if abs(n_sv - target_sv) <= 0.05 * target_sv:
            break
        lo, hi = (p, hi) if n_sv < target_sv else (lo, p)
    return best


def run_synthetic(args) -> dict:
    n = args.synthetic
    dims = (n, n, n)
    t0 = time.perf_counter()
    vol, truth = two_tissue(dims, seed=3)
    gen_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ext = FeatureExtractor(vol, (1.0, 1.0, 1.0))
    normalise_s = time.perf_counter() - t0
    total = ext.voxel_count
    limit = args.classify_limit_voxels or CHUNK_VOXELS
    print(f"synthetic {dims}: {total / 1e6:.2f}M voxels (generated in {gen_s:.1f} s); "
          f"SVC classification on the first {min(limit, total) / 1e6:.2f}M voxels, extrapolated")
    rng = np.random.default_rng(4)
    pool = rng.choice(total, 20_000, replace=False)
    x_pool = ext.at(pool)
    y_pool = (truth.ravel(order="F")[pool] == 1).astype(np.int8)

    rows = []
    _, feature_s, _, _ = classify(ext, lambda x: x[:, 0])
    rows.append(timing_entry("feature extraction (numpy gather)", feature_s, total, total))

    mlp = make_mlp()
    mlp_fit_s, mlp_conv = fit_timed(mlp, x_pool[:4000], y_pool[:4000])
    _, _, mlp_rows, mlp_agree = time_mlp(ext, mlp)
    rows += mlp_rows
    models = {"mlp": {"train_s": mlp_fit_s, "converged": mlp_conv, "samples": 4000,
                      "numpy_vs_sklearn": mlp_agree}}
    for target in (100, 800):
        svc, n_sv, fit_s, p = synthetic_svc(x_pool, y_pool, target, rng)
        print(f"SVC target {target} SVs: {n_sv} SVs (label noise {p:.3f}, fit {fit_s:.2f} s)")
        _, _, svc_rows, agree = time_svc(ext, svc, limit, f"({n_sv} SVs)")
        rows += svc_rows
        models[f"svc_{target}"] = {"support_vectors": n_sv, "train_s": fit_s,
                                   "label_noise": p, "numpy_vs_sklearn": agree}
    print_table(f"synthetic {dims} classification ({total / 1e6:.2f}M voxels)", rows)
    info = machine_info()
    info["load_average_after"] = list(os.getloadavg())
    return {"mode": "synthetic", "machine": info, "dims": list(dims),
            "normalise_s": normalise_s, "models": models, "timings": rows}


def self_test() -> None:
    rng = np.random.default_rng(5)
    # Nearest rank as in volpaint's stats test: 0..999 -> p01 9, p99 989.
    s = nearest_rank_stats(np.arange(1000, dtype=np.float32))
    assert (s["p01"], s["p99"]) == (9.0, 989.0), s
    # Anisotropic, with NaN/Inf and a dimension of 2 to exercise every border.
    dims = (7, 5, 2)
    v = rng.normal(100, 30, dims).astype(np.float32)
    v[1, 2, 0], v[3, 1, 1], v[6, 4, 1] = np.nan, np.inf, -np.inf
    spacing = (0.7, 1.0, 2.5)
    a = FeatureExtractor(v, spacing).range(0, v.size)
    b = features_by_padding(v, spacing)
    assert np.all(np.isfinite(a)), "non-finite feature"
    assert np.array_equal(a, b), f"implementations differ by {np.max(np.abs(a - b))}"
    # Spot values: voxel (1, 2, 0) is NaN -> 0; the +x neighbour of x = 6 is itself.
    i = 1 + 7 * 2
    assert a[i, 0] == 0.0
    last = 6 + 7 * (3 + 5 * 1)
    assert a[last, 3] == a[last, 0] and a[last, 8] == 1.0 and a[last, 10] == 1.0
    # A unit step between neighbours along the finest axis gives gradient 0.5:
    # n steps 0 -> 1 -> 1 in x with spacing 1: (1 - 0) * 0.5 / 1 * 1 = 0.5.
    step = np.zeros((3, 3, 3), np.float32)
    step[1:] = 1.0
    g = FeatureExtractor(step, (1.0, 2.0, 2.0)).at(np.array([1 + 3 * 1 + 9 * 1]))[0, 1]
    assert g == np.float32(0.5), g
    # numpy forward passes against sklearn. Tolerances: float32 evaluation of
    # float64 models; decision values are O(1) sums of <= 300 terms, so 1e-3
    # absolute is ~1000x the expected float32 error yet far below any margin.
    x = rng.random((600, N_FEATURES), dtype=np.float32)
    y = (x[:, 0] + 0.3 * x[:, 1] > 0.65).astype(np.int8)
    svc = make_svc().fit(x, y)
    d = svc_numpy_decision(svc, x)
    assert np.max(np.abs(d - svc.decision_function(x))) < 1e-3
    assert np.array_equal(svc.predict(x) == 1, d > 0) or \
        np.sum((svc.predict(x) == 1) != (d > 0)) <= 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        mlp = make_mlp().fit(x, y)
    # Probabilities in [0, 1]; float32 vs float64 differ by ~1e-7.
    assert np.max(np.abs(mlp_numpy_proba(mlp, x) - mlp.predict_proba(x)[:, 1])) < 1e-5
    # Balanced subsample: 10 in, 100 out, budget 40 -> 10 in + 30 out.
    flat = np.zeros(200, np.uint8)
    flat[:10], flat[50:100], flat[100:150] = 2, 1, 3
    lab = flat.reshape((20, 10, 1), order="F")
    inside, outside = gather_sample_indices(lab, 1, 40)
    assert inside.size == 10 and outside.size == 30 and np.all(np.diff(outside) > 0)
    assert set(outside) <= set(range(50, 150))
    inside, outside = gather_sample_indices(lab, 2, 40)  # material 2: label 3 is in
    assert inside.size == 20 and outside.size == 20 and set(inside) <= set(range(100, 150))
    print("self-test passed")


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--volume")
    p.add_argument("--labels")
    p.add_argument("--truth")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--truth-label", type=int, help="truth voxels equal to K are 'in'")
    g.add_argument("--truth-positive", action="store_true", help="truth voxels > 0 are 'in'")
    p.add_argument("--material", type=int, default=1)
    p.add_argument("--max-samples-svm", type=int, default=DEFAULT_MAX_SAMPLES_SVM)
    p.add_argument("--max-samples-mlp", type=int, default=DEFAULT_MAX_SAMPLES_MLP)
    p.add_argument("--mlp-max-iter", type=int, default=500,
                   help="MLPClassifier max_iter (epochs); 500 is the baseline")
    p.add_argument("--classify-limit-voxels", type=int,
                   help="run the SVC on the first N voxels only and extrapolate")
    p.add_argument("--json")
    p.add_argument("--synthetic", type=int, metavar="N", help="timing only, N^3 volume")
    p.add_argument("--make-colin27-labels", metavar="OUT")
    p.add_argument("--make-test-volume", metavar="DIR")
    p.add_argument("--seed", type=int, default=27)
    p.add_argument("--self-test", action="store_true")
    args = p.parse_args(argv)
    if not 1 <= args.material <= 254:
        p.error("--material must be 1..254")
    for name in ("max_samples_svm", "max_samples_mlp", "mlp_max_iter", "classify_limit_voxels",
                 "synthetic"):
        v = getattr(args, name)
        if v is not None and v < 2:
            p.error(f"--{name.replace('_', '-')} must be at least 2")
    if args.truth and args.truth_label is None and not args.truth_positive \
            and not args.make_colin27_labels:
        p.error("--truth needs --truth-label K or --truth-positive")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        if args.self_test:
            self_test()
            return 0
        if args.make_test_volume:
            make_test_volume(args.make_test_volume)
            return 0
        if args.make_colin27_labels:
            make_colin27_labels(args)
            return 0
        if args.synthetic:
            result = run_synthetic(args)
        elif args.volume and args.labels:
            result = run_volume(args)
        else:
            raise BenchError("give --volume and --labels, --synthetic N, --make-test-volume DIR, "
                             "--make-colin27-labels OUT or --self-test")
        write_json(args.json, result)
        return 0
    except BenchError as e:
        print(f"bench_sklearn: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
