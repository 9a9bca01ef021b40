#!/usr/bin/env python3
"""Writes small NIfTI-1, NIfTI-2 and FreeSurfer MGH/MGZ fixtures with nibabel
(an independent implementation) into tests/fixtures/nifti/, plus
expected.json: for each file nibabel's own
reading of it (affine, zooms, shape, scaled voxel values in x-fastest order).
tests/volume_io.rs checks volpaint's reader against these expectations.

    pip install nibabel && python3 tools/make_nifti_fixtures.py
"""
import json
import os
import struct

import nibabel as nib
import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "nifti")


def rot(axis, deg):
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    m = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def oblique(spacing, offset, flip=False):
    a = rot("z", 30) @ rot("x", 10) @ np.diag(list(spacing) + [1])
    if flip:
        a = a @ np.diag([1, 1, -1, 1])
    a[:3, 3] = offset
    return a


def ramp(shape, dtype, scale=1, bias=0):
    x, y, z = np.meshgrid(*[np.arange(n) for n in shape[:3]], indexing="ij")
    return (bias + scale * (x + 10 * y + 100 * z)).astype(dtype)


def expected(path):
    img = nib.load(path)
    data = np.asarray(img.dataobj)
    if data.dtype.names:  # RGB24: structured (R, G, B)
        flat = np.stack([data[n] for n in data.dtype.names], axis=-1)
        # Interleaved r, g, b per voxel, voxels x fastest.
        values = flat.reshape(-1, 3, order="F").tolist()
        values = [v for rgb in values for v in rgb]
    else:
        values = img.get_fdata(dtype=np.float64).reshape(-1, order="F").tolist()
    return {
        "shape": [int(n) for n in img.shape],
        "affine": img.affine.tolist(),
        "zooms": [float(z) for z in img.header.get_zooms()[:3]],
        "values": values,
    }


def main():
    os.makedirs(OUT, exist_ok=True)
    files = {}

    # int16, oblique, sform + qform, gzip, with an extension (vox_offset > 352).
    aff = oblique((0.8, 1.2, 2.5), (-40.0, 12.5, 7.25))
    img = nib.Nifti1Image(ramp((5, 4, 3), np.int16, bias=-50), aff)
    img.header.set_qform(aff, code=1)
    img.header.set_sform(aff, code=2)
    img.header.extensions.append(nib.nifti1.Nifti1Extension("comment", b"volpaint fixture " * 3))
    files["i16_oblique_ext.nii.gz"] = img

    # float32, qform only, with a reflection (qfac = -1).
    aff = oblique((1.5, 1.0, 2.0), (3.0, -4.0, 5.0), flip=True)
    img = nib.Nifti1Image(ramp((4, 3, 2), np.float32, scale=0.25), None)
    img.header.set_qform(aff, code=1)
    img.header.set_sform(None, code=0)
    files["f32_qform_only_flip.nii"] = img

    # uint8 with scl_slope / scl_inter (patched in below).
    img = nib.Nifti1Image(ramp((3, 3, 2), np.uint8), np.diag([2.0, 2.0, 3.0, 1.0]))
    files["u8_scaled.nii"] = img

    # RGB24.
    rgb_dtype = np.dtype([("R", "u1"), ("G", "u1"), ("B", "u1")])
    base = ramp((3, 2, 2), np.uint8)
    rgb = np.zeros(base.shape, dtype=rgb_dtype)
    rgb["R"], rgb["G"], rgb["B"] = base, 255 - base, (base.astype(np.int64) * 3 % 256).astype(np.uint8)
    files["rgb24.nii"] = nib.Nifti1Image(rgb, np.diag([0.5, 0.5, 0.5, 1.0]))

    # Big-endian float64.
    hdr = nib.Nifti1Header(endianness=">")
    hdr.set_data_dtype(">f8")
    img = nib.Nifti1Image(ramp((3, 2, 2), ">f8", scale=1.5, bias=-1e3), np.diag([1.0, 2.0, 3.0, 1.0]), header=hdr)
    files["f64_big_endian.nii"] = img

    # int32 and uint16.
    files["i32.nii"] = nib.Nifti1Image(ramp((3, 2, 2), np.int32, scale=1000, bias=-70000), np.eye(4))
    files["u16.nii.gz"] = nib.Nifti1Image(ramp((3, 2, 2), np.uint16, scale=300), np.eye(4))

    # 4-D float32: two channels.
    four = np.stack([ramp((3, 2, 2), np.float32, 0.01), ramp((3, 2, 2), np.float32, -0.01, 1.0)], axis=-1)
    files["f32_two_channels.nii.gz"] = nib.Nifti1Image(four, np.diag([1.0, 1.0, 2.0, 1.0]))

    # NIfTI-2: oblique int16 with an extension, big-endian float32 gzip,
    # a uint8 .hdr/.img pair, and two float32 channels.
    aff = oblique((0.7, 0.9, 3.0), (12.0, -30.5, 4.0))
    img = nib.Nifti2Image(ramp((5, 4, 3), np.int16, bias=-20), aff)
    img.header.set_qform(aff, code=1)
    img.header.set_sform(aff, code=4)
    img.header.extensions.append(nib.nifti1.Nifti1Extension("comment", b"volpaint nifti2 " * 2))
    files["n2_i16_oblique_ext.nii"] = img
    hdr = nib.Nifti2Header(endianness=">")
    hdr.set_data_dtype(">f4")
    aff = oblique((1.0, 1.5, 2.0), (-1.0, 2.0, -3.0), flip=True)
    img = nib.Nifti2Image(ramp((4, 3, 2), ">f4", scale=0.5, bias=-3), None, header=hdr)
    img.header.set_qform(aff, code=1)
    img.header.set_sform(None, code=0)
    files["n2_f32_big_endian_qform.nii.gz"] = img
    files["n2_u8_pair.hdr"] = nib.Nifti2Pair(ramp((3, 3, 2), np.uint8), np.diag([2.0, 2.0, 3.0, 1.0]))
    four = np.stack([ramp((3, 2, 2), np.float32, 0.02), ramp((3, 2, 2), np.float32, -0.02, 1.0)], axis=-1)
    files["n2_f32_two_channels.nii"] = nib.Nifti2Image(four, np.diag([1.0, 1.0, 2.0, 1.0]))
    files["n1_i16_pair.hdr"] = nib.Nifti1Pair(ramp((3, 2, 2), np.int16, scale=-7), np.diag([1.0, 2.0, 3.0, 1.0]))

    # FreeSurfer MGH/MGZ: every type, oblique direction cosines, two frames,
    # and a header without goodRASFlag (patched below).
    aff = oblique((1.0, 1.25, 0.9), (-60.0, 80.0, 20.0))
    files["mgh_u8.mgh"] = nib.MGHImage(ramp((4, 3, 2), np.uint8), aff)
    files["mgh_i16.mgz"] = nib.MGHImage(ramp((4, 3, 2), np.int16, scale=-3), np.diag([-1.0, 1.0, 1.0, 1.0]))
    files["mgh_i32.mgz"] = nib.MGHImage(ramp((3, 3, 2), np.int32, scale=1000, bias=-70000), aff)
    files["mgh_f32_oblique.mgz"] = nib.MGHImage(ramp((5, 4, 3), np.float32, scale=0.125, bias=-2), aff)
    files["mgh_u16.mgh"] = nib.MGHImage(ramp((3, 2, 2), np.uint16, scale=300), np.eye(4))
    frames = np.stack([ramp((3, 2, 2), np.float32, 0.5), ramp((3, 2, 2), np.float32, -0.5, 9.0)], axis=-1)
    files["mgh_f32_two_frames.mgz"] = nib.MGHImage(frames, aff)
    files["mgh_no_ras.mgh"] = nib.MGHImage(ramp((4, 3, 2), np.uint8), aff)

    for name, img in files.items():
        if name == "u8_scaled.nii":
            img.header.set_slope_inter(1.0, 0.0)
        path = os.path.join(OUT, name)
        nib.save(img, path)

    # Patch a real slope/intercept into the uint8 file (nibabel would pick its own).
    path = os.path.join(OUT, "u8_scaled.nii")
    with open(path, "r+b") as f:
        f.seek(112)
        f.write(struct.pack("<ff", 0.5, -3.0))

    # goodRASFlag = 0: readers must fall back to FreeSurfer's default geometry.
    path = os.path.join(OUT, "mgh_no_ras.mgh")
    with open(path, "r+b") as f:
        f.seek(28)
        f.write(struct.pack(">h", 0))

    exp = {name: expected(os.path.join(OUT, name)) for name in sorted(files)}
    with open(os.path.join(OUT, "expected.json"), "w") as f:
        json.dump(exp, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
