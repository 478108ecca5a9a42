#!/usr/bin/env bash
# Make podman usable for the deploy tests and print the local base image's name:
#  - installs Debian's podman, runc and debootstrap when missing (CI on a fresh machine),
#    and podman-compose (optional: the compose test skips without it);
#  - writes a containers.conf (runc as the runtime: crun fails on these machines' hybrid
#    cgroups; ulimits under the machine's hard limits) and prints `CONTAINERS_CONF=...`;
#  - builds the base image once per machine: a Debian bookworm minbase with python3 made by
#    debootstrap (~60-180 s), cached outside the clone in $KOOPLINE_DEPLOY_CACHE (default
#    ${XDG_CACHE_HOME:-~/.cache}/koopline/podman-base) and imported as localhost/koopline-base.
# Last line on success: `BASE=localhost/koopline-base:bookworm`.
# Exit 3: podman cannot be had here (the tests skip with the reason); 1: a step failed.
set -u
CACHE=${KOOPLINE_DEPLOY_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/koopline/podman-base}
BASE=localhost/koopline-base:bookworm
SUITE=bookworm
MIRROR=${KOOPLINE_DEBIAN_MIRROR:-http://deb.debian.org/debian}
PKGS="podman runc debootstrap"
mkdir -p "$CACHE" || exit 1

missing() { for c in podman runc debootstrap; do command -v "$c" >/dev/null || \
  [ -x "/usr/sbin/$c" ] || return 0; done; return 1; }
if missing; then
  echo "podman/runc/debootstrap not found: installing Debian's $PKGS" >&2
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo -n"; fi
  ($SUDO apt-get install -y -qq $PKGS || ($SUDO apt-get update -qq && $SUDO apt-get install -y -qq $PKGS)) \
    >"$CACHE/apt.log" 2>&1 || true
fi
if missing; then
  echo "deploy: podman NOT available (install $PKGS; see $CACHE/apt.log)" >&2
  exit 3
fi
if ! command -v podman-compose >/dev/null; then  # optional: only the compose test needs it
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo -n"; fi
  $SUDO apt-get install -y -qq podman-compose >>"$CACHE/apt.log" 2>&1 || true
fi
export PATH="$PATH:/usr/sbin:/sbin"

CONF="$CACHE/containers.conf"
cat >"$CONF" <<'EOF'
# written by tests/deploy/ensure_podman.sh
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]
[engine]
runtime = "runc"
EOF
export CONTAINERS_CONF="$CONF"
echo "CONTAINERS_CONF=$CONF"

if ! podman image exists "$BASE"; then
  if [ ! -f "$CACHE/rootfs/.koopline-base-done" ]; then
    echo "deploy: building the Debian $SUITE base with debootstrap (once per machine) ..." >&2
    if [ "$(id -u)" != 0 ]; then echo "deploy: debootstrap needs root" >&2; exit 3; fi
    rm -rf "$CACHE/rootfs.partial" "$CACHE/rootfs"
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
      "$SUITE" "$CACHE/rootfs.partial" "$MIRROR" >"$CACHE/debootstrap.log" 2>&1 || {
        echo "deploy: debootstrap failed (see $CACHE/debootstrap.log)" >&2; exit 1; }
    R="$CACHE/rootfs.partial"
    # what python:3.11-slim looks like: `python` exists, no package lists or archives kept
    ln -sf python3 "$R/usr/bin/python"
    rm -rf "$R"/var/cache/apt/* "$R"/var/lib/apt/lists/* "$R"/var/log/* "$R"/tmp/*
    touch "$R/.koopline-base-done"
    mv "$R" "$CACHE/rootfs"
  fi
  tar -C "$CACHE/rootfs" --exclude=./.koopline-base-done --exclude=./proc/* --exclude=./sys/* \
      --exclude=./dev/* -c . | podman import --change 'CMD ["/bin/bash"]' - "$BASE" >/dev/null || {
    echo "deploy: podman import of the base failed" >&2; exit 1; }
fi
echo "BASE=$BASE"
