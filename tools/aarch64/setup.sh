#!/usr/bin/env bash
# tools/aarch64/setup.sh - prepare the aarch64 emulation environment that CI uses.
#
# Builds (once) a Debian 13 "trixie" amd64 chroot that holds:
#   - Debian's Rust toolchain (rustc-web/cargo-web by default, see RUST_FLAVOR),
#   - the arm64 Rust standard library (multiarch libstd-rust*-dev:arm64),
#   - gcc-aarch64-linux-gnu as the linker and the arm64 C library,
#   - qemu-user (qemu-aarch64) to run the aarch64 test binaries,
#   - the Rust library source, for `-Zbuild-std=core` checks of bare-metal targets
#     (aarch64-unknown-none, thumbv7em-none-eabihf).
# tools/aarch64/cargo-aarch64.sh then runs cargo inside it.
#
# Requirements: root on an amd64 Debian (or derivative) host with network access to a Debian
# mirror. The only change to the host itself is `apt-get install debootstrap` when it is missing.
#
# Idempotent: every step checks whether it is already done; re-running on a finished chroot only
# re-runs the smoke test (a few seconds). Every mount is made inside a private mount namespace
# (unshare --mount), so nothing stays mounted and nothing keeps running when the script ends.
# Any failing step stops the script with a non-zero status (set -e, die).
#
# Environment knobs:
#   AARCH64_CHROOT  chroot directory, absolute   (default ${XDG_CACHE_HOME:-$HOME/.cache}/matchgs-aarch64)
#   AARCH64_SUITE   Debian suite of the chroot   (default trixie; bookworm's qemu-user 7.2 is known to
#                   hang in the first pthread_create, i.e. in every libtest binary)
#   AARCH64_MIRROR  Debian mirror URI            (default: read from the host's apt sources)
#   RUST_FLAVOR     web   = rustc-web/cargo-web, the newer Rust Debian carries for browsers (default)
#                   plain = rustc/cargo of the suite (trixie: 1.85, the workspace's rust-version)
#                   If "web" cannot be installed the script says so and falls back to "plain".
#   WITH_RUST_SRC   1 = install the Rust library source for -Zbuild-std (default 1)
set -Eeuo pipefail

CHROOT=${AARCH64_CHROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/matchgs-aarch64}
SUITE=${AARCH64_SUITE:-trixie}
FLAVOR=${RUST_FLAVOR:-web}
WITH_SRC=${WITH_RUST_SRC:-1}

START=$(date +%s)
say() { printf '==> [%3ss] %s\n' "$(( $(date +%s) - START ))" "$*" >&2; }
die() { printf 'tools/aarch64/setup.sh: ERROR: %s\n' "$*" >&2; exit 1; }
trap 'die "command failed (line $LINENO): $BASH_COMMAND"' ERR

# ---------------------------------------------------------------- preconditions
[ "$(id -u)" -eq 0 ] || die "must run as root (debootstrap, chroot, mount namespaces)"
[ "$(dpkg --print-architecture 2>/dev/null)" = amd64 ] || die "the host must be Debian-based amd64"
case "$CHROOT" in /*) ;; *) die "AARCH64_CHROOT must be an absolute path (got '$CHROOT')" ;; esac
CHROOT=$(realpath -m "$CHROOT")
# The script may delete an unfinished chroot: never let it point at a system or shared directory.
case "$CHROOT" in
  /|/bin*|/boot*|/dev*|/etc*|/home|/lib*|/opt|/proc*|/root|/run*|/sbin*|/srv|/sys*|/tmp|/usr*|/var|/var/lib|/work|/work/*)
    die "refusing AARCH64_CHROOT=$CHROOT (choose a dedicated directory, e.g. under ~/.cache)" ;;
esac
case "$FLAVOR" in web|plain) ;; *) die "RUST_FLAVOR must be 'web' or 'plain' (got '$FLAVOR')" ;; esac
STATE=$CHROOT/var/lib/matchgs-aarch64

# ---------------------------------------------------------------- helpers
# Run a command inside the chroot with a clean environment. /proc, /sys and /dev are bind-mounted
# in a private mount namespace that disappears with the command.
in_chroot() {
  [ -x "$CHROOT/usr/bin/env" ] || die "no usable chroot at $CHROOT"
  unshare --mount --propagation private -- /bin/bash -euc '
    r=$1; shift
    for d in proc sys dev; do mount --rbind "/$d" "$r/$d"; done
    exec chroot "$r" /usr/bin/env -i HOME=/root LANG=C.UTF-8 TERM=dumb DEBIAN_FRONTEND=noninteractive \
      PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin "$@"
  ' in_chroot "$CHROOT" "$@"
}

# First enabled "deb" URI of the host's apt sources that is not a security mirror
# (deb822 *.sources files and one-line *.list files both read).
host_mirror() {
  {
    cat /etc/apt/sources.list.d/*.sources 2>/dev/null | awk '
      /^[[:space:]]*$/ { if (deb && uri != "") print uri; deb = 0; uri = ""; next }
      /^Types:/ && / deb( |$)/ { deb = 1 }
      /^URIs:/ { uri = $2 }
      END { if (deb && uri != "") print uri }'
    sed -En 's/^[[:space:]]*deb[[:space:]]+(\[[^]]*\][[:space:]]+)?([^[:space:]]+).*/\2/p' \
      /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null
  } | grep -E '/debian/?$' | grep -v -- '-security' | head -n 1 | sed 's:/$::' || true
}

packages() {   # $1 = web | plain
  local rust
  if [ "$1" = web ]; then
    rust="rustc-web cargo-web libstd-rust-web-dev:arm64"; [ "$WITH_SRC" = 1 ] && rust="$rust rust-web-src"
  else
    rust="rustc cargo libstd-rust-dev:arm64"; [ "$WITH_SRC" = 1 ] && rust="$rust rust-src"
  fi
  echo "$rust gcc-aarch64-linux-gnu binutils-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user ca-certificates"
}

installed() {  # true when every package named is installed in the chroot
  local n
  n=$(in_chroot dpkg-query -W -f='${db:Status-Abbrev}\n' "$@" 2>/dev/null | grep -c '^ii') || true
  [ "$n" -eq "$#" ]
}

# ---------------------------------------------------------------- 1. base system
MIRROR=${AARCH64_MIRROR:-$(host_mirror)}
[ -n "$MIRROR" ] || die "no Debian mirror found in the host's apt sources; set AARCH64_MIRROR"
say "chroot $CHROOT, suite $SUITE, mirror $MIRROR, Rust flavor $FLAVOR"

if ! command -v debootstrap >/dev/null; then
  say "installing debootstrap on the host"
  apt-get update -q
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap
fi

if [ -e "$CHROOT/.matchgs-debootstrap-done" ]; then
  say "base system already present"
else
  if [ -e "$CHROOT" ]; then
    # An interrupted earlier run: start over, but never delete through a live mount.
    if findmnt -rn -o TARGET | awk -v r="$CHROOT" '$0 == r || index($0, r "/") == 1 { f = 1 } END { exit !f }'; then
      die "$CHROOT is unfinished and has something mounted below it; unmount it first"
    fi
    say "removing the unfinished chroot left by an interrupted run"
    rm -rf --one-file-system "$CHROOT"
  fi
  say "debootstrap --variant=minbase $SUITE (about a minute)"
  mkdir -p "$(dirname "$CHROOT")"
  debootstrap --variant=minbase --arch=amd64 "$SUITE" "$CHROOT" "$MIRROR"
  touch "$CHROOT/.matchgs-debootstrap-done"
fi
mkdir -p "$STATE"

# ---------------------------------------------------------------- 2. apt inside the chroot
# Name resolution from the host; no service may start inside the chroot.
cp -L /etc/resolv.conf "$CHROOT/etc/resolv.conf" 2>/dev/null || true
printf '#!/bin/sh\nexit 101\n' >"$CHROOT/usr/sbin/policy-rc.d"
chmod 755 "$CHROOT/usr/sbin/policy-rc.d"
printf 'Types: deb\nURIs: %s\nSuites: %s %s-updates\nComponents: main\n' "$MIRROR" "$SUITE" "$SUITE" \
  >"$CHROOT/etc/apt/sources.list.d/debian.sources"
rm -f "$CHROOT/etc/apt/sources.list"

if ! in_chroot dpkg --print-foreign-architectures | grep -qx arm64; then
  say "enabling the arm64 architecture in the chroot's dpkg"
  in_chroot dpkg --add-architecture arm64
fi

# ---------------------------------------------------------------- 3. toolchain packages
# shellcheck disable=SC2046  # word splitting of the package list is intended
if installed $(packages "$FLAVOR"); then
  say "toolchain packages already installed"
else
  say "apt-get install $(packages "$FLAVOR")"
  in_chroot apt-get update -q
  # shellcheck disable=SC2046
  if ! in_chroot apt-get install -y -q --no-install-recommends $(packages "$FLAVOR"); then
    [ "$FLAVOR" = web ] || die "apt-get install failed"
    say "WARNING: rustc-web is not installable here; FALLING BACK to RUST_FLAVOR=plain (older Rust)"
    FLAVOR=plain
    # shellcheck disable=SC2046
    in_chroot apt-get install -y -q --no-install-recommends $(packages plain)
  fi
  in_chroot apt-get clean
fi
echo "$FLAVOR" >"$STATE/flavor"

# ---------------------------------------------------------------- 4. trusted certificates
# Hosts behind a TLS-inspecting proxy trust extra CAs; cargo inside the chroot needs them to reach
# the crate registry. Re-copied whenever the host's set changes.
HOST_CAS=/usr/local/share/ca-certificates
sum=$( (cd "$HOST_CAS" 2>/dev/null && find . -type f -name '*.crt' -exec sha256sum {} + | sort) || true)
if [ "$sum" != "$(cat "$STATE/host-cas.sha256" 2>/dev/null || true)" ]; then
  say "copying the host's local CA certificates into the chroot"
  rm -rf "$CHROOT/usr/local/share/ca-certificates/host"
  mkdir -p "$CHROOT/usr/local/share/ca-certificates/host"
  [ -d "$HOST_CAS" ] && cp -rL "$HOST_CAS/." "$CHROOT/usr/local/share/ca-certificates/host/"
  in_chroot update-ca-certificates --fresh >/dev/null
  printf '%s' "$sum" >"$STATE/host-cas.sha256"
fi

# ---------------------------------------------------------------- 5. smoke test
# Cross-compile a NEON program, run it under qemu-aarch64 and check its result.
say "smoke test: a NEON hello-world built for aarch64, run under qemu-aarch64"
SMOKE=$CHROOT/tmp/matchgs-aarch64-smoke
rm -rf "$SMOKE"; mkdir -p "$SMOKE"
cat >"$SMOKE/smoke.rs" <<'RS'
fn main() {
    #[cfg(target_arch = "aarch64")]
    let sum = unsafe {
        use core::arch::aarch64::*;
        // 4 lanes of 1 + 2 * 3 = 7, summed across lanes: 28.
        vaddvq_f32(vfmaq_f32(vdupq_n_f32(1.0), vdupq_n_f32(2.0), vdupq_n_f32(3.0)))
    };
    #[cfg(not(target_arch = "aarch64"))]
    let sum = 0.0f32;
    assert_eq!(sum, 28.0, "NEON fused multiply-add gave the wrong sum");
    println!("smoke test passed on {} (NEON sum {sum})", std::env::consts::ARCH);
}
RS
in_chroot /bin/sh -euc 'cd /tmp/matchgs-aarch64-smoke
  rustc -O --edition 2021 --target aarch64-unknown-linux-gnu -C linker=aarch64-linux-gnu-gcc smoke.rs -o smoke
  qemu-aarch64 -L /usr/aarch64-linux-gnu ./smoke'
rm -rf "$SMOKE"

say "ready: $(in_chroot rustc --version), $(in_chroot qemu-aarch64 --version | head -n 1)"
say "chroot size $(du -shx "$CHROOT" 2>/dev/null | cut -f1), Rust flavor $FLAVOR"
