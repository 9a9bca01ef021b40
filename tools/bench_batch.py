#!/usr/bin/env python3
"""Batch-output benchmark (issue 15, BENCHMARKS.md "Batch output").

End-to-end `volpaint classify` of a 256³ u8 phantom with a saved MLP 11-8-1,
to .nii and .nii.gz with each certainty type, side by side with a baseline
build and with the compute-only C loop in tools/c_classify (same features,
same network), all in one run, interleaved so that machine noise hits every
configuration alike. Also: fsync of a 67 MB file and of its folder, gzip
level 1 against 6 on the real certainty bytes (Python's zlib: ratios, and
speed relative to each other), and the C loop's output checked against
volpaint's.

Usage: tools/bench_batch.py --volpaint target/release/volpaint
           [--baseline /tmp/volpaint-base] [--size 256] [--reps 5]
           [--work DIR] [--json OUT.json]
Needs a C compiler with OpenMP (gcc) and numpy.
"""
import argparse
import gzip
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zlib

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(cmd, env=None, quiet=True):
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    dt = time.perf_counter() - t
    if p.returncode != 0:
        sys.exit(f"failed: {' '.join(cmd)}\n{p.stdout}\n{p.stderr}")
    if not quiet:
        print(p.stdout, end="")
    return dt, p.stdout + p.stderr


def read_nifti_f32(path):
    """Certainty as float (applies scl_slope), via nibabel if present, else
    our own reading of a plain little-endian NIfTI-1 .nii."""
    try:
        import nibabel

        return np.asarray(nibabel.load(path).get_fdata(dtype=np.float32)).ravel(order="F")
    except ImportError:
        raw = open(path, "rb").read()
        off = int(np.frombuffer(raw[108:112], "<f4")[0])
        return np.frombuffer(raw[off:], "<f4")


def c_params(model_path, volume_hdr):
    """The C loop's parameter file from a volpaint model (MLP, paper inputs)."""
    m = json.load(open(model_path))
    spec = m["features"]
    mlp = m["materials"][0]["classifier"]
    assert mlp["kind"] == "mlp" and spec["inputs"]["position"] == "grid", "paper inputs, MLP"
    norm = spec["norm"][0]
    dims, spacing = volume_hdr
    h = [0.5 / s for s in spacing]
    p = [1.0 / (d - 1) if d > 1 else 0.0 for d in dims]
    vals = [mlp["n_inputs"], mlp["hidden"], norm["offset"], norm["scale"], -0.5, 1.5,
            spec["gradient_scale"], *h, *p, *mlp["w1"], *mlp["b1"], *mlp["w2"], mlp["b2"]]
    return " ".join(repr(float(v)) if not isinstance(v, int) else str(v) for v in vals)


def nifti_geometry(path):
    raw = open(path, "rb").read(352)
    dim = np.frombuffer(raw[40:56], "<i2")
    pixdim = np.frombuffer(raw[76:108], "<f4")
    return [int(d) for d in dim[1:4]], [float(s) for s in pixdim[1:4]]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--volpaint", default=os.path.join(ROOT, "target/release/volpaint"))
    ap.add_argument("--baseline")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--work")
    ap.add_argument("--json")
    a = ap.parse_args()
    work = a.work or tempfile.mkdtemp(prefix="bench_batch_")
    os.makedirs(work, exist_ok=True)
    vp = os.path.abspath(a.volpaint)
    print(f"== machine: {os.cpu_count()} cores, load {os.getloadavg()}, {time.strftime('%F')}")

    ph = os.path.join(work, "phantom")
    run([vp, "phantom", "--size", str(a.size), "--out", ph, "--force"])
    vol_gz = os.path.join(ph, "phantom.nii.gz")
    vol = os.path.join(ph, "phantom.nii")
    with gzip.open(vol_gz, "rb") as src, open(vol, "wb") as dst:
        shutil.copyfileobj(src, dst)
    model = os.path.join(work, "mlp.json")
    run([vp, "train", "--volume", vol_gz, "--labels", os.path.join(ph, "labels.nii.gz"),
         "--classifier", "mlp", "--hidden", "8", "--material", "1", "--out", model])

    # The C loop: compiled here, so -march=native is this machine.
    cbin = os.path.join(work, "classify_c")
    subprocess.run(["cc", "-O3", "-march=native", "-ffast-math", "-fopenmp", "-o", cbin,
                    os.path.join(ROOT, "tools/c_classify/classify.c"), "-lm"], check=True)
    params = os.path.join(work, "params.txt")
    open(params, "w").write(c_params(model, nifti_geometry(vol)))
    c_out = os.path.join(work, "c_out.f32")
    env = dict(os.environ, OMP_NUM_THREADS="2")
    c_runs = []

    def cfg(build, binary, out, dtype=None, gz_in=False, no_sync=False):
        return dict(build=build, binary=binary, output=out, dtype=dtype,
                    input=".nii.gz" if gz_in else ".nii", no_sync=no_sync)

    configs = [cfg("new", vp, ".nii"), cfg("new", vp, ".nii", no_sync=True),
               cfg("new", vp, ".nii", "u16"), cfg("new", vp, ".nii.gz"),
               cfg("new", vp, ".nii.gz", no_sync=True), cfg("new", vp, ".nii.gz", "f32"),
               cfg("new", vp, ".nii.gz", "u8"), cfg("new", vp, ".nii", gz_in=True)]
    if a.baseline:
        base = os.path.abspath(a.baseline)
        configs += [cfg("base", base, ".nii"), cfg("base", base, ".nii.gz"),
                    cfg("base", base, ".nii", gz_in=True)]
    for k, c in enumerate(configs):
        c["out_path"] = os.path.join(work, f"out{k}_{c['build']}{c['output']}")
        c["runs"] = []
    for rep in range(a.reps):
        _, out = run([cbin, vol, params, c_out if rep == 0 else "-", "3"], env=env)
        c_runs.append(json.loads(out.strip().splitlines()[-1])["best_s"])
        for c in configs:
            src = vol_gz if c["input"] == ".nii.gz" else vol
            cmd = [c["binary"], "classify", "--model", model, "--volume", src,
                   "--out", c["out_path"], "--device", "cpu"]
            if c["dtype"]:
                cmd += ["--out-dtype", c["dtype"]]
            if c["no_sync"]:
                cmd += ["--no-sync"]
            dt, _ = run(cmd)
            c["runs"].append(dt)
            c["bytes"] = os.path.getsize(c["out_path"])

    c_best = min(c_runs)
    print(f"\nC loop (compute only, {env['OMP_NUM_THREADS']} threads): best {c_best*1e3:.1f} ms "
          f"(all: {', '.join(f'{t*1e3:.0f}' for t in c_runs)})")
    ours = read_nifti_f32(configs[0]["out_path"])
    theirs = np.fromfile(c_out, "<f4")
    diff = float(np.max(np.abs(ours - theirs)))
    print(f"C loop vs volpaint certainty: max |diff| {diff:.2e} over {ours.size} voxels")
    rows = []
    print(f"\n{'build':5} {'input':7} {'output':7} {'dtype':5} {'sync':4} {'median s':>9} "
          f"{'best s':>7} {'× C':>6} {'MB':>7}")
    for c in configs:
        ts = c["runs"]
        med, best = statistics.median(ts), min(ts)
        dt_name = c["dtype"] or ("f32" if c["build"] == "base" or c["output"] == ".nii" else "u16")
        sync = "no" if c["no_sync"] else "yes"
        rows.append(dict(build=c["build"], input=c["input"], output=c["output"], dtype=dt_name,
                         sync=not c["no_sync"], median_s=med, best_s=best,
                         ratio_to_c=med / c_best, bytes=c["bytes"], runs=ts))
        print(f"{c['build']:5} {c['input']:7} {c['output']:7} {dt_name:5} {sync:4} {med:9.3f} "
              f"{best:7.3f} {med/c_best:6.1f} {c['bytes']/1e6:7.1f}")

    # Durability: what fsync of the file and of its folder costs.
    blob = os.urandom(67 << 20)
    fs = []
    for _ in range(3):
        p = os.path.join(work, "fsync_probe.bin")
        t0 = time.perf_counter()
        with open(p, "wb") as f:
            f.write(blob)
            f.flush()
            t1 = time.perf_counter()
            os.fsync(f.fileno())
            t2 = time.perf_counter()
        d = os.open(work, os.O_RDONLY)
        os.fsync(d)
        os.close(d)
        t3 = time.perf_counter()
        fs.append((t1 - t0, t2 - t1, t3 - t2))
        os.remove(p)
    fsync = dict(write_s=min(x[0] for x in fs), fsync_file_s=min(x[1] for x in fs),
                 fsync_dir_s=min(x[2] for x in fs))
    print(f"\nfsync, 67 MB: write {fsync['write_s']:.3f} s, fsync file {fsync['fsync_file_s']:.3f} s, "
          f"fsync folder {fsync['fsync_dir_s']*1e3:.2f} ms (best of 3)")

    # gzip level 1 against 6 on the real certainty bytes.
    levels = {}
    for dtype, scale in (("f32", None), ("u16", 65535.0), ("u8", 255.0)):
        if scale is None:
            b = ours.astype("<f4").tobytes()
        else:
            b = np.round(np.clip(ours, 0, 1) * scale).astype("<u2" if scale > 255 else "u1").tobytes()
        for level in (1, 6):
            t0 = time.perf_counter()
            z = zlib.compress(b, level)
            levels[f"{dtype}@{level}"] = dict(raw=len(b), compressed=len(z),
                                              seconds=time.perf_counter() - t0)
    print("\nzlib (single thread) on this certainty:")
    for k, v in levels.items():
        print(f"  {k:7} {v['raw']/1e6:6.1f} MB → {v['compressed']/1e6:6.2f} MB in {v['seconds']:.3f} s")
    print(f"\nload average after: {os.getloadavg()}")
    if a.json:
        json.dump(dict(c_best_s=c_best, c_runs=c_runs, c_max_abs_diff=diff, rows=rows,
                       fsync=fsync, zlib=levels, load=os.getloadavg(),
                       date=time.strftime('%F')), open(a.json, "w"), indent=1)


if __name__ == "__main__":
    main()
