#!/usr/bin/env python3
"""Generate reference fixtures for tests/svm.rs with scikit-learn's SVC
(libsvm inside): small binary problems, the fitted dual coefficients, support
indices, intercept and decision values on test points.

Feature values are quantised to multiples of 1/1024 so that they are exact in
f32, f64 and short decimal text: the Rust side trains on the very same numbers.

Usage: pip install scikit-learn numpy && python3 tools/gen_svm_fixtures.py
Writes tests/fixtures/svm/<name>.json.
"""
import json
import os

import numpy as np
import sklearn
from sklearn.svm import SVC

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "svm")
Q = 1024.0


def quantise(a):
    return np.round(np.asarray(a, dtype=np.float64) * Q) / Q


def xor2d(rng):
    x = rng.uniform(-1.0, 1.0, size=(40, 2))
    y = ((x[:, 0] > 0) ^ (x[:, 1] > 0)).astype(int)
    g = np.linspace(-1.2, 1.2, 15)
    test = np.array([[a, b] for a in g for b in g])
    return x, y, test


def blobs11(rng):
    n = 200
    y = (np.arange(n) % 2).astype(int)
    centers = np.stack([np.full(11, 0.35), np.full(11, 0.65)])
    x = centers[y] + rng.normal(0.0, 0.18, size=(n, 11))
    test = rng.uniform(0.0, 1.0, size=(100, 11))
    return x, y, test


def duplicates(rng):
    # Two overlapping 2-D clouds plus exact duplicates with opposite labels.
    x = rng.normal(0.0, 1.0, size=(24, 2))
    y = (x[:, 0] + 0.5 * rng.normal(size=24) > 0).astype(int)
    dup = x[:6].copy()
    x = np.vstack([x, dup])
    y = np.concatenate([y, 1 - y[:6]])
    g = np.linspace(-2.5, 2.5, 11)
    test = np.array([[a, b] for a in g for b in g])
    return x, y, test


PROBLEMS = [
    # name, generator, C, gamma (None = 'scale')
    ("xor2d", xor2d, 1.0, None),
    ("xor2d_c100", xor2d, 100.0, 4.0),
    ("blobs11", blobs11, 1.0, None),
    ("duplicates", duplicates, 10.0, 0.5),
]


def main():
    os.makedirs(OUT, exist_ok=True)
    for name, gen, c, gamma in PROBLEMS:
        rng = np.random.default_rng(20051)
        x, y, test = gen(rng)
        x, test = quantise(x), quantise(test)
        clf = SVC(C=c, kernel="rbf", gamma="scale" if gamma is None else gamma,
                  tol=1e-3, shrinking=False, cache_size=200)
        clf.fit(x, y)
        assert list(clf.classes_) == [0, 1]
        doc = {
            "generator": "tools/gen_svm_fixtures.py",
            "sklearn_version": sklearn.__version__,
            "name": name,
            "n_features": int(x.shape[1]),
            "c": c,
            "gamma_param": "scale" if gamma is None else gamma,
            "gamma": float(clf._gamma),
            "x": x.ravel().tolist(),
            "y": y.tolist(),
            "support": clf.support_.tolist(),
            "dual_coef": clf.dual_coef_.ravel().tolist(),
            "intercept": float(clf.intercept_[0]),
            "train_decision": clf.decision_function(x).tolist(),
            "test_x": test.ravel().tolist(),
            "test_decision": clf.decision_function(test).tolist(),
        }
        path = os.path.join(OUT, f"{name}.json")
        with open(path, "w") as f:
            json.dump(doc, f, separators=(",", ":"))
        print(f"{path}: {len(y)} samples, {len(clf.support_)} SVs, "
              f"gamma {clf._gamma:.6g}, {os.path.getsize(path)} bytes")


if __name__ == "__main__":
    main()
