#!/bin/sh
# Smoke scenario: the kernel's SocketCAN path itself, with can-utils only.
# candump records vcan0 in log format (-L) while cansend puts a known set of
# frames on it: standard and extended ids, 0..8 data bytes, an RTR frame. The
# host checker (check_capture.py smoke) expects exactly these frames, in order.
out=$1
candump -L vcan0 > "$out/capture.log" &
dump=$!
sleep 0.5   # let candump bind before the first frame
for f in 123#DEADBEEF 7FF# 000#00 12345678#0102030405060708 00E#0000803E 001#R 1FFFFFFF#11223344556677; do
    cansend vcan0 "$f" || echo "cansend $f failed"
done
# 20 frames back to back (each cansend is a process start, slow under TCG): none
# may be lost on a local vcan with one reader.
i=0
while [ $i -lt 20 ]; do
    cansend vcan0 "$(printf '%03X#%08X' $((0x200 + i % 16)) $i)"
    i=$((i + 1))
done
sleep 0.5
kill $dump
wait $dump 2>/dev/null
echo "frames captured: $(wc -l < "$out/capture.log")"
