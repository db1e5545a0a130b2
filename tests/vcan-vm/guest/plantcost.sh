#!/bin/sh
# Cost of the plant in the guest: CPU seconds per simulated second.
out=$1
for cfg in /vm/plant.toml; do
    time vscreen-plant --iface vcan0 --config $cfg --seconds 3 --json > "$out/plant-summary.json"
done
cat /proc/loadavg
