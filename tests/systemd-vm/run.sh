#!/usr/bin/env bash
# The unit as shipped, under systemd as PID 1, on a real kernel's vcan (issue 18).
#
# Builds (or takes from the cache) a Debian bookworm minbase root with systemd
# (base.sh), adds the CAN modules of the Debian kernel the vcan VM test boots,
# the release binaries and the repository's shipped files, and boots it twice
# under qemu (TCG). In the guest, vmtest.service (guest/stage.sh) installs
# vscreen with the README's own install and bench-rig commands (extracted from
# README.md here), runs vscreen.service against vscreen-plant.service on vcan0,
# and checks start-up, scheduling, the operator groups, stop, the watchdog
# restart, persistence across a restart and a reboot, the crash-loop limit, the
# sandbox and the exposure score. The host checks the CAN capture and writes
# every verdict to $TARGET/systemd-vm/summary.json.
#
# Usage: tests/systemd-vm/run.sh [--no-build] [--verbose]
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
        -h|--help) sed -n '2,21p' "$0"; exit 0 ;;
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

# ---------------------------------------------------------------- 2. build
if [ $BUILD = 1 ]; then
    say "cargo build --release -p vscreen -p vscreen-plant"
    (cd "$REPO" && cargo build --release --locked -p vscreen -p vscreen-plant) || die "release build failed"
fi
for b in vscreen vscreen-plant; do [ -x "$TARGET/release/$b" ] || die "missing $TARGET/release/$b"; done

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

# The repository's files a user has after `cargo build --release`, where the
# README's commands expect them (run from this directory in the guest).
SRC=$ROOT/opt/vscreen-src
mkdir -p "$SRC/target/release" "$SRC/firmware-sim"
cp "$TARGET/release/vscreen" "$TARGET/release/vscreen-plant" "$SRC/target/release/"
cp -a "$REPO/systemd" "$REPO/profiles" "$SRC/"
cp "$REPO/firmware-sim/plant.example.toml" "$SRC/firmware-sim/"

# The README's install commands, as a script, with the substitutions a bench
# user makes (each must apply: a README that changed shape fails here, loudly).
readme_block() { # the first ```sh block after the heading $1
    awk -v h="$1" '$0 == h { f = 1; next } f && /^```sh/ { g = 1; next } g && /^```/ { exit } g { print }' "$REPO/README.md"
}
install_sh=$WORK/install.sh
main_block=$(readme_block "### Install from a source tree (no package)")
bench_block=$(readme_block "### Bench rig (the virtual prototype on vcan0 instead of a drive on can0)")
[ -n "$main_block" ] || die "README.md has no '### Install from a source tree (no package)' sh block"
[ -n "$bench_block" ] || die "README.md has no '### Bench rig ...' sh block"
subst() { # subst PATTERN REPLACEMENT TEXT: sed on one line that must exist
    grep -qE "$1" <<<"$3" || die "README install block changed: no line matching '$1'"
    sed -E "s|$1|$2|" <<<"$3"
}
# Built on the host already (the binaries are in target/release).
main_block=$(subst '^cargo build --release$' ': cargo build --release  # done on the host' "$main_block")
# "then edit": the VM's settings (tests/systemd-vm/vm/vscreen.toml, 100 Hz for TCG).
main_block=$(subst '^(install -Dm0644 systemd/vscreen.toml.example /etc/vscreen/vscreen.toml).*$' \
    '\1 \&\& install -m0644 /opt/vmtest/vm/vscreen.toml /etc/vscreen/vscreen.toml' "$main_block")
# The bench block brings the bus up and starts the daemon; can0 never appears here.
main_block=$(subst '^install -m0644 systemd/network/80-can0.*$' '# can0 network files skipped: a bench rig on vcan0' "$main_block")
main_block=$(subst '^systemctl daemon-reload && systemctl enable --now vscreen$' \
    'systemctl daemon-reload \&\& systemctl enable vscreen  # started by the bench block' "$main_block")
bench_block=$(subst '^(install -Dm0644 firmware-sim/plant.example.toml /etc/vscreen/plant.toml).*$' \
    '\1 \&\& install -m0644 /opt/vmtest/vm/plant.toml /etc/vscreen/plant.toml' "$bench_block")
{
    echo "# generated by tests/systemd-vm/run.sh from README.md"
    echo "$main_block"
    echo "install -m0644 /opt/vmtest/vm/vm-hold-2hz.toml /etc/vscreen/profiles/"
    echo "$bench_block"
} > "$install_sh"

mkdir -p "$ROOT/opt/vmtest/vm"
cp "$install_sh" "$ROOT/opt/vmtest/install.sh"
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
# no_timer_check: at host load 25 the kernel's IO-APIC timer check failed under TCG
# (panic "IO-APIC + timer doesn't work", seen once); the usual remedy for VMs.
boot() { # boot N: one boot of the image, results from its second disk
    local n=$1 t0 rc
    truncate -s 0 "$WORK/results$n.img" && truncate -s 64M "$WORK/results$n.img"
    t0=$(date +%s)
    set +e
    local qemu=(timeout "$BOOT_TIMEOUT_S" nice -n "$QEMU_NICE" qemu-system-x86_64 -accel tcg -cpu Nehalem
        -m 1024 -smp 2 -nographic -no-reboot -nic none -serial mon:stdio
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
say "boot 1: install, start-up, scheduling, groups, stop, watchdog, restart (TCG, nice $QEMU_NICE)"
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
