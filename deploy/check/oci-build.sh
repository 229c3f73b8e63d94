#!/usr/bin/env bash
# Builds deploy/Dockerfile.cpu (or .cuda) for real without a Docker engine, with buildah (chroot
# isolation), on a machine that cannot pull from Docker Hub, then smoke-tests the image as its
# own user. The two base images are stand-ins made here under their official names:
#   debian:bookworm-slim   debootstrap --variant=minbase bookworm
#   rust:1.95-bookworm     the same + build-essential, and this machine's Rust toolchain
# (the official images carry the same Debian release and toolchain; minbase is a little larger
# than slim, so the library check below errs on the safe side only for extra files).
#
# Not part of `make test`: a full release build in the image takes 15-30 min on 2 cores, and the
# tools need root. Needs: buildah, debootstrap (apt-get install buildah debootstrap).
# Where TLS goes through a proxy whose CA only this machine trusts, the CA bundle named by
# $SSL_CERT_FILE is mounted read-only into the build steps (the Dockerfile is not changed).
#
# Usage: deploy/check/oci-build.sh [cpu|cuda]     (image tag drsc:VARIANT)
set -euo pipefail
variant=${1:-cpu}
root=$(cd "$(dirname "$0")/../.." && pwd)
work=$root/.deploy-tools/oci
mkdir -p "$work"
export STORAGE_DRIVER=${STORAGE_DRIVER:-overlay}

import_rootfs() { # DIR IMAGE [ENV...]
  local dir=$1 image=$2 c mnt; shift 2
  c=$(buildah from scratch)
  mnt=$(buildah mount "$c")
  cp -a "$dir"/. "$mnt"/
  buildah umount "$c" >/dev/null
  buildah config --env PATH=/usr/local/cargo/bin:/usr/local/rustup/toolchain/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin "$@" "$c"
  buildah commit -q "$c" "$image" >/dev/null
  buildah rm "$c" >/dev/null
}

if ! buildah inspect docker.io/library/debian:bookworm-slim >/dev/null 2>&1; then
  [[ -d $work/rootfs-slim ]] || debootstrap --variant=minbase bookworm "$work/rootfs-slim" http://deb.debian.org/debian
  rm -rf "$work"/rootfs-slim/var/cache/apt/archives/*.deb "$work"/rootfs-slim/var/lib/apt/lists/*
  import_rootfs "$work/rootfs-slim" docker.io/library/debian:bookworm-slim
fi
if ! buildah inspect docker.io/library/rust:1.95-bookworm >/dev/null 2>&1; then
  if [[ ! -d $work/rootfs-rust ]]; then
    debootstrap --variant=minbase --include=build-essential,ca-certificates,curl,git,pkg-config \
      bookworm "$work/rootfs-rust" http://deb.debian.org/debian
    tc=$(rustc --print sysroot)
    mkdir -p "$work/rootfs-rust/usr/local/rustup/toolchain" "$work/rootfs-rust/usr/local/cargo"
    cp -a "$tc"/bin "$tc"/lib "$tc"/libexec "$tc"/etc "$work/rootfs-rust/usr/local/rustup/toolchain/"
    rm -rf "$work"/rootfs-rust/var/cache/apt/archives/*.deb
  fi
  import_rootfs "$work/rootfs-rust" docker.io/library/rust:1.95-bookworm \
    --env CARGO_HOME=/usr/local/cargo --env RUSTUP_HOME=/usr/local/rustup
fi

ca=()
if [[ -n "${SSL_CERT_FILE:-}" && -f "$SSL_CERT_FILE" ]]; then
  ca=(-v "$SSL_CERT_FILE:/etc/ssl/certs/ca-certificates.crt:ro")
fi
model_arg=()
[[ -f $root/models/default.safetensors ]] || model_arg=(--build-arg ALLOW_NO_DEFAULT_MODEL=1)

cd "$root"
time buildah bud --format docker --isolation chroot --pull=never --layers "${ca[@]}" "${model_arg[@]}" \
  -f "deploy/Dockerfile.$variant" -t "drsc:$variant" .

echo "== image configuration" >&2
buildah inspect --type image --format \
  'User={{.Docker.Config.User}} Expose={{.Docker.Config.ExposedPorts}} Entrypoint={{.Docker.Config.Entrypoint}} Cmd={{.Docker.Config.Cmd}} Healthcheck={{.Docker.Config.Healthcheck.Test}} Env={{.Docker.Config.Env}}' \
  "drsc:$variant"
echo
buildah images "drsc:$variant"

echo "== smoke test in the image, as its user" >&2
c=$(buildah from "drsc:$variant")
trap 'buildah rm "$c" >/dev/null' EXIT
buildah run --isolation chroot "$c" -- id
# Every library resolves inside the image (ldd is glibc's, part of the slim base).
libs=$(buildah run --isolation chroot "$c" -- ldd /usr/local/bin/drsc)
echo "$libs"
if grep -q 'not found' <<<"$libs"; then
  echo "missing libraries in the image" >&2; exit 1
fi
buildah run --isolation chroot "$c" -- drsc --version
buildah run --isolation chroot "$c" -- drsc bench --sizes 64x64 --presets lite --precisions f32 --runs 1 --device auto
# Nothing listens yet: the health check must say unhealthy (1).
if buildah run --isolation chroot "$c" -- /usr/local/bin/drsc-healthcheck; then
  echo "health check passed with no server" >&2; exit 1
fi
echo "oci-build: drsc:$variant built and smoke-tested" >&2
