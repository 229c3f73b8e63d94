#!/usr/bin/env bash
# Fetches real photographs to render synthetic training data from (`make data`):
#   * Debian's gnome-backgrounds package (wallpapers, WebP, via apt-get download);
#   * Debian's mate-backgrounds (nature and abstract photos) and plasma-workspace-wallpapers
#     (KDE's wallpapers: one image per theme, the smallest of at least 1920 px wide);
#   * the sample images bundled in PyPI's scikit-image wheel (via pip download).
# Everything lands in .data/photos/ (git-ignored). Idempotent.
# Near-duplicates are dropped (gnome's light/dark variants: only the light one is kept) so that
# the train/valid/test split by photo is honest.
set -euo pipefail
cd "$(dirname "$0")/.."
dest=.data/photos
tmp=.data/tmp
mkdir -p "$dest/gnome" "$dest/mate" "$dest/plasma" "$dest/skimage" "$tmp"

if [ -z "$(ls -A "$dest/gnome" 2>/dev/null)" ]; then
  (cd "$tmp" && apt-get download gnome-backgrounds >/dev/null 2>&1 \
     || { apt-get update -qq >/dev/null && apt-get download gnome-backgrounds >/dev/null; })
  deb=$(ls "$tmp"/gnome-backgrounds_*.deb | head -1)
  mkdir -p "$tmp/gnome"
  dpkg-deb -x "$deb" "$tmp/gnome"
  # Raster wallpapers only (WebP/JPEG/PNG); the SVG/XML ones are skipped.
  find "$tmp/gnome" -type f \( -iname '*.webp' -o -iname '*.jpg' -o -iname '*.jpeg' -o -iname '*.png' \) \
    -size +100k ! -name '*-d.*' -exec cp {} "$dest/gnome/" \;
fi

# Downloads one Debian package into $tmp/<name>/ (extracted).
deb_extract() {
  (cd "$tmp" && apt-get download "$1" >/dev/null 2>&1 \
     || { apt-get update -qq >/dev/null && apt-get download "$1" >/dev/null; })
  mkdir -p "$tmp/$1"
  dpkg-deb -x "$(ls "$tmp"/"$1"_*.deb | head -1)" "$tmp/$1"
}

if [ -z "$(ls -A "$dest/mate" 2>/dev/null)" ]; then
  deb_extract mate-backgrounds
  for sub in nature abstract; do
    find "$tmp/mate-backgrounds/usr/share/backgrounds/mate/$sub" -type f \
      \( -iname '*.jpg' -o -iname '*.png' \) -size +100k ! -name 'Elephants_*' \
      -exec cp {} "$dest/mate/" \;
  done
fi

if [ -z "$(ls -A "$dest/plasma" 2>/dev/null)" ]; then
  deb_extract plasma-workspace-wallpapers
  python3 - "$tmp/plasma-workspace-wallpapers/usr/share/wallpapers" "$dest/plasma" <<'PY'
import os, re, shutil, sys
src, dst = sys.argv[1], sys.argv[2]
for theme in sorted(os.listdir(src)):
    d = os.path.join(src, theme, "contents", "images")
    if not os.path.isdir(d):
        continue
    best = None
    for name in os.listdir(d):
        m = re.match(r"(\d+)x(\d+)\.(jpg|jpeg|png)$", name, re.I)
        if m and int(m.group(1)) >= 1920:
            size = os.path.getsize(os.path.join(d, name))
            if best is None or size < best[0]:
                best = (size, name)
    if best:
        ext = os.path.splitext(best[1])[1].lower()
        shutil.copy(os.path.join(d, best[1]), os.path.join(dst, theme + ext))
PY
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
    # motorcycle_right is the other view of motorcycle_left's stereo pair.
    if name == "motorcycle_right.png":
        continue
    if not name.lower().endswith((".png", ".jpg", ".jpeg")) or os.path.getsize(p) < 30_000:
        continue
    shutil.copy(p, os.path.join(dst, name))
PY
fi
rm -rf "$tmp"
echo "photos: $(ls "$dest/gnome" | wc -l) gnome-backgrounds, $(ls "$dest/mate" | wc -l) mate-backgrounds," \
  "$(ls "$dest/plasma" | wc -l) plasma-workspace-wallpapers, $(ls "$dest/skimage" | wc -l) scikit-image, in $dest"
