#!/usr/bin/env bash
# The demo's loop against the host's own latency floor, back to back.
#
# For each rate (1 kHz: cyclictest -i 1000; 4 kHz: -i 250) run
#   cyclictest -m -p 50 -t 1 -i INTERVAL -D SECONDS -q -h 20000
# (rt-tests: one SCHED_FIFO 50 thread, memory locked, sleeping to absolute deadlines
# with clock_nanosleep and recording how late it woke) and then
#   vscreen demo --seconds SECONDS --rate-hz RATE --json --quiet
# (the same measure: lateness of each wake-up against its absolute deadline, loop
# thread SCHED_FIFO 50), and print both p99s and their ratio. Goal: demo p99 <= 1.5 x
# cyclictest p99 measured in the same run.
#
# --also-unpinned runs the demo a second time per rate with `--no-pin` (loop and plant
# threads not pinned to their own CPUs, deadlines not phased): the A/B of issue 14.
#
# Usage: tests/latency/compare.sh [--seconds S] [--rounds N] [--vscreen PATH] [--json] [--also-unpinned]
# Needs root (or CAP_SYS_NICE) for SCHED_FIFO, and rt-tests (`apt-get install rt-tests`).
# Under CI=true a missing cyclictest or a refused SCHED_FIFO is a failure, elsewhere
# it is said and skipped. The exit status is 0 whatever the ratio (the host decides
# it; this script measures), unless --require-goal is given.
set -euo pipefail
cd "$(dirname "$0")/../.."

seconds=10
rounds=1
vscreen=target/release/vscreen
json=0
require_goal=0
variants=(pinned)
while [ $# -gt 0 ]; do
    case "$1" in
        --seconds) seconds="$2"; shift 2 ;;
        --rounds) rounds="$2"; shift 2 ;;
        --vscreen) vscreen="$2"; shift 2 ;;
        --json) json=1; shift ;;
        --require-goal) require_goal=1; shift ;;
        --also-unpinned) variants=(pinned unpinned); shift ;;
        *) echo "compare.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done

skip_or_fail() {
    if [ "${CI:-}" = "true" ]; then
        echo "latency compare: FAIL: $1" >&2
        exit 1
    fi
    echo "latency compare: SKIPPED: $1" >&2
    exit 0
}
command -v cyclictest >/dev/null || skip_or_fail "cyclictest not installed (apt-get install rt-tests)"
command -v python3 >/dev/null || skip_or_fail "python3 needed to read the results"
[ -x "$vscreen" ] || { cargo build --release --quiet --bin vscreen; }
chrt -f 50 true 2>/dev/null || skip_or_fail "SCHED_FIFO refused (run as root or with CAP_SYS_NICE)"

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

# p99 (us) of a cyclictest histogram (-h): lines "USEC COUNT" per bucket, then
# "# Histogram Overflows: N" for samples beyond the last bucket (counted as the worst).
cyclictest_p99() {
    python3 - "$1" <<'PY'
import sys
counts, over = [], 0
for line in open(sys.argv[1]):
    if line.startswith("# Histogram Overflows:"):
        over = int(line.split(":")[1].split()[0])
    elif line[:1].isdigit():
        us, n = line.split()[:2]
        counts.append((int(us), int(n)))
total = sum(n for _, n in counts) + over
want, seen = 0.99 * total, 0
for us, n in counts:
    seen += n
    if seen >= want:
        print(us, total, over); break
else:
    print(counts[-1][0] + 1 if counts else 0, total, over)
PY
}

echo "latency compare: $(date -u +%Y-%m-%dT%H:%M:%SZ), $(nproc) CPUs, load $(cut -d' ' -f1-3 /proc/loadavg), ${seconds} s per run, ${rounds} round(s)"
results=()
for round in $(seq "$rounds"); do
    for rate in 1000 4000; do
        interval=$((1000000 / rate))
        cyclictest -m -p 50 -t 1 -i "$interval" -D "${seconds}s" -q -h 20000 >"$tmp/cyc.txt" 2>"$tmp/cyc.err" \
            || { cat "$tmp/cyc.err" >&2; skip_or_fail "cyclictest failed"; }
        read -r cyc_p99 cyc_n cyc_over < <(cyclictest_p99 "$tmp/cyc.txt")
        cyc_max=$(sed -n 's/^# Max Latencies: *\([0-9]*\).*/\1/p' "$tmp/cyc.txt" | head -1)
        # the same cyclictest run is the floor for each variant of the demo
        for variant in "${variants[@]}"; do
        pin_arg=""
        [ "$variant" = unpinned ] && pin_arg="--no-pin"
        "$vscreen" demo --seconds "$seconds" --rate-hz "$rate" --json --quiet $pin_arg >"$tmp/demo.json" 2>"$tmp/demo.err" \
            || { cat "$tmp/demo.err" >&2; echo "latency compare: demo failed" >&2; exit 1; }
        line=$(python3 - "$tmp/demo.json" "$rate" "$cyc_p99" "$cyc_max" "$cyc_n" "$round" "$variant" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
rate, cyc_p99, cyc_max, cyc_n, rnd = int(sys.argv[2]), float(sys.argv[3]), sys.argv[4], sys.argv[5], sys.argv[6]
variant = sys.argv[7]
fifo = any("SCHED_FIFO priority" in l for l in d["rt"])
p99 = d["jitter"]["p99_ns"] / 1e3
ratio = p99 / cyc_p99 if cyc_p99 > 0 else float("inf")
print(json.dumps({"round": int(rnd), "rate_hz": rate, "demo": variant, "cyclictest_p99_us": cyc_p99,
                  "cyclictest_max_us": int(cyc_max or 0), "cyclictest_samples": int(cyc_n),
                  "demo_p50_us": d["jitter"]["p50_ns"] / 1e3, "demo_p99_us": p99,
                  "demo_max_us": d["jitter"]["max_ns"] / 1e3, "demo_overruns": d["overruns"],
                  "demo_ticks": d["ticks"], "demo_sched_fifo": fifo, "ratio": round(ratio, 2),
                  "goal_met": ratio <= 1.5}))
PY
)
        results+=("$line")
        if [ "$json" = 0 ]; then
            python3 -c '
import json, sys
r = json.loads(sys.argv[1])
print("  {rate_hz:>4} Hz {demo:>8}  cyclictest p99 {cyclictest_p99_us:7.0f} us (max {cyclictest_max_us} us)   "
      "demo p99 {demo_p99_us:7.1f} us (p50 {demo_p50_us:.1f}, max {demo_max_us:.0f}, overruns {demo_overruns})   "
      "ratio {ratio:5.2f}  {v}".format(v="goal met" if r["goal_met"] else "GOAL MISSED (> 1.5)", **r))
' "$line"
        fi
        done
    done
done
echo "latency compare: load after $(cut -d' ' -f1-3 /proc/loadavg)"
if [ "$json" = 1 ]; then
    printf '%s\n' "${results[@]}" | python3 -c 'import json,sys; print(json.dumps([json.loads(l) for l in sys.stdin], indent=2))'
fi
if [ "$require_goal" = 1 ]; then
    printf '%s\n' "${results[@]}" | python3 -c 'import json,sys; sys.exit(0 if all(json.loads(l)["goal_met"] for l in sys.stdin) else 1)'
fi
