#!/usr/bin/env bash
# Fetches the Colin27 T1 MRI (ch2.nii.gz) and its brain-extracted version
# (ch2bet.nii.gz) from Debian's mricron-data package into data/colin27/
# (or $1). Never committed. Idempotent; exits 1 with a message when the
# package cannot be had.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
dest="${1:-$here/data/colin27}"
if [ -s "$dest/ch2.nii.gz" ] && [ -s "$dest/ch2bet.nii.gz" ]; then
  echo "$dest"
  exit 0
fi
mkdir -p "$dest"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
chmod 777 "$work" # apt's sandbox user must be able to write the download
cd "$work"
if ! apt-get download mricron-data >/dev/null 2>&1; then
  # The package lists may be missing on a fresh machine.
  (apt-get update -qq >/dev/null 2>&1 || true)
  if ! apt-get download mricron-data >/dev/null 2>&1; then
    echo "fetch_colin27: could not download Debian package mricron-data" >&2
    exit 1
  fi
fi
dpkg-deb -x mricron-data_*.deb extracted
for f in ch2.nii.gz ch2bet.nii.gz; do
  src="extracted/usr/share/mricron/templates/$f"
  [ -s "$src" ] || { echo "fetch_colin27: $f missing from mricron-data" >&2; exit 1; }
  cp "$src" "$dest/$f.tmp" && mv "$dest/$f.tmp" "$dest/$f"
done
echo "$dest"
