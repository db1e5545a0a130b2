#!/bin/sh
# Main scenario (issue 7): the daemon and the virtual prototype as separate
# processes on vcan0, exactly as deployed, with candump recording everything.
#
#   plant up -> daemon up -> profile A applied, start (socket) -> speed hold A
#   -> profile B applied live -> plant goes silent (fault: daemon must command 0)
#   -> plant resumes -> fault-reset, start -> daemon SIGKILLed -> plant watchdog
#   idles the axis.
#
# Each step puts a marker frame (extended id 0x1FFFFFF0, ASCII tag) on vcan0 so
# the capture carries its own timeline; the verdict is the host checker's.
out=$1
. /vm/scenario.env
SOCK=/run/vscreen/control.sock

now() { cut -d' ' -f1 /proc/uptime; }
log() { echo "[$(now)] $*"; }
mark() { # mark TAG: a marker frame on the bus, and a line in events.txt
    taskset -c 1 cansend vcan0 "1FFFFFF0#$(printf '%s' "$1" | od -An -tx1 | tr -d ' \n')"
    echo "$(now) $1" >> "$out/events.txt"
}
until_plant_s() { # sleep until plant time $1
    d=$(awk -v t0="$T0" -v t="$1" -v n="$(now)" 'BEGIN { d = t0 + t - n; if (d < 0) d = 0; printf "%.2f", d }')
    sleep "$d"
}
ctl() { # ctl ARGS...: an operator command through the control socket, logged with its status
    log "vscreen $* --socket $SOCK"
    timeout 10 taskset -c 1 vscreen "$@" --socket "$SOCK" >> "$out/ctl.log" 2>&1
    rc=$?
    echo "  -> exit $rc" >> "$out/ctl.log"
    [ $rc = 0 ] || log "  vscreen $1 failed (exit $rc)"
    return $rc
}

# CPU 0 is the plant's alone (reniced); everything else runs on CPU 1, where the
# daemon's SCHED_FIFO loop thread preempts it whenever a tick is due. A plant that
# loses its CPU for 100 ms misses frames and its watchdog trips (seen, with the
# clients' start-up sharing CPU 0).
taskset -c 1 candump -L vcan0 > "$out/capture.log" &
DUMP=$!
sleep 0.3

# Plant time (its fault schedule) starts when the plant's loop does, which under
# TCG is 0.3-5 s after the launch: wait for its first heartbeat, so that T0 and
# the timeline below are plant time (at most one heartbeat period late).
HB_ID=$(printf '%03X' $(( (NODE_ID << 5) | 1 )))
taskset -c 1 candump -n 1 "vcan0,$HB_ID:7FF" > /dev/null &
FIRST_HB=$!
sleep 0.3
# The plant on CPU 0, the daemon's loop thread pins itself to CPU 1 (vm/vscreen.toml).
taskset -c 0 vscreen-plant --iface vcan0 --config /vm/plant.toml \
    --fault "silent@$T_SILENT" --fault "resume@$T_RESUME" \
    --json > "$out/plant-summary.json" 2> "$out/plant.log" &
PLANT=$!
renice -n -10 -p $PLANT > /dev/null
i=0
# (kill -0 would also succeed on the exited, not yet reaped candump: read its state)
alive() { st=$(sed -n 's/^State:[[:space:]]*\(.\).*/\1/p' /proc/$1/status 2>/dev/null); [ -n "$st" ] && [ "$st" != Z ]; }
while alive $FIRST_HB && [ $i -lt 200 ]; do sleep 0.05; i=$((i + 1)); done
kill $FIRST_HB 2>/dev/null
T0=$(now)
mark PLANT
log "plant up (first heartbeat after $(awk -v i=$i 'BEGIN { print i * 0.05 }') s)"

mark DAEMON
# What systemd's RuntimeDirectory= and StateDirectory= provide when deployed.
mkdir -p /run/vscreen /tmp/vscreen-state
taskset -c 1 vscreen run --config /vm/vscreen.toml > "$out/daemon.log" 2>&1 &
DAEMON=$!
i=0
while [ ! -S "$SOCK" ] && [ $i -lt 50 ]; do sleep 0.1; i=$((i + 1)); done
[ -S "$SOCK" ] || log "control socket $SOCK did not appear"
ctl status

ctl profile apply /vm/profiles/hold-a.toml
until_plant_s "$T_START1"
mark START1
ctl start

until_plant_s "$T_PROFILE_B"
mark PROF_B
ctl profile apply /vm/profiles/hold-b.toml

until_plant_s "$T_FAULT_RESET"
mark FLTRST
ctl fault-reset
until_plant_s "$T_START2"
mark START2
ctl start

until_plant_s "$T_KILL"
ctl status
# CPU used so far (utime + stime, in clock ticks of 1/100 s) and the guest's idle
# time: what the scenario costs the emulated CPUs (reported in summary.json).
{
    echo "elapsed_s $(awk -v t0="$T0" -v n="$(now)" 'BEGIN { print n - t0 }')"
    echo "daemon_cpu_ticks $(awk '{ print $14 + $15 }' /proc/$DAEMON/stat)"
    echo "plant_cpu_ticks $(awk '{ print $14 + $15 }' /proc/$PLANT/stat)"
    echo "candump_cpu_ticks $(awk '{ print $14 + $15 }' /proc/$DUMP/stat)"
    head -n 1 /proc/stat
} > "$out/cpu.txt"
# Kill first, reap, then mark: the daemon is certainly dead when the KILL marker
# goes out, so no command of its may follow the marker in the capture.
kill -9 $DAEMON
wait $DAEMON 2>/dev/null
mark KILL
log "daemon killed (SIGKILL)"

until_plant_s "$T_END"
mark END
kill -INT $PLANT
wait $PLANT
echo "plant exit $?" >> "$out/events.txt"
sleep 0.2
kill $DUMP
wait $DUMP 2>/dev/null
log "frames captured: $(wc -l < "$out/capture.log")"
