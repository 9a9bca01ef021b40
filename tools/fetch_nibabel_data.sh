#!/usr/bin/env bash
# Fetches nibabel's own test images (nibabel/tests/data in the nibabel
# wheel from PyPI) into data/nibabel/ (or $1): a peer's corpus of NIfTI-1,
# NIfTI-2 and MGZ files that tests/volume_io.rs holds our readers against
# (tests/fixtures/nibabel_data.json has nibabel's reading of each, made by
# tools/make_nibabel_expectations.py). Never committed. Idempotent; exits 1
# with a message when the wheel cannot be had. Pinned: the expectations
# belong to this release's files.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
dest="${1:-$here/data/nibabel}"
version=5.5.0
files=(example_nifti2.nii.gz test.mgz anatomical.nii functional.nii example4d.nii.gz
       standard.nii.gz reoriented_anat_moved.nii nifti1.hdr nifti2.hdr)
if [ -s "$dest/.version" ] && [ "$(cat "$dest/.version")" = "$version" ]; then
  echo "$dest"
  exit 0
fi
mkdir -p "$dest"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
if ! python3 -m pip download "nibabel==$version" --no-deps -d "$work" -q >/dev/null 2>&1; then
  echo "fetch_nibabel_data: could not download nibabel $version from PyPI" >&2
  exit 1
fi
python3 - "$work"/nibabel-"$version"-*.whl "$dest" "${files[@]}" <<'PY'
import os, sys, zipfile
wheel, dest, names = sys.argv[1], sys.argv[2], sys.argv[3:]
with zipfile.ZipFile(wheel) as z:
    for n in names:
        data = z.read("nibabel/tests/data/" + n)
        tmp = os.path.join(dest, n + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, os.path.join(dest, n))
PY
echo "$version" > "$dest/.version"
echo "$dest"
