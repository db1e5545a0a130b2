#!/bin/sh
# Replay scenario: what the first scenario recorded, fed back with can-utils.
#
# The daemon's own commands (Set_Axis_State, Set_Controller_Mode,
# Set_Input_Torque, Clear_Errors, Set_Limits on the drive's node) are cut from
# the main capture and played with canplayer, at their recorded times, into a
# fresh plant on vcan0 while candump records. No daemon runs.
#
# The window is chosen so that what the host asserts does not depend on timing
# (issue 16): it runs from the DAEMON marker to REPLAY_RUN_S after the daemon's
# CLOSED_LOOP request (profile A's ramp from rest and the start of its hold), extended to the first
# Set_Input_Torque of smallest magnitude in the next half second (the host checks
# it is at most REPLAY_END_TORQUE_NM), so the torque the drive holds until its
# watchdog expires is too small to matter. Both plants
# start at rest at the crank's stable gravity equilibrium (vm/plant.toml q0_rad),
# so the recorded stream meets the state it met in the recording, whenever the
# plant's loop started. Replaying a speed loop's torques open loop for longer
# (tried: to PROF_B + 1.5 s) drifts (1.9..6.0 turn/s replayed for 2.99 recorded)
# and once reached the overspeed trip (VELOCITY_LIMIT_VIOLATION) instead of the
# watchdog. The host checks (check_capture.py replay):
#   - the log format round-trips: every replayed frame is on the bus, same id,
#     data and order, with its recorded spacing (canplayer reads what candump -L
#     wrote);
#   - the plant is at rest until the stream starts it, follows the recorded axis
#     states, and turns the crank as far as the recording did (within a factor);
#   - when the stream ends, the plant's watchdog idles the axis with exactly
#     WATCHDOG_TIMER_EXPIRED and no other error, ever.
out=$1
src=/out/main/capture.log
. /vm/scenario.env
now() { cut -d' ' -f1 /proc/uptime; }
[ -s "$src" ] || { echo "no main capture to replay ($src)"; exit 1; }

# Marker times (seconds.micros) in the main capture.
mt() { awk -v tag="$(printf '%s' "$1" | od -An -tx1 | tr -d ' \n' | tr a-f A-F)" \
    '$3 == "1FFFFFF0#" tag { gsub(/[()]/, "", $1); print $1; exit }' "$src"; }
t_plant=$(mt PLANT); t_from=$(mt DAEMON); t_prof=$(mt PROF_B)
[ -n "$t_plant" ] && [ -n "$t_from" ] && [ -n "$t_prof" ] || { echo "main capture lacks markers"; exit 1; }
node_hex=$(printf '%03X' $((NODE_ID << 5)))
# f32(hex): the magnitude of the little-endian IEEE 754 single in the first 8 hex digits of a
# frame's data (Set_Input_Torque's torque), enough for a magnitude test.
awk -v a="$t_from" -v run="$REPLAY_RUN_S" -v zmax="$t_prof" -v node="$NODE_ID" '
    function hexv(h,   i, v) { v = 0; for (i = 1; i <= length(h); i++) v = v * 16 + index("0123456789ABCDEF", substr(h, i, 1)) - 1; return v }
    function f32(d,   u, e, m) {
        u = hexv(substr(d, 7, 2) substr(d, 5, 2) substr(d, 3, 2) substr(d, 1, 2))
        e = int(u / 8388608) % 256; m = u % 8388608
        if (e == 0) return 0
        return (1 + m / 8388608) * p2(e - 127)   # magnitude only
    }
    # 2^k by multiplication: busybox awk here has no math library (no ^, no exp).
    function p2(k,   r) { r = 1; while (k > 0) { r *= 2; k-- } while (k < 0) { r /= 2; k++ } return r }
    { ts = $1; gsub(/[()]/, "", ts); split($3, p, "#"); id = p[1] }
    length(id) != 3 { next }
    { v = hexv(id) }
    int(v / 32) != node { next }
    { c = v % 32 }
    !(c == 2 || c == 7 || c == 11 || c == 14 || c == 15 || c == 24) || ts + 0 < a + 0 { next }
    # Never into profile B (the host fails a window that had to be cut here).
    ts + 0 > zmax + 0 { exit }
    { n++; line[n] = $0 }
    # The run starts at the recorded CLOSED_LOOP request (Set_Axis_State 8); it
    # ends on the smallest torque in the half second after REPLAY_RUN_S.
    c == 7 && substr(p[2], 1, 8) == "08000000" && t_cl == "" { t_cl = ts }
    c == 14 && t_cl != "" && ts + 0 >= t_cl + run {
        if (ts + 0 > t_cl + run + 0.5) exit
        m = f32(p[2]); if (best == "" || m < best_m) { best = n; best_m = m }
    }
    END { if (best == "") best = n; for (i = 1; i <= best; i++) print line[i] }
' "$src" > "$out/replayed.log"
n=$(wc -l < "$out/replayed.log")
echo "replaying $n daemon commands (node $NODE_ID, id base 0x$node_hex)"
[ "$n" -gt 0 ] || exit 1
t_first=$(head -n 1 "$out/replayed.log" | cut -d' ' -f1 | tr -d '()')
# Start the stream at the plant time its first frame had in the main run: the
# crank moves under gravity while IDLE, so the stream must meet the same state.
lead=$(awk -v a="$t_first" -v p="$t_plant" 'BEGIN { printf "%.3f", a - p }')
echo "first command at plant time $lead s"

taskset -c 1 candump -L vcan0 > "$out/capture.log" &
DUMP=$!
sleep 0.3
# T0 at the plant's first heartbeat (its loop's start), as in main.sh.
HB_ID=$(printf '%03X' $(( (NODE_ID << 5) | 1 )))
taskset -c 1 candump -n 1 "vcan0,$HB_ID:7FF" > /dev/null &
FIRST_HB=$!
sleep 0.3
taskset -c 0 vscreen-plant --iface vcan0 --config /vm/plant.toml --json > "$out/plant-summary.json" 2> "$out/plant.log" &
PLANT=$!
renice -n -10 -p $PLANT > /dev/null
i=0
# (kill -0 would also succeed on the exited, not yet reaped candump: read its state)
alive() { st=$(sed -n 's/^State:[[:space:]]*\(.\).*/\1/p' /proc/$1/status 2>/dev/null); [ -n "$st" ] && [ "$st" != Z ]; }
while alive $FIRST_HB && [ $i -lt 200 ]; do sleep 0.05; i=$((i + 1)); done
kill $FIRST_HB 2>/dev/null
T0=$(now)
cansend vcan0 "1FFFFFF0#$(printf '%s' PLANT | od -An -tx1 | tr -d ' \n')"
sleep "$(awk -v t0="$T0" -v l="$lead" -v n="$(now)" 'BEGIN { d = t0 + l - n; if (d < 0) d = 0; printf "%.2f", d }')"
taskset -c 1 canplayer -I "$out/replayed.log"
echo "canplayer exit $?"
# Longer than the plant watchdog (0.1 s) plus a heartbeat period, under TCG.
sleep 0.6
cansend vcan0 "1FFFFFF0#$(printf '%s' END | od -An -tx1 | tr -d ' \n')"
# What the guest gave the plant (reported in summary.json, never a bound).
{
    echo "elapsed_s $(awk -v t0="$T0" -v n="$(now)" 'BEGIN { print n - t0 }')"
    echo "plant_cpu_ticks $(awk '{ print $14 + $15 }' /proc/$PLANT/stat)"
} > "$out/cpu.txt"
kill -INT $PLANT
wait $PLANT
echo "plant exit $?"
sleep 0.2
kill $DUMP
wait $DUMP 2>/dev/null
echo "frames captured: $(wc -l < "$out/capture.log")"
