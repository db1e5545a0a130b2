#!/bin/sh
# Probe scenario: vscreen-can's SocketCanBus against the kernel (vcan-probe,
# tests/vcan-vm/probe), with candump recording what it put on the bus.
out=$1
candump -L vcan0 > "$out/capture.log" &
DUMP=$!
sleep 0.3
vcan-probe vcan0 > "$out/probe.json"
echo "vcan-probe exit $?"
sleep 0.3
kill $DUMP
wait $DUMP 2>/dev/null
echo "frames captured: $(wc -l < "$out/capture.log")"
