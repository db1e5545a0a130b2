#!/usr/bin/env bash
# systemd unit checks for CI: `systemd-analyze verify` is clean and the
# security exposure of systemd/vscreen.service is at most 2.0. Skips (exit 0,
# saying why) where systemd-analyze is not installed. The same checks, plus the
# consistency of the unit with sysusers.d, tmpfiles.d, the example config and
# the networkd files, run as the Rust test tests/systemd_units.rs.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v systemd-analyze >/dev/null; then
    echo "skipped: systemd-analyze is not installed (apt-get install systemd)"
    exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# verify insists that ExecStart's binary exists: point it at one that does
sed "s|^ExecStart=/usr/bin/vscreen |ExecStart=$(command -v true) |" systemd/vscreen.service >"$tmp/vscreen.service"

passed=0 failed=0
out=$(systemd-analyze verify "$tmp/vscreen.service" 2>&1) && [ -z "$out" ] && {
    echo "ok: systemd-analyze verify"; passed=$((passed + 1))
} || {
    echo "FAILED: systemd-analyze verify:"; echo "$out"; failed=$((failed + 1))
}
# --threshold is in tenths: exit non-zero above an exposure of 2.0
if score=$(systemd-analyze security --offline=yes --no-pager --threshold=20 "$tmp/vscreen.service" | tail -n 1); then
    echo "ok: $score"; passed=$((passed + 1))
else
    echo "FAILED: exposure above 2.0: $score"; failed=$((failed + 1))
fi
# The bench rig's plant unit (systemd/vscreen-plant.service), the same two checks.
sed "s|^ExecStart=/usr/bin/vscreen-plant |ExecStart=$(command -v true) |" systemd/vscreen-plant.service >"$tmp/vscreen-plant.service"
out=$(systemd-analyze verify "$tmp/vscreen-plant.service" 2>&1) && [ -z "$out" ] && {
    echo "ok: systemd-analyze verify vscreen-plant.service"; passed=$((passed + 1))
} || {
    echo "FAILED: systemd-analyze verify vscreen-plant.service:"; echo "$out"; failed=$((failed + 1))
}
if score=$(systemd-analyze security --offline=yes --no-pager --threshold=20 "$tmp/vscreen-plant.service" | tail -n 1); then
    echo "ok: $score"; passed=$((passed + 1))
else
    echo "FAILED: vscreen-plant.service exposure above 2.0: $score"; failed=$((failed + 1))
fi
echo "systemd: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
