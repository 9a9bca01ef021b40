#!/usr/bin/env python3
"""Cross-checks NIfTI files written by volpaint against nibabel.

    python3 tools/check_with_nibabel.py expected.json

expected.json (written by the ignored test `written_files_open_in_nibabel`
in tests/volume_io.rs) maps file paths to the affine, shape and values
volpaint meant to write. Exits non-zero on any mismatch.
"""
import json
import sys

import nibabel as nib
import numpy as np


def main():
    with open(sys.argv[1]) as f:
        spec = json.load(f)
    bad = 0
    for path, exp in spec.items():
        img = nib.load(path)
        hdr = img.header
        sform, scode = hdr.get_sform(coded=True)
        qform, qcode = hdr.get_qform(coded=True)
        want = np.array(exp["affine"])
        data = np.asarray(img.dataobj)
        if data.dtype.names:
            data = np.stack([data[n] for n in data.dtype.names], axis=-1)
            values = data.reshape(-1, 3, order="F").reshape(-1)
        else:
            values = data.reshape(-1, order="F")
        checks = {
            "sform code 2": int(scode) == 2,
            "qform code 2": int(qcode) == 2,
            "sform": np.allclose(sform, want, rtol=1e-5, atol=1e-5),
            "qform": np.allclose(qform, want, rtol=1e-5, atol=1e-5),
            "shape": list(img.shape) == exp["shape"],
            "values": np.allclose(
                values.astype(np.float64), exp["values"], rtol=1e-7, atol=exp.get("atol", 0.0)
            ),
            "version": int(hdr["sizeof_hdr"]) == {1: 348, 2: 540}[exp.get("version", 1)],
        }
        failed = [k for k, ok in checks.items() if not ok]
        print(f"{path}: {'ok' if not failed else 'FAILED ' + ', '.join(failed)}")
        bad += bool(failed)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
