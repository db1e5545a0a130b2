#!/usr/bin/env bash
# The unit as shipped, under systemd as PID 1, on a real kernel's vcan (issue 18).
#
# Builds (or takes from the cache) a Debian bookworm minbase root with systemd
# (base.sh), adds the CAN modules of the Debian kernel the vcan VM test boots
# and the Debian package (target/debian/vscreen_*.deb, as tests/deb builds it),
# and boots it twice under qemu (TCG). In the guest, vmtest.service
# (guest/stage.sh) installs the package with the README's own commands
# (`apt-get install ./...deb` offline with the guest's apt; its maintainer
# scripts make the users, groups and directories and enable the unit, under a
# real systemd) and its bench-rig block (extracted from README.md here), runs
# vscreen.service against vscreen-plant.service on vcan0,
# and checks start-up, scheduling, the operator groups, stop, the watchdog
# restart, persistence across a restart and a reboot, the crash-loop limit, the
# sandbox and the exposure score, and finally `apt-get remove` under systemd.
# The host checks the CAN capture and writes every verdict (and the package
# version installed) to $TARGET/systemd-vm/summary.json.
#
# Usage: tests/systemd-vm/run.sh [--no-build] [--verbose]
#   (default) debian/build.sh: release build, man pages, `cargo deb`
#   --no-build  take the .deb in $TARGET/debian (tests/deb's, in .ci/run); when
#               there is none, or its vscreen is not the release build's
#               (`--version` differs), debian/build.sh makes it after all
# Needs root (debootstrap, file ownership in the image). Environment:
#   VSCREEN_CI_CACHE   cache directory for the base root (default /var/cache/vscreen-ci)
#   SYSTEMD_VM_TIMEOUT_S  wall-clock bound per boot (default 600)
#   CARGO_TARGET_DIR
# Exit status: 0 only if both boots ran and every check passed.
set -euo pipefail

HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
TARGET=${CARGO_TARGET_DIR:-$REPO/target}
OUT=$TARGET/systemd-vm
WORK=$OUT/.work
BUILD=1
VERBOSE=0
BOOT_TIMEOUT_S=${SYSTEMD_VM_TIMEOUT_S:-600}
while [ $# -gt 0 ]; do
    case "$1" in
        --no-build) BUILD=0; shift ;;
        --verbose|-v) VERBOSE=1; shift ;;
        -h|--help) sed -n '2,28p' "$0"; exit 0 ;;
        *) echo "run.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done
say() { printf '[systemd-vm %s] %s\n' "$(date -u +%H:%M:%S)" "$*"; }
die() { printf '[systemd-vm] FAILED: %s\n' "$*" >&2; exit 1; }
T_START=$(date +%s)
[ "$(id -u)" = 0 ] || die "needs root (debootstrap, file owners in the image)"

# ---------------------------------------------------------------- 1. tools
need_apt=()
for pkg in qemu-system-x86 linux-image-amd64 debootstrap zstd e2fsprogs can-utils; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    say "installing ${need_apt[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi
K=${SYSTEMD_VM_KERNEL:-$(ls /lib/modules | sort -V | tail -1)}
VMLINUZ=/boot/vmlinuz-$K INITRD=/boot/initrd.img-$K
[ -r "$VMLINUZ" ] && [ -r "$INITRD" ] || die "no $VMLINUZ / $INITRD (linux-image-amd64 installed?)"

# ---------------------------------------------------------------- 2. the package
newest_deb() { ls -t "$TARGET"/debian/vscreen_*_"$(dpkg --print-architecture)".deb 2>/dev/null | head -n 1; }
deb_version_line() { # the --version of the vscreen inside a .deb
    local x; x=$(mktemp -d); dpkg-deb -x "$1" "$x" && "$x/usr/bin/vscreen" --version; rm -rf "$x"
}
DEB=$(newest_deb)
why=""
if [ $BUILD = 1 ]; then why="a fresh build (no --no-build)"
elif [ -z "$DEB" ]; then why="no $TARGET/debian/vscreen_*.deb yet"
elif [ ! -x "$TARGET/release/vscreen" ]; then why="no release build to compare $DEB with"
elif [ "$(deb_version_line "$DEB")" != "$("$TARGET/release/vscreen" --version)" ]; then
    why="$DEB holds another build than $TARGET/release/vscreen (--version differs)"
fi
if [ -n "$why" ]; then
    command -v cargo-deb >/dev/null || die "cargo-deb is not installed (cargo install --locked cargo-deb), needed for $why"
    say "debian/build.sh: $why"
    (cd "$REPO" && debian/build.sh) || die "debian/build.sh failed"
    DEB=$(newest_deb)
fi
[ -f "$DEB" ] || die "no package in $TARGET/debian after debian/build.sh"
DEB_NAME=$(basename "$DEB")
DEB_VERSION=$(dpkg-deb -f "$DEB" Version)
say "package: $DEB_NAME (version $DEB_VERSION)"

# ---------------------------------------------------------------- 3. image
BASE=$("$HERE/base.sh") || die "base root (debootstrap) failed"
say "base root: $BASE"
rm -rf "$WORK" "$OUT"/boot1 "$OUT"/boot2 "$OUT"/summary.json "$OUT"/console-*.log
mkdir -p "$WORK/root"
ROOT=$WORK/root
zstd -qdc "$BASE" | tar -C "$ROOT" --numeric-owner -xf -

# The kernel's CAN modules (the Debian initrd brings virtio_blk and ext4 itself).
M=/lib/modules/$K
mkdir -p "$ROOT$M/kernel/net" "$ROOT$M/kernel/drivers/net"
cp -a "$M/kernel/net/can" "$ROOT$M/kernel/net/"
cp -a "$M/kernel/drivers/net/can" "$ROOT$M/kernel/drivers/net/"
cp -a "$M"/modules.order "$M"/modules.builtin* "$ROOT$M/"
depmod -b "$ROOT" "$K"

# The package where the README's install line expects it: the guest runs the
# README's commands from this directory, as a user does from the source tree
# debian/build.sh ran in.
SRC=$ROOT/opt/vscreen-src
mkdir -p "$SRC/target/debian"
cp "$DEB" "$SRC/target/debian/"

# The README's install commands, as scripts, with the substitutions a bench user
# makes (each must apply: a README that changed shape fails here, loudly).
# install-package.sh is the README's package install; install-setup.sh its
# "After installing" block and the bench rig. The guest checks what the
# maintainer scripts did in between.
readme_block() { # readme_block HEADING [N]: the Nth (default 1st) ```sh block after the heading
    awk -v h="$1" -v n="${2:-1}" '$0 == h { f = 1; next } f && /^```sh/ { k++; if (k == n) g = 1; next }
        g && /^```/ { exit } g { print }' "$REPO/README.md"
}
pkg_block=$(readme_block "### Install (Debian package)" 1)
after_block=$(readme_block "### Install (Debian package)" 2)
bench_block=$(readme_block "### Bench rig (the virtual prototype on vcan0 instead of a drive on can0)")
[ -n "$pkg_block" ] || die "README.md has no '### Install (Debian package)' sh block"
[ -n "$after_block" ] || die "README.md has no second sh block (after installing) under '### Install (Debian package)'"
[ -n "$bench_block" ] || die "README.md has no '### Bench rig ...' sh block"
subst() { # subst PATTERN REPLACEMENT TEXT: sed on one line that must exist
    grep -qE "$1" <<<"$3" || die "README install block changed: no line matching '$1'"
    sed -E "s|$1|$2|" <<<"$3"
}
# Built on the host (debian/build.sh needs cargo).
pkg_block=$(subst '^debian/build.sh( .*)?$' ': debian/build.sh  # done on the host' "$pkg_block")
# The README names the file the build makes: it must be the one built here.
readme_deb=$(sed -nE 's|^sudo apt-get install \./target/debian/([^ ]+\.deb)$|\1|p' <<<"$pkg_block")
[ -n "$readme_deb" ] || die "README install block changed: no line 'sudo apt-get install ./target/debian/NAME.deb'"
[ "$readme_deb" = "$DEB_NAME" ] || die "README.md installs $readme_deb, the build made $DEB_NAME (update the README)"
# "then edit": the VM's settings (tests/systemd-vm/vm/vscreen.toml, 100 Hz for TCG).
after_block=$(subst '^sudoedit /etc/vscreen/vscreen.toml( .*)?$' \
    'install -m0644 /opt/vmtest/vm/vscreen.toml /etc/vscreen/vscreen.toml  # sudoedit: the VM settings' "$after_block")
# The shipped profiles' speed-loop gains are tuned for a 1 kHz loop, and the
# stability judge refuses them for the VM's 100 Hz (rightly; tests/deb checks
# them against the shipped 1 kHz configuration): the bench user checks the
# profile this rig runs.
after_block=$(subst '^vscreen profile check --config /etc/vscreen/vscreen.toml /usr/share/vscreen/profiles/\*\.toml$' \
    'vscreen profile check --config /etc/vscreen/vscreen.toml /opt/vmtest/vm/vm-hold-2hz.toml  # the shipped profiles are tuned for 1 kHz' "$after_block")
# A bench rig on vcan0: no can0 files; the bench block starts the daemon.
after_block=$(subst '^sudo install -m0644 /usr/share/doc/vscreen/examples/network/80-can0.*$' \
    '# can0 network files skipped: a bench rig on vcan0' "$after_block")
after_block=$(subst '^sudo systemctl start vscreen$' ': systemctl start vscreen  # started by the bench block' "$after_block")
bench_block=$(subst '^(sudo install -m0644 /usr/share/doc/vscreen/examples/plant.example.toml /etc/vscreen/plant.toml).*$' \
    '\1 \&\& install -m0644 /opt/vmtest/vm/plant.toml /etc/vscreen/plant.toml  # then edit: the VM plant' "$bench_block")
# The guest has no sudo: the scripts run as root, sudo runs its command.
prelude='# generated by tests/systemd-vm/run.sh from README.md
sudo() { "$@"; }'
mkdir -p "$ROOT/opt/vmtest/vm"
{ echo "$prelude"; echo "$pkg_block"; } > "$ROOT/opt/vmtest/install-package.sh"
{
    echo "$prelude"
    echo "$after_block"
    echo "install -m0644 /opt/vmtest/vm/vm-hold-2hz.toml /etc/vscreen/profiles/  # the test's profile"
    echo "$bench_block"
} > "$ROOT/opt/vmtest/install-setup.sh"
cp "$ROOT/opt/vmtest/install-package.sh" "$ROOT/opt/vmtest/install-setup.sh" "$WORK/"
printf '%s\n' "$DEB_NAME" "$DEB_VERSION" > "$ROOT/opt/vmtest/package.txt"
cp "$HERE/guest/stage.sh" "$ROOT/opt/vmtest/stage.sh"
cp "$HERE"/vm/* "$ROOT/opt/vmtest/vm/"
chmod +x "$ROOT/opt/vmtest/stage.sh"
cat > "$ROOT/etc/systemd/system/vmtest.service" <<'EOF'
[Unit]
Description=vscreen systemd VM test (tests/systemd-vm/guest/stage.sh)
After=multi-user.target
[Service]
Type=oneshot
ExecStart=/opt/vmtest/stage.sh
StandardOutput=journal+console
StandardError=journal+console
TimeoutStartSec=infinity
[Install]
WantedBy=multi-user.target
EOF
ln -sf /etc/systemd/system/vmtest.service "$ROOT/etc/systemd/system/multi-user.target.wants/vmtest.service"
# Both boots' journals are kept (the checks read the first from the second).
mkdir -p "$ROOT/var/log/journal"
rm -f "$ROOT/var/lib/vmtest-stage"
mke2fs -q -t ext4 -L vscreen-vm -d "$ROOT" "$WORK/root.img" 1200M || die "mke2fs"
rm -rf "$ROOT"
T_IMAGE=$(date +%s)
say "image $(du -h --apparent-size "$WORK/root.img" | cut -f1) (kernel $K), base+image $((T_IMAGE - T_START)) s"

# ---------------------------------------------------------------- 4. boots
QEMU_NICE=$([ "$(id -u)" = 0 ] && echo -19 || echo 0)   # as tests/vcan-vm/run.sh
# At nice -19 a loaded host (load 15, helpers building) still starved the 100 Hz
# loop: its speed loop overshot into the overspeed fault twice in one boot. As
# root (SYSTEMD_VM_RT=0: off), qemu runs SCHED_RR 1: the guest has the host's CPUs
# whenever it has work (the kernel's RT throttling keeps 5 % for the host), and
# inside the guest the daemon (FIFO 80, on vCPU 0) and the plant (FIFO 70)
# preempt everything else.
QEMU_SCHED=(nice -n "$QEMU_NICE")
QEMU_SMP=2
# Two vCPUs, not pinned (as tests/vcan-vm): with one vCPU pinned to one host CPU
# the guest's only CPU was saturated (boot, apt, journald beside the daemon and the
# plant) and the daemon lost ~85 ms every second ("9 period(s) skipped" each
# second), then the drive's watchdog or an overspeed tripped in 2 runs of 2 at
# 11:00-11:10 UTC 15 Dec; with two vCPUs the same binaries passed every check at
# load 19 (11:11-11:15).
if [ "${SYSTEMD_VM_RT:-1}" = 1 ] && [ "$(id -u)" = 0 ] && chrt -r 1 true 2>/dev/null; then
    QEMU_SCHED=(chrt -r 1)
fi
# no_timer_check: at host load 25 the kernel's IO-APIC timer check failed under TCG
# (panic "IO-APIC + timer doesn't work", seen once); the usual remedy for VMs.
boot() { # boot N: one boot of the image, results from its second disk
    local n=$1 t0 rc
    truncate -s 0 "$WORK/results$n.img" && truncate -s 64M "$WORK/results$n.img"
    t0=$(date +%s)
    set +e
    local qemu=(timeout "$BOOT_TIMEOUT_S" "${QEMU_SCHED[@]}" qemu-system-x86_64 -accel tcg -cpu Nehalem
        -m 1024 -smp "$QEMU_SMP" -nographic -no-reboot -nic none -serial mon:stdio
        -kernel "$VMLINUZ" -initrd "$INITRD"
        -drive "file=$WORK/root.img,if=virtio,format=raw"
        -drive "file=$WORK/results$n.img,if=virtio,format=raw"
        -append "root=/dev/vda rw console=ttyS0 quiet systemd.show_status=0 panic=-1 no_timer_check")
    if [ $VERBOSE = 1 ]; then "${qemu[@]}" </dev/null 2>&1 | tee "$OUT/console-boot$n.log"; rc=${PIPESTATUS[0]}
    else "${qemu[@]}" </dev/null > "$OUT/console-boot$n.log" 2>&1; rc=$?; fi
    set -e
    echo "boot${n}_wall_s $(( $(date +%s) - t0 ))" >> "$WORK/host-times.txt"
    mkdir -p "$OUT/boot$n"
    # (an all-zero disk is an empty tar archive: the guest's files must be there)
    if ! tar -C "$OUT/boot$n" -xf "$WORK/results$n.img" 2>/dev/null || [ ! -f "$OUT/boot$n/checks.txt" ]; then
        tr -d '\r' < "$OUT/console-boot$n.log" | tail -n 60 >&2
        die "boot $n: no results on the results disk (qemu exit $rc; console: $OUT/console-boot$n.log)"
    fi
    [ "$rc" = 0 ] || { tr -d '\r' < "$OUT/console-boot$n.log" | tail -n 40 >&2; die "boot $n: qemu exit $rc (124: timeout ${BOOT_TIMEOUT_S}s)"; }
    say "boot $n: $(( $(date +%s) - t0 )) s"
}
say "boot 1: install, start-up, scheduling, groups, stop, watchdog, restart (TCG, ${QEMU_SCHED[*]}, $QEMU_SMP vCPU)"
boot 1
if [ -f "$OUT/boot1/stage1-complete" ]; then
    say "boot 2: after the reboot, crash-loop limit, sandbox"
    boot 2
else
    say "boot 1 did not complete its stage: no second boot (the checks say what failed)"
fi
T_END=$(date +%s)
{
    echo "image_s $((T_IMAGE - T_START))"
    cat "$WORK/host-times.txt"
    echo "total_s $((T_END - T_START))"
} > "$OUT/host-times.txt"

# ---------------------------------------------------------------- 5. checks
set +e
python3 "$HERE/check.py" --results "$OUT" --summary "$OUT/summary.json"
rc=$?
set -e
sed 's/^/  /' "$OUT/host-times.txt"
[ $rc = 0 ] || die "checks failed (details above; results in $OUT)"
say "PASS: all checks passed; results in $OUT"
