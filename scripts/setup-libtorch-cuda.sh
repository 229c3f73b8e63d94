#!/usr/bin/env bash
# Installs the full CUDA libtorch 2.13.0 (the version tch 0.26 expects) into $LIBTORCH_CUDA_DIR
# (default: .libtorch-cuda in the repository root), from the PyPI registry alone: the CUDA variant
# of scripts/setup-libtorch.sh, used by deploy/Dockerfile.cuda and `make build-cuda`.
#
# The PyPI wheel torch==2.13.0 is the CUDA 13 build; its CUDA libraries come as nvidia-* wheels
# (cuBLAS, cuDNN, NCCL, ...). We resolve torch's exact dependency set with pip (metadata only:
# the wheels' metadata is read over HTTP range requests, nothing is downloaded),
# then download torch and the nvidia-* wheels (not triton, sympy & co.: Python-only) and unpack
#   DIR/torch/{include,lib}   LIBTORCH=DIR/torch for the build (libtorch_cuda.so included)
#   DIR/nvidia/*/lib          the CUDA libraries
# This is the wheel's own site-packages layout, so the RUNPATH entries that libtorch_cuda.so
# carries ($ORIGIN/../../nvidia/...) resolve without LD_LIBRARY_PATH, here and in the image.
# The driver (libcuda.so.1) is not in any wheel: it comes from the host (nvidia-container-toolkit).
#
# About 4 GB of wheels are fetched (pip's cache, or $LIBTORCH_WHEEL_CACHE to keep them).
# Build with it:  LIBTORCH=$DIR/torch cargo build --release --features cuda   (make build-cuda)
#
# --dry-run: resolve and check the dependency set, print what would be fetched, change nothing
#            (seconds; CI runs this). --print-libtorch: print the LIBTORCH value and exit.
# Idempotent: a finished install leaves DIR/.complete holding the version; a rerun is a no-op.
set -euo pipefail

VERSION=2.13.0
PYVER=3.11
root=$(cd "$(dirname "$0")/.." && pwd)
dir=${LIBTORCH_CUDA_DIR:-$root/.libtorch-cuda}
dry_run=0
case "${1:-}" in
  --dry-run) dry_run=1 ;;
  --print-libtorch) echo "$dir/torch"; exit 0 ;;
  "") ;;
  *) echo "usage: $0 [--dry-run|--print-libtorch]" >&2; exit 2 ;;
esac

if [[ $dry_run == 0 && -f "$dir/.complete" && "$(cat "$dir/.complete")" == "$VERSION" ]]; then
  exit 0
fi

python=${PYTHON:-python3}
command -v "$python" >/dev/null || { echo "setup-libtorch-cuda: $python not found (needed for pip)" >&2; exit 1; }
command -v unzip >/dev/null || { echo "setup-libtorch-cuda: unzip not found (apt-get install unzip)" >&2; exit 1; }
"$python" -c 'import venv, ensurepip' 2>/dev/null \
  || { echo "setup-libtorch-cuda: $python cannot create a venv (apt-get install python3-venv)" >&2; exit 1; }

# Wheels for CPython $PYVER on x86_64 glibc Linux, whatever the host's own Python is. The nvidia-*
# wheels use many different manylinux tags (2_12 ... 2_28): accept them all, like pip does natively.
pyargs=(--only-binary=:all: --python-version "$PYVER" --implementation cp --abi "cp${PYVER/./}"
        --platform manylinux2014_x86_64 --platform manylinux2010_x86_64 --platform manylinux1_x86_64)
for m in $(seq 5 28); do pyargs+=(--platform "manylinux_2_${m}_x86_64"); done

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# The resolution must fetch metadata only. `pip install --dry-run` downloads every wheel it
# resolves (about 3 GB here, into $TMPDIR: a CI disk filled up on it), unless pip reads the wheels
# lazily over HTTP range requests (fast-deps) and is recent (26.3.1 skips the download; 23.2, even
# with fast-deps, does not). So the resolver is a pinned pip in a throwaway venv, whatever pip
# the host has.
RESOLVER_PIP=26.3.1
echo "setup-libtorch-cuda: resolving torch==$VERSION and its CUDA wheels (pip $RESOLVER_PIP, metadata only)" >&2
"$python" -m venv "$work/resolver"
"$work/resolver/bin/python" -m pip install --quiet --disable-pip-version-check --no-cache-dir "pip==$RESOLVER_PIP"
"$work/resolver/bin/python" -m pip install --quiet --disable-pip-version-check --no-cache-dir \
  --use-feature=fast-deps --dry-run --ignore-installed --target "$work/target" \
  --report "$work/report.json" "${pyargs[@]}" "torch==$VERSION" 2> >(grep -v 'lazily downloaded wheels' >&2)

# torch + every nvidia-* package of the resolution, as exact pins.
"$python" - "$work/report.json" "$VERSION" >"$work/pins.txt" <<'EOF'
import json, sys
report, version = json.load(open(sys.argv[1])), sys.argv[2]
pins = {}
for item in report["install"]:
    name = item["metadata"]["name"].lower().replace("_", "-")
    if name == "torch" or name.startswith("nvidia-"):
        pins[name] = item["metadata"]["version"]
if pins.get("torch") != version:
    sys.exit(f"setup-libtorch-cuda: resolved torch {pins.get('torch')}, expected {version}")
# libtorch_cuda.so cannot load without these (cudart, cuBLAS, cuDNN, NCCL).
for need in ("nvidia-cuda-runtime", "nvidia-cublas", "nvidia-cudnn-cu13", "nvidia-nccl-cu13"):
    if need not in pins:
        sys.exit(f"setup-libtorch-cuda: {need} missing from torch {version}'s dependencies")
for name, v in sorted(pins.items()):
    print(f"{name}=={v}")
EOF

if [[ $dry_run == 1 ]]; then
  echo "setup-libtorch-cuda: dry run, would fetch $(wc -l <"$work/pins.txt") wheels into $dir:" >&2
  sed 's/^/  /' "$work/pins.txt" >&2
  exit 0
fi

echo "setup-libtorch-cuda: installing libtorch $VERSION (CUDA) into $dir" >&2
rm -rf "$dir"
mkdir -p "$dir"
wheels=${LIBTORCH_WHEEL_CACHE:-$work/wheels}
mkdir -p "$wheels"
"$python" -m pip download --quiet --no-deps "${pyargs[@]}" -d "$wheels" -r "$work/pins.txt"

unzip -q -o "$wheels"/torch-"$VERSION"-*.whl 'torch/include/*' 'torch/lib/*' -d "$dir"
# Python-only parts that the binary never loads (libtorch_python.so needs libpython).
rm -rf "$dir"/torch/lib/libtorch_python.so "$dir"/torch/lib/libtorch_global_deps.so "$dir"/torch/lib/libshm*
while read -r pin; do
  name=${pin%%==*}
  [[ $name == torch ]] && continue
  whl=$(ls "$wheels"/"${name//-/_}"-"${pin##*==}"-*.whl)
  unzip -q -o "$whl" 'nvidia/*' -d "$dir"
done <"$work/pins.txt"
# Only the shared libraries: headers, static archives, tools and Python files stay out.
find "$dir/nvidia" -depth -type d \( -name include -o -name bin -o -name __pycache__ \) -exec rm -rf {} +
find "$dir/nvidia" -type f \( -name '*.a' -o -name '*.py' -o -name '*.h' \) -delete
cp "$work/pins.txt" "$dir/pins.txt"
echo "$VERSION" > "$dir/torch/build-version"
echo "$VERSION" > "$dir/.complete"
echo "setup-libtorch-cuda: done ($(du -sh "$dir" | cut -f1)); build with LIBTORCH=$dir/torch" >&2
