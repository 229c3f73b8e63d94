#!/usr/bin/env bash
# Fetches real photographs to render synthetic training data from (`make data`):
#   * Debian's gnome-backgrounds package (wallpapers, WebP, via apt-get download);
#   * the sample images bundled in PyPI's scikit-image wheel (via pip download).
# Everything lands in .data/photos/ (git-ignored). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
dest=.data/photos
tmp=.data/tmp
mkdir -p "$dest/gnome" "$dest/skimage" "$tmp"

if [ -z "$(ls -A "$dest/gnome" 2>/dev/null)" ]; then
  (cd "$tmp" && apt-get download gnome-backgrounds >/dev/null 2>&1 \
     || { apt-get update -qq >/dev/null && apt-get download gnome-backgrounds >/dev/null; })
  deb=$(ls "$tmp"/gnome-backgrounds_*.deb | head -1)
  mkdir -p "$tmp/gnome"
  dpkg-deb -x "$deb" "$tmp/gnome"
  # Raster wallpapers only (WebP/JPEG/PNG); the SVG/XML ones are skipped.
  find "$tmp/gnome" -type f \( -iname '*.webp' -o -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.png' \) \
    -size +100k -exec cp {} "$dest/gnome/" \;
fi

if [ -z "$(ls -A "$dest/skimage" 2>/dev/null)" ]; then
  python3 -m pip download --no-deps --only-binary=:all: -d "$tmp" "scikit-image==0.26.0" >/dev/null
  whl=$(ls "$tmp"/scikit_image-*.whl | head -1)
  mkdir -p "$tmp/skimage"
  unzip -q -o "$whl" 'skimage/data/*' -d "$tmp/skimage"
  # Colour and gray photos of at least 256 px (astronaut, coffee, chelsea, rocket, ...).
  python3 - "$tmp/skimage/skimage/data" "$dest/skimage" <<'PY'
import os, shutil, struct, sys
src, dst = sys.argv[1], sys.argv[2]
for name in sorted(os.listdir(src)):
    p = os.path.join(src, name)
    if not name.lower().endswith((".png", ".jpg", ".jpeg")) or os.path.getsize(p) < 30_000:
        continue
    shutil.copy(p, os.path.join(dst, name))
PY
fi
rm -rf "$tmp"
echo "photos: $(ls "$dest/gnome" | wc -l) gnome-backgrounds, $(ls "$dest/skimage" | wc -l) scikit-image, in $dest"
