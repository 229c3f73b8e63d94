#!/usr/bin/env bash
# Checks that the checked-in protobuf modules under clients/python/drsc/ are exactly what
# grpcio-tools generates from proto/drsc/**/*.proto, and that they import with the pinned
# protobuf runtime. `check_generated.sh --update` rewrites them instead.
#
# PYTHON: an interpreter with requirements-dev.txt installed (default: python3). The test
# tests/python_client.rs runs this with its venv (target/tmp/py-client-venv).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
py="${PYTHON:-python3}"
[[ "$py" == */* && "$py" != /* ]] && py="$PWD/$py"  # a relative path, before any cd
if ! "$py" -c 'import grpc_tools.protoc' 2>/dev/null; then
  echo "check_generated.sh: $py cannot import grpc_tools; run" \
    "'$py -m pip install -r clients/python/requirements-dev.txt' or set PYTHON" >&2
  exit 2
fi
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
mapfile -t protos < <(cd "$root/proto" && find drsc -name '*.proto' | LC_ALL=C sort)
(cd "$root/proto" && "$py" -m grpc_tools.protoc -I . --python_out="$tmp" --pyi_out="$tmp" "${protos[@]}")
if [[ "${1:-}" == "--update" ]]; then
  rm -rf "$here/drsc"
  cp -r "$tmp/drsc" "$here/drsc"
  echo "check_generated.sh: regenerated $(cd "$tmp" && find drsc -type f | wc -l) files in clients/python/drsc"
  exit 0
fi
if ! diff -ru -x __pycache__ "$tmp/drsc" "$here/drsc"; then
  echo "check_generated.sh: clients/python/drsc is stale; run clients/python/check_generated.sh --update" >&2
  exit 1
fi
# The generated code checks the runtime version when imported.
(cd "$here" && PYTHONDONTWRITEBYTECODE=1 "$py" -c 'from drsc.v1 import stream_pb2; import google.protobuf as p; print("check_generated.sh: up to date; protobuf runtime", p.__version__)')
