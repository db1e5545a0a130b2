#!/usr/bin/env bash
# systemd unit checks for CI: `systemd-analyze verify` is clean and the
# security exposure of systemd/vscreen.service and systemd/vscreen-hmi.service
# is at most 2.0. Skips (exit 0,
# saying why) where systemd-analyze is not installed; fails under CI=true. The same checks, plus the
# consistency of the unit with sysusers.d, tmpfiles.d, the example config and
# the networkd files, run as the Rust test tests/systemd_units.rs.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v systemd-analyze >/dev/null; then
    if [ "${CI:-}" = true ]; then
        echo "FAILED: systemd-analyze is not installed (CI=true: apt-get install systemd)" >&2
        exit 1
    fi
    echo "skipped: systemd-analyze is not installed (apt-get install systemd)"
    exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
passed=0 failed=0
# the daemon, the operators' page and the bench rig's plant (systemd/vscreen-plant.service)
for unit in vscreen vscreen-hmi vscreen-plant; do
    # verify insists that ExecStart's binary exists: point it at one that does
    sed -e "s|^ExecStart=/usr/bin/vscreen-plant |ExecStart=$(command -v true) |" \
        -e "s|^ExecStart=/usr/bin/vscreen |ExecStart=$(command -v true) |" "systemd/$unit.service" >"$tmp/$unit.service"
    out=$(systemd-analyze verify "$tmp/$unit.service" 2>&1) && [ -z "$out" ] && {
        echo "ok: systemd-analyze verify $unit.service"; passed=$((passed + 1))
    } || {
        echo "FAILED: systemd-analyze verify $unit.service:"; echo "$out"; failed=$((failed + 1))
    }
    # --threshold is in tenths: exit non-zero above an exposure of 2.0
    if score=$(systemd-analyze security --offline=yes --no-pager --threshold=20 "$tmp/$unit.service" | tail -n 1); then
        echo "ok: $unit.service $score"; passed=$((passed + 1))
    else
        echo "FAILED: $unit.service exposure above 2.0: $score"; failed=$((failed + 1))
    fi
done
echo "systemd: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
