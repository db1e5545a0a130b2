#!/bin/sh
# Plant-only scenario (no daemon): a scripted master made of cansend drives the
# virtual prototype on vcan0, so the plant's side of the bus is checked on its own:
# IDLE at power-up, CLOSED_LOOP after Set_Axis_State(8), the crank accelerating
# over under a constant Set_Input_Torque, and its watchdog idling the axis when the
# master falls silent.
out=$1
now() { cut -d' ' -f1 /proc/uptime; }
mark() { cansend vcan0 "1FFFFFF0#$(printf '%s' "$1" | od -An -tx1 | tr -d ' \n')"; }
candump -L vcan0 > "$out/capture.log" &
DUMP=$!
sleep 0.3
mark PLANT
vscreen-plant --iface vcan0 --config /vm/plant.toml --json > "$out/plant-summary.json" 2> "$out/plant.log" &
PLANT=$!
sleep 1
# Set_Input_Torque 0.05 N*m (the paper's drive case) every 20 ms for 1.4 s (well
# inside the 0.1 s watchdog), started before the arming request: cangen takes a
# few hundred ms to start under TCG, longer than the watchdog.
cangen vcan0 -g 20 -I 00E -L 4 -D CDCC4C3D -n 70 &
GEN=$!
sleep 0.4
mark ARM
cansend vcan0 007#08000000           # Set_Axis_State CLOSED_LOOP_CONTROL
wait $GEN
mark STOP
sleep 0.6
mark END
kill -INT $PLANT
wait $PLANT
echo "plant exit $?"
sleep 0.2
kill $DUMP
wait $DUMP 2>/dev/null
echo "frames captured: $(wc -l < "$out/capture.log")"
