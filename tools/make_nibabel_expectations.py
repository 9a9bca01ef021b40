#!/usr/bin/env python3
"""Records nibabel's reading of nibabel's own test images (fetched by
tools/fetch_nibabel_data.sh) in tests/fixtures/nibabel_data.json: shape,
affine, spatial zooms, and the scaled voxel values summarised as count, sum,
sum of squares, min, max and 97 samples at evenly spaced x-fastest indices.
Files whose voxels nibabel cannot read (a lone .hdr) are recorded as such.

    pip install nibabel && tools/fetch_nibabel_data.sh && python3 tools/make_nibabel_expectations.py
"""
import json
import os

import nibabel as nib
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "..", "data", "nibabel")
OUT = os.path.join(HERE, "..", "tests", "fixtures", "nibabel_data.json")


def main():
    version = open(os.path.join(DATA, ".version")).read().strip()
    out = {"nibabel_version": version, "files": {}}
    for name in sorted(os.listdir(DATA)):
        if name.startswith("."):
            continue
        path = os.path.join(DATA, name)
        img = nib.load(path)
        entry = {
            "shape": [int(n) for n in img.shape],
            "affine": img.affine.tolist(),
            "zooms": [float(z) for z in img.header.get_zooms()[:3]],
        }
        try:
            values = img.get_fdata(dtype=np.float64).reshape(-1, order="F")
        except (FileNotFoundError, OSError) as e:
            entry["unreadable"] = type(e).__name__
        else:
            idx = np.linspace(0, values.size - 1, 97).round().astype(np.int64)
            entry.update(
                count=int(values.size),
                sum=float(values.sum()),
                sumsq=float((values**2).sum()),
                min=float(values.min()),
                max=float(values.max()),
                sample_index=idx.tolist(),
                sample=values[idx].tolist(),
            )
        out["files"][name] = entry
    with open(OUT, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
