#!/usr/bin/env bash
# Installs a CPU-usable libtorch 2.13.0 (the version tch 0.26 expects) into $LIBTORCH_DIR
# (default: .libtorch in the repository root), from the PyPI registry alone.
#
# Why this route: download.pytorch.org is unreachable from our machines, so tch's
# `download-libtorch` feature cannot work. The PyPI wheel `torch==2.13.0` carries a complete
# libtorch (CUDA 13 build). For CPU use we extract the headers, libtorch_cpu.so, libc10.so and
# libgomp, plus the two small CUDA runtime libraries libtorch_cpu.so links against.
#
# Idempotent: a finished install leaves DIR/.complete holding the version; a rerun is a no-op.
set -euo pipefail

VERSION=2.13.0
CUDART=13.0.96
CUPTI=13.0.85
root=$(cd "$(dirname "$0")/.." && pwd)
dir=${LIBTORCH_DIR:-$root/.libtorch}

if [[ -f "$dir/.complete" && "$(cat "$dir/.complete")" == "$VERSION" ]]; then
  exit 0
fi

python=${PYTHON:-python3}
command -v "$python" >/dev/null || { echo "setup-libtorch: $python not found (needed for pip)" >&2; exit 1; }
command -v unzip >/dev/null || { echo "setup-libtorch: unzip not found (apt-get install unzip)" >&2; exit 1; }

echo "setup-libtorch: installing libtorch $VERSION into $dir" >&2
rm -rf "$dir"
mkdir -p "$dir/lib" "$dir/include"
wheels=${LIBTORCH_WHEEL_CACHE:-$dir/.wheels}
mkdir -p "$wheels"
"$python" -m pip download --quiet --no-deps --only-binary=:all: \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_25_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --python-version 3.11 --implementation cp --abi cp311 \
  -d "$wheels" "torch==$VERSION" "nvidia-cuda-runtime==$CUDART" "nvidia-cuda-cupti==$CUPTI"

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
unzip -q -o "$wheels"/torch-"$VERSION"-*.whl 'torch/include/*' 'torch/lib/libtorch_cpu.so' \
  'torch/lib/libc10.so' 'torch/lib/libgomp*' -d "$tmp"
mv "$tmp/torch/include"/* "$dir/include/"
mv "$tmp/torch/lib"/* "$dir/lib/"
unzip -q -o -j "$wheels"/nvidia_cuda_runtime-"$CUDART"-*.whl '*/libcudart.so.13' -d "$dir/lib"
unzip -q -o -j "$wheels"/nvidia_cuda_cupti-"$CUPTI"-*.whl '*/libcupti.so.13' -d "$dir/lib"
# torch-sys always links -ltorch; the wheel's libtorch.so pulls in libtorch_cuda.so, which a
# CPU install does not need. An empty linker script satisfies -ltorch with nothing.
echo '/* empty: CPU build, see scripts/setup-libtorch.sh */' > "$dir/lib/libtorch.so"
echo "$VERSION" > "$dir/build-version"
[[ "$wheels" == "$dir/.wheels" ]] && rm -rf "$wheels"
echo "$VERSION" > "$dir/.complete"
echo "setup-libtorch: done ($(du -sh "$dir" | cut -f1))" >&2
