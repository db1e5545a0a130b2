#!/usr/bin/env bash
# The real SocketCAN path on a real Linux kernel's vcan, under qemu (issue 7).
#
# This machine's (and CI's) kernel has no CAN at all, so the daemon and the
# virtual prototype are proven here on Debian's kernel booted with TCG: build the
# release binaries, pack them with busybox, can-utils and the CAN modules into an
# initramfs, boot it, run the scenarios in the guest as separate processes on
# vcan0 exactly as deployed, bring the results back and check them on the host
# from the candump capture itself.
#
# Usage: tests/vcan-vm/run.sh [--scenarios smoke,probe,main,replay] [--no-build] [--verbose]
#
# Results (documented in tests/vcan-vm/README.md), under $TARGET/vcan-vm/:
#   console.log          the guest console (printed on failure)
#   <scenario>/          what the guest produced: capture.log (candump -L),
#                        the programs' own logs and summaries
#   summary.json         the host checker's verdicts and measurements
#   timings.txt          wall time of each phase of this script
# Exit status: 0 only if the guest ran every scenario and every check passed.
set -euo pipefail

HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
TARGET=${CARGO_TARGET_DIR:-$REPO/target}
OUT=$TARGET/vcan-vm
WORK=$OUT/.work
SCENARIOS=smoke,probe,main,replay
BUILD=1
VERBOSE=0
# Guest wall-clock budget. The whole guest run is tens of seconds; this only
# bounds a hang (a guest that never powers off).
QEMU_TIMEOUT_S=${VCAN_VM_TIMEOUT_S:-240}
# The emulated CPU (qemu -cpu).
QEMU_CPU=${VCAN_VM_CPU:-Nehalem}

while [ $# -gt 0 ]; do
    case "$1" in
        --scenarios) SCENARIOS=$2; shift 2 ;;
        --no-build) BUILD=0; shift ;;
        --verbose|-v) VERBOSE=1; shift ;;
        -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "run.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done

T_START=$(date +%s.%N)
phase_t0=$T_START
timings=()
phase() { # phase NAME: close the previous phase's timer
    local now; now=$(date +%s.%N)
    timings+=("$(awk -v a="$phase_t0" -v b="$now" -v n="$1" 'BEGIN{printf "%-22s %6.1f s", n, b - a}')")
    phase_t0=$now
}
say() { printf '[vcan-vm %s] %s\n' "$(date -u +%H:%M:%S)" "$*"; }
die() { printf '[vcan-vm] FAILED: %s\n' "$*" >&2; exit 1; }

has() { [[ ",$SCENARIOS," == *,$1,* ]]; }
needs_daemon() { has main || has replay; }
needs_binaries() { needs_daemon || has plantonly || has plantcost; }
needs_probe() { has probe; }

# ---------------------------------------------------------------- 1. tools
need_apt=()
for pkg in qemu-system-x86 linux-image-amd64 busybox-static can-utils cpio; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    say "installing ${need_apt[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi
if ! python3 -c 'import cantools' 2>/dev/null; then
    say "installing cantools (the checker decodes telemetry with the project's DBC)"
    python3 -m pip install -q cantools || die "pip install cantools"
fi
phase "install"

K=${VCAN_VM_KERNEL:-$(ls /lib/modules | sort -V | tail -1)}
VMLINUZ=/boot/vmlinuz-$K
[ -r "$VMLINUZ" ] || die "no kernel image $VMLINUZ (linux-image-amd64 installed? modules: $(ls /lib/modules))"

# ---------------------------------------------------------------- 2. build
if needs_binaries; then
    if [ $BUILD = 1 ]; then
        pkgs=(-p vscreen-plant); bins=(vscreen-plant)
        if needs_daemon; then pkgs+=(-p vscreen); bins+=(vscreen); fi
        say "cargo build --release ${pkgs[*]}"
        (cd "$REPO" && cargo build --release --locked "${pkgs[@]}") || die "release build failed"
    fi
    bins=(vscreen-plant); needs_daemon && bins+=(vscreen)
    for b in "${bins[@]}"; do
        [ -x "$TARGET/release/$b" ] || die "missing $TARGET/release/$b (build failed or --no-build without a build)"
    done
fi
if needs_probe; then
    if [ $BUILD = 1 ]; then
        # Its own workspace (tests/vcan-vm/probe/Cargo.toml), the shared target dir.
        say "cargo build --release vcan-probe"
        (cd "$REPO" && cargo build --release --manifest-path tests/vcan-vm/probe/Cargo.toml \
            --target-dir "$TARGET") || die "vcan-probe build failed"
    fi
    [ -x "$TARGET/release/vcan-probe" ] || die "missing $TARGET/release/vcan-probe"
fi
phase "release build"

# ---------------------------------------------------------------- 3. initramfs
rm -rf "$WORK" && mkdir -p "$WORK"
rm -rf "${OUT:?}"/{smoke,probe,plantonly,main,replay,summary.json,console.log,timings.txt,guest-times.txt,boot-failure.txt}
ROOT=$WORK/root
mkdir -p "$ROOT"/{bin,sbin,dev,proc,sys,tmp,mods,vm,scenarios,lib,lib64,usr/lib}

cp /bin/busybox "$ROOT/bin/busybox" 2>/dev/null || cp "$(command -v busybox)" "$ROOT/bin/busybox"
for applet in $("$ROOT/bin/busybox" --list); do
    [ -e "$ROOT/bin/$applet" ] || ln -s busybox "$ROOT/bin/$applet"
done

# copy_elf SRC DEST: an executable and every shared library ldd names for it,
# at the same paths (the loader looks for them where the host's ldd found them).
copy_elf() {
    local src=$1 dest=$2
    cp "$src" "$ROOT/$dest"
    # Debug info would triple the initramfs (and its unpacking time under TCG).
    strip --strip-debug "$ROOT/$dest" 2>/dev/null || true
    local lib
    for lib in $(ldd "$src" 2>/dev/null | grep -oE '/[^ ]+' || true); do
        if [ ! -e "$ROOT$lib" ]; then
            mkdir -p "$ROOT$(dirname "$lib")"
            cp -L "$lib" "$ROOT$lib"
        fi
    done
}
for tool in candump cansend canplayer cangen; do
    copy_elf "$(command -v $tool)" "bin/$tool"
done
if needs_binaries; then
    copy_elf "$TARGET/release/vscreen-plant" bin/vscreen-plant
    if needs_daemon; then copy_elf "$TARGET/release/vscreen" bin/vscreen; fi
fi
if needs_probe; then copy_elf "$TARGET/release/vcan-probe" bin/vcan-probe; fi

# The CAN modules, in the order they must be inserted; busybox insmod cannot read
# compressed modules, so .ko.xz / .ko.zst are unpacked here.
MODDIR=/lib/modules/$K/kernel
for m in net/can/can net/can/can-raw drivers/net/can/dev/can-dev drivers/net/can/vcan; do
    name=$(basename "$m")
    if [ -f "$MODDIR/$m.ko" ]; then cp "$MODDIR/$m.ko" "$ROOT/mods/$name.ko"
    elif [ -f "$MODDIR/$m.ko.xz" ]; then xz -dc "$MODDIR/$m.ko.xz" > "$ROOT/mods/$name.ko"
    elif [ -f "$MODDIR/$m.ko.zst" ]; then zstd -qdc "$MODDIR/$m.ko.zst" > "$ROOT/mods/$name.ko"
    else die "kernel $K has no module $m.ko(.xz|.zst)"; fi
done

cp "$HERE/guest/init" "$ROOT/init"
cp "$HERE"/guest/*.sh "$ROOT/scenarios/"
[ -d "$HERE/vm" ] && cp -r "$HERE/vm/." "$ROOT/vm/"
chmod +x "$ROOT/init" "$ROOT"/scenarios/*.sh
(cd "$ROOT" && find . | cpio -o -H newc --quiet | gzip -1 > "$WORK/initrd.gz")
say "initramfs $(du -h "$WORK/initrd.gz" | cut -f1) (kernel $K)"
phase "initramfs"

# ---------------------------------------------------------------- 4. boot
RESULTS_B64=$WORK/ttyS1.txt
# The guest's vCPUs are host threads competing with whatever else the host runs
# (parallel cargo builds on the 2-core CI machine): as root, qemu runs at nice -19
# so that a build beside it slows the guest less (VCAN_VM_NICE; 0 = off). At
# -10 a load of 15 (eight parallel builds) still starved the guest to 50 % tick
# overruns and an encoder-silence fault; -19 gives its vCPU threads most of a core.
QEMU_NICE=${VCAN_VM_NICE:-$([ "$(id -u)" = 0 ] && echo -19 || echo 0)}
# Nice alone was not enough: at host load 11 (four helpers' builds on the 2 cores)
# the guest still lost its vCPUs for 100-130 ms, past the drive's 0.1 s watchdog,
# in most runs (issue 16). As root, qemu's threads run SCHED_RR 1 (VCAN_VM_RT=0:
# off): they preempt every normal task whenever the guest has work, as the real
# controller's loop would on its own machine. The guest needs about 0.6-0.9 of a
# CPU (measured: plant 0.30, daemon 0.15, candump 0.16 of a vCPU, plus TCG), and
# the kernel's RT throttling (sched_rt_runtime_us, 95 %) keeps the host alive.
QEMU_RT=${VCAN_VM_RT:-$([ "$(id -u)" = 0 ] && chrt -r 1 true 2>/dev/null && echo 1 || echo 0)}
QEMU_SCHED=(nice -n "$QEMU_NICE")
[ "$QEMU_RT" = 1 ] && QEMU_SCHED=(chrt -r 1)
say "booting the guest (TCG, ${QEMU_SCHED[*]}), scenarios: $SCENARIOS"
set +e
if [ $VERBOSE = 1 ]; then
    timeout "$QEMU_TIMEOUT_S" "${QEMU_SCHED[@]}" qemu-system-x86_64 -accel tcg -cpu "$QEMU_CPU" -m 512 -smp 2 \
        -nographic -no-reboot -nic none -serial mon:stdio -serial "file:$RESULTS_B64" \
        -kernel "$VMLINUZ" -initrd "$WORK/initrd.gz" \
        -append "console=ttyS0 quiet panic=-1 vmscen=$SCENARIOS" </dev/null 2>&1 | tee "$OUT/console.log"
    qemu_rc=${PIPESTATUS[0]}
else
    timeout "$QEMU_TIMEOUT_S" "${QEMU_SCHED[@]}" qemu-system-x86_64 -accel tcg -cpu "$QEMU_CPU" -m 512 -smp 2 \
        -nographic -no-reboot -nic none -serial mon:stdio -serial "file:$RESULTS_B64" \
        -kernel "$VMLINUZ" -initrd "$WORK/initrd.gz" \
        -append "console=ttyS0 quiet panic=-1 vmscen=$SCENARIOS" </dev/null >"$OUT/console.log" 2>&1
    qemu_rc=$?
fi
set -e
phase "guest run"

show_console() {
    echo "----- guest console ($OUT/console.log) -----" >&2
    tr -d '\r' < "$OUT/console.log" >&2 || true
    echo "----- end of guest console -----" >&2
}
if [ "$qemu_rc" = 124 ]; then show_console; die "guest did not power off within ${QEMU_TIMEOUT_S}s"; fi
if [ "$qemu_rc" != 0 ]; then show_console; die "qemu exited with status $qemu_rc"; fi

# ---------------------------------------------------------------- 5. results
tr -d '\r' < "$RESULTS_B64" > "$WORK/ttyS1.clean"
begin=$(grep -m1 '^VSCREEN-RESULTS-BEGIN ' "$WORK/ttyS1.clean" || true)
if [ -z "$begin" ] || ! grep -q '^VSCREEN-RESULTS-END$' "$WORK/ttyS1.clean"; then
    show_console; die "no complete results block on the guest's ttyS1"
fi
want_sum=${begin#VSCREEN-RESULTS-BEGIN }
sed -n '/^VSCREEN-RESULTS-BEGIN /,/^VSCREEN-RESULTS-END$/p' "$WORK/ttyS1.clean" | sed '1d;$d' \
    | base64 -d > "$WORK/results.tgz" || { show_console; die "results block is not valid base64"; }
got_sum=$(sha256sum "$WORK/results.tgz" | cut -d' ' -f1)
[ "$got_sum" = "$want_sum" ] || { show_console; die "results corrupted in transfer (sha256 $got_sum, guest said $want_sum)"; }
tar -xzf "$WORK/results.tgz" -C "$OUT"
if [ -f "$OUT/boot-failure.txt" ]; then show_console; die "guest: $(cat "$OUT/boot-failure.txt")"; fi
phase "results transfer"

# ---------------------------------------------------------------- 6. check
say "checking the captures on the host"
set +e
python3 "$HERE/check_capture.py" --results "$OUT" --scenarios "$SCENARIOS" --summary "$OUT/summary.json"
check_rc=$?
set -e
phase "host checks"

T_END=$(date +%s.%N)
{
    printf '%s\n' "${timings[@]}"
    awk -v a="$T_START" -v b="$T_END" 'BEGIN{printf "%-22s %6.1f s\n", "total", b - a}'
    sed 's/^/guest: /' "$OUT/guest-times.txt" 2>/dev/null || true
} > "$OUT/timings.txt"
sed 's/^/  /' "$OUT/timings.txt"

if [ "$check_rc" != 0 ]; then
    show_console
    die "host checks failed (details above; results in $OUT)"
fi
say "PASS: all checks passed; results in $OUT"
