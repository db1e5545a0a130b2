#!/usr/bin/env bash
# The systemd guest's base root (issue 18): Debian bookworm minbase with systemd
# as PID 1, built by debootstrap from Debian's packages, cached as a tarball
# keyed on everything that goes into it. Prints the tarball's path.
#
# Usage: tests/systemd-vm/base.sh        (called by run.sh; root needed)
# Cache: $VSCREEN_CI_CACHE (default /var/cache/vscreen-ci)/systemd-vm/base-<key>.tar.zst
set -euo pipefail
SUITE=bookworm
MIRROR=${SYSTEMD_VM_MIRROR:-http://deb.debian.org/debian}
# udev: without it nothing tags /dev/ttyS0 for systemd and the boot waits out
# dev-ttyS0.device's 90 s job timeout (serial-getty@ttyS0 wants it); networkd
# also needs udev to consider vcan0 initialized. procps: ps/pgrep for the checks.
PACKAGES=systemd,systemd-sysv,udev,iproute2,kmod,can-utils,procps
# Bump when the recipe below changes in a way the key does not see.
RECIPE=1
CACHE=${VSCREEN_CI_CACHE:-/var/cache/vscreen-ci}/systemd-vm
key=$(printf '%s\n' "$SUITE" "$MIRROR" "$PACKAGES" "$RECIPE" "$(dpkg --print-architecture)" | sha256sum | cut -c1-16)
tarball=$CACHE/base-$key.tar.zst
if [ -s "$tarball" ]; then echo "$tarball"; exit 0; fi

[ "$(id -u)" = 0 ] || { echo "base.sh: debootstrap needs root" >&2; exit 1; }
command -v debootstrap >/dev/null || { echo "base.sh: debootstrap missing (apt-get install debootstrap)" >&2; exit 1; }
mkdir -p "$CACHE"
tmp=$(mktemp -d "$CACHE/build.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
echo "[systemd-vm] debootstrap $SUITE minbase ($PACKAGES) into $tmp/root (~90 s, not cached yet)" >&2
debootstrap --variant=minbase --include="$PACKAGES" "$SUITE" "$tmp/root" "$MIRROR" > "$tmp/debootstrap.log" 2>&1 \
    || { tail -n 30 "$tmp/debootstrap.log" >&2; echo "base.sh: debootstrap failed" >&2; exit 1; }
# What every boot of the test image needs and no test changes.
root=$tmp/root
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
echo vscreen-vm > "$root/etc/hostname"
: > "$root/etc/machine-id"   # a fresh id at first boot (systemd-firstboot semantics)
# The root file system by device, as the kernel command line says.
echo "/dev/vda / ext4 rw,errors=remount-ro 0 1" > "$root/etc/fstab"
# root without a password on the console (a throwaway test image, never networked).
sed -i 's/^root:[^:]*:/root::/' "$root/etc/shadow"
tar -C "$root" --numeric-owner --xattrs -cf - . | zstd -q -T0 -o "$tmp/base.tar.zst"
mv "$tmp/base.tar.zst" "$tarball"
echo "$tarball"
