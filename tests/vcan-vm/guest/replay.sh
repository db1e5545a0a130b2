#!/bin/sh
# Replay scenario: what the first scenario recorded, fed back with can-utils.
#
# The daemon's own commands (Set_Axis_State, Set_Controller_Mode,
# Set_Input_Torque, Clear_Errors, Set_Limits on the drive's node) are cut from
# the main capture (DAEMON marker .. PROF_B + REPLAY_AFTER_PROF_B_S) and played
# with canplayer, at their recorded times, into a fresh plant on vcan0 while
# candump records. No daemon runs. The host checks (check_capture.py replay):
#   - the log format round-trips: every replayed frame is on the bus, same id,
#     data and order, with its recorded spacing (canplayer reads what candump -L
#     wrote);
#   - the plant follows a recorded command stream as it followed the live
#     daemon: same axis states, crank speed close to the recorded one;
#   - when the stream ends, the plant's watchdog idles the axis.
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
awk -v a="$t_from" -v z="$t_prof" -v extra="$REPLAY_AFTER_PROF_B_S" -v node="$NODE_ID" '
    { ts = $1; gsub(/[()]/, "", ts); split($3, p, "#"); id = p[1] }
    length(id) != 3 { next }
    { v = 0; for (i = 1; i <= 3; i++) v = v * 16 + index("0123456789ABCDEF", substr(id, i, 1)) - 1 }
    int(v / 32) != node { next }
    { c = v % 32 }
    (c == 2 || c == 7 || c == 11 || c == 14 || c == 15 || c == 24) && ts + 0 >= a + 0 && ts + 0 <= z + extra { print }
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
kill -INT $PLANT
wait $PLANT
echo "plant exit $?"
sleep 0.2
kill $DUMP
wait $DUMP 2>/dev/null
echo "frames captured: $(wc -l < "$out/capture.log")"
