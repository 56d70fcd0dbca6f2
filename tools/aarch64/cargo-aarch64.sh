#!/usr/bin/env bash
# tools/aarch64/cargo-aarch64.sh - run cargo for an aarch64 or bare-metal target inside the chroot
# that tools/aarch64/setup.sh prepared.
#
#   tools/aarch64/cargo-aarch64.sh DIR [cargo arguments...]
#
# DIR is a directory of this repository (a crate or the workspace root); cargo runs there.
#   - Default target aarch64-unknown-linux-gnu, subcommand `test`: test binaries are linked with
#     aarch64-linux-gnu-gcc and executed under qemu-aarch64, so the NEON kernels really run.
#       tools/aarch64/cargo-aarch64.sh . -p matchgs-core
#       QEMU_CPU=cortex-a53 tools/aarch64/cargo-aarch64.sh . -p matchgs-core   # a core without dotprod/fp16
#   - A bare-metal target (*-none, *-none-*), subcommand `check`: a -Zbuild-std=core check with no
#     std and no allocator (RUSTC_BOOTSTRAP=1 is set for it; there is no bare-metal linker, so
#     nothing is linked).
#       CARGO_AARCH64_TARGET=thumbv7em-none-eabihf tools/aarch64/cargo-aarch64.sh core
#
# How: the repository (git top level of DIR) is bind-mounted at the same absolute path inside the
# chroot, in a private mount namespace (nothing stays mounted afterwards; parallel runs do not see
# each other's mounts). Build output goes to <workspace>/target/aarch64-trixie, apart from the host
# toolchain's target/. The crate registry cache stays inside the chroot (/root/.cargo). The chroot
# gets a clean environment plus the variables listed below. Must run as root.
#
# Environment:
#   AARCH64_CHROOT            the chroot (default ${XDG_CACHE_HOME:-$HOME/.cache}/matchgs-aarch64)
#   CARGO_AARCH64_TARGET      target triple (default aarch64-unknown-linux-gnu)
#   CARGO_AARCH64_SUBCOMMAND  cargo subcommand (default test; check for bare-metal targets)
#   CARGO_AARCH64_BUILD_STD   crates for -Zbuild-std on bare-metal targets (default core)
#   CARGO_AARCH64_TARGET_DIR  build output directory (default <workspace>/target/aarch64-trixie)
#   Passed into the chroot when set: RUSTFLAGS RUSTDOCFLAGS RUST_BACKTRACE RUST_LOG RUST_TEST_THREADS
#   RUST_MIN_STACK CARGO_TERM_COLOR CARGO_INCREMENTAL CARGO_BUILD_JOBS CARGO_NET_OFFLINE
#   CARGO_PROFILE_* MATCHGS_KERNELS QEMU_* NO_COLOR and the http(s)/no proxy variables.
set -Eeuo pipefail

die() { printf 'tools/aarch64/cargo-aarch64.sh: ERROR: %s\n' "$*" >&2; exit 1; }
[ $# -ge 1 ] || die "usage: $0 DIR [cargo arguments...]"
[ "$(id -u)" -eq 0 ] || die "must run as root (chroot, mount namespace)"

CHROOT=$(realpath -m "${AARCH64_CHROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/matchgs-aarch64}")
[ -x "$CHROOT/usr/bin/cargo" ] && [ -x "$CHROOT/usr/bin/qemu-aarch64" ] \
  || die "no aarch64 toolchain in $CHROOT: run tools/aarch64/setup.sh first"

DIR=$(realpath -e "$1" 2>/dev/null) || die "no such directory: $1"
shift
[ -d "$DIR" ] || die "not a directory: $DIR"
# What to mount: the repository holding DIR (its Cargo.lock and workspace manifest live there).
MNT=$(git -C "$DIR" rev-parse --show-toplevel 2>/dev/null) || MNT=$DIR
MNT=$(realpath -e "$MNT")
case "$MNT" in
  /|/bin*|/boot*|/dev*|/etc*|/home|/lib*|/opt|/proc*|/root|/run*|/sbin*|/srv|/sys*|/tmp|/usr*|/var*)
    die "refusing to mount $MNT over the chroot's own directories" ;;
esac
case "$CHROOT/" in "$MNT"/*) die "$MNT contains the chroot itself" ;; esac

TARGET=${CARGO_AARCH64_TARGET:-aarch64-unknown-linux-gnu}
BUILD_STD=
case "$TARGET" in
  *-none|*-none-*) SUB=${CARGO_AARCH64_SUBCOMMAND:-check}; BUILD_STD=${CARGO_AARCH64_BUILD_STD:-core} ;;
  *)               SUB=${CARGO_AARCH64_SUBCOMMAND:-test} ;;
esac

# The environment inside the chroot: fixed settings for the cross toolchain, then an allow-list.
ENVV=(HOME=/root LANG=C.UTF-8 "TERM=${TERM:-dumb}" PATH=/usr/local/bin:/usr/bin:/bin
  CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
  "CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER=qemu-aarch64 -L /usr/aarch64-linux-gnu"
  CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
  AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
  "MATCHGS_AARCH64_TARGET_DIR=${CARGO_AARCH64_TARGET_DIR:-}")
[ -n "$BUILD_STD" ] && ENVV+=(RUSTC_BOOTSTRAP=1)
while IFS= read -r name; do
  case "$name" in
    RUSTFLAGS|RUSTDOCFLAGS|RUST_BACKTRACE|RUST_LOG|RUST_TEST_THREADS|RUST_MIN_STACK|CARGO_TERM_COLOR|\
    CARGO_INCREMENTAL|CARGO_BUILD_JOBS|CARGO_NET_OFFLINE|CARGO_PROFILE_*|MATCHGS_KERNELS|QEMU_*|NO_COLOR|\
    http_proxy|https_proxy|HTTP_PROXY|HTTPS_PROXY|no_proxy|NO_PROXY)
      ENVV+=("$name=${!name}") ;;
  esac
done < <(compgen -e)

ARGS=("$SUB" --target "$TARGET")
[ -n "$BUILD_STD" ] && ARGS+=("-Zbuild-std=$BUILD_STD")
ARGS+=("$@")

# Outer shell (host side, private mount namespace): mount, then chroot into the inner shell.
# Inner shell (chroot side): pick the target directory, exec cargo in DIR.
exec unshare --mount --propagation private -- /bin/bash -euc '
  root=$1 mnt=$2 dir=$3; shift 3
  for d in proc sys dev; do mount --rbind "/$d" "$root/$d"; done
  # The host resolver and CA bundle, read-only, for the crate registry.
  [ -e "$root/etc/resolv.conf" ] || : >"$root/etc/resolv.conf"
  mount --bind -o ro "$(realpath /etc/resolv.conf)" "$root/etc/resolv.conf" 2>/dev/null \
    || cp -L /etc/resolv.conf "$root/etc/resolv.conf"
  if [ -f /etc/ssl/certs/ca-certificates.crt ] && [ -f "$root/etc/ssl/certs/ca-certificates.crt" ]; then
    mount --bind -o ro /etc/ssl/certs/ca-certificates.crt "$root/etc/ssl/certs/ca-certificates.crt"
  fi
  mkdir -p "$root$mnt"
  mount --rbind "$mnt" "$root$mnt"
  env_list=(); while [ "$1" != -- ]; do env_list+=("$1"); shift; done; shift
  exec chroot "$root" /usr/bin/env -i "${env_list[@]}" /bin/bash -euc "
    cd \"\$0\"
    if [ -z \"\$MATCHGS_AARCH64_TARGET_DIR\" ]; then
      ws=\$(cargo locate-project --workspace --message-format plain)
      MATCHGS_AARCH64_TARGET_DIR=\$(dirname \"\$ws\")/target/aarch64-trixie
    fi
    export CARGO_TARGET_DIR=\$MATCHGS_AARCH64_TARGET_DIR
    unset MATCHGS_AARCH64_TARGET_DIR
    exec cargo \"\$@\"
  " "$dir" "$@"
' cargo-aarch64 "$CHROOT" "$MNT" "$DIR" "${ENVV[@]}" -- "${ARGS[@]}"
