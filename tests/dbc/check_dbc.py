#!/usr/bin/env python3
"""Cross-check vscreen's CAN codec against dbc/vscreen.dbc with an independent DBC parser.

The Rust example `crates/can/examples/dbc_vectors.rs` encodes one frame of every CANSimple
message (node 0, firmware 0.6.x) and every telemetry frame with vscreen's own codec and
writes them as a `candump -L` log plus `expected.json` (each signal's physical value and the
tolerance its scaling allows: 0 for floats and integers, half an LSB for scaled telemetry).
This script decodes the log with Python cantools and checks, for every frame:

- the id is a message of the DBC, standard/extended as the DBC says;
- the data length equals the DBC message length (RTR frames: the DBC length is the DLC);
- the set of decoded signals is exactly the set expected (no signal left unchecked);
- every signal value is within tolerance;

and that every message of the DBC was exercised. Finally it proves it can fail: every data
frame is re-checked with one payload bit flipped and must then produce a mismatch.

Usage:
    python3 tests/dbc/check_dbc.py [DBC] [VECTOR_DIR]
(defaults: dbc/vscreen.dbc, target/dbc-vectors; the vectors are generated with cargo if the
directory has none.) Exit status 0 on success, 1 with a report otherwise.
"""

import json
import math
import os
import re
import subprocess
import sys

import cantools

LINE = re.compile(r"^\((\d+)\.(\d+)\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R\d?|[0-9A-Fa-f]*)\s*$")


def parse_candump(path):
    frames = []
    with open(path) as f:
        for n, raw in enumerate(f, 1):
            if not raw.strip():
                continue
            m = LINE.match(raw)
            if not m:
                raise SystemExit(f"{path}:{n}: not a candump -L line: {raw!r}")
            id_s, payload = m.group(4), m.group(5)
            extended = len(id_s) == 8
            rtr = payload.startswith("R")
            data = b"" if rtr else bytes.fromhex(payload)
            dlc = (int(payload[1:]) if len(payload) > 1 else 0) if rtr else len(data)
            frames.append({"line": n, "id": int(id_s, 16), "extended": extended, "rtr": rtr, "dlc": dlc, "data": data})
    return frames


def check_frame(db, fr, exp):
    """Return a list of problems for one frame against its expectation."""
    problems = []
    where = f"line {fr['line']} ({exp['message']})"
    try:
        msg = db.get_message_by_frame_id(fr["id"])
    except KeyError:
        return [f"{where}: id {fr['id']:#x} is not in the DBC"]
    if msg.name != exp["message"]:
        problems.append(f"{where}: id {fr['id']:#x} is {msg.name} in the DBC")
    if bool(msg.is_extended_frame) != fr["extended"]:
        problems.append(f"{where}: extended={fr['extended']} but DBC says {msg.is_extended_frame}")
    if fr["rtr"] != exp["rtr"]:
        problems.append(f"{where}: rtr={fr['rtr']} expected {exp['rtr']}")
    if fr["rtr"]:
        if fr["dlc"] != msg.length:
            problems.append(f"{where}: RTR DLC {fr['dlc']} != DBC length {msg.length}")
        return problems
    if len(fr["data"]) != msg.length:
        problems.append(f"{where}: {len(fr['data'])} data bytes, DBC length {msg.length}")
        return problems
    decoded = db.decode_message(fr["id"], fr["data"], decode_choices=False, scaling=True)
    want = exp["signals"]
    if set(decoded) != set(want):
        problems.append(f"{where}: signals {sorted(decoded)} != expected {sorted(want)}")
    for name, (value, tol) in want.items():
        if name not in decoded:
            continue
        got = float(decoded[name])
        if not (math.isfinite(got) and abs(got - value) <= tol):
            problems.append(f"{where}: {name} = {got!r}, expected {value!r} +- {tol!r}")
    return problems


def main():
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    dbc = sys.argv[1] if len(sys.argv) > 1 else os.path.join(root, "dbc", "vscreen.dbc")
    vdir = sys.argv[2] if len(sys.argv) > 2 else os.path.join(root, "target", "dbc-vectors")
    log, expf = os.path.join(vdir, "vectors.log"), os.path.join(vdir, "expected.json")
    if not (os.path.exists(log) and os.path.exists(expf)):
        subprocess.run(
            ["cargo", "run", "-q", "-p", "vscreen-can", "--example", "dbc_vectors", "--", vdir],
            cwd=root, check=True)
    db = cantools.database.load_file(dbc, strict=True)
    frames = parse_candump(log)
    with open(expf) as f:
        expected = json.load(f)
    problems = []
    if len(frames) != len(expected):
        problems.append(f"{len(frames)} frames in the log, {len(expected)} expectations")
    seen = set()
    checked_signals = 0
    for fr, exp in zip(frames, expected):
        problems += check_frame(db, fr, exp)
        seen.add(exp["message"])
        checked_signals += 0 if fr["rtr"] else len(exp["signals"])
    missing = sorted(m.name for m in db.messages if m.name not in seen)
    if missing:
        problems.append(f"DBC messages without a test vector: {missing}")
    # The check must be able to fail: flip one bit of every frame that has signals.
    undetected = []
    for fr, exp in zip(frames, expected):
        if fr["rtr"] or not exp["signals"]:
            continue
        for byte in range(len(fr["data"])):
            bad = dict(fr, data=bytes(b ^ (0x01 if i == byte else 0) for i, b in enumerate(fr["data"])))
            covered = any(
                s.start // 8 <= byte < (s.start + s.length + 7) // 8
                for s in db.get_message_by_frame_id(fr["id"]).signals)
            if covered and not check_frame(db, bad, exp):
                undetected.append(f"line {fr['line']} byte {byte}")
    if undetected:
        problems.append(f"bit flips not detected: {undetected}")
    if problems:
        print("DBC cross-check FAILED:")
        for p in problems:
            print("  " + p)
        return 1
    print(f"DBC cross-check ok: {len(frames)} frames, {checked_signals} signals, "
          f"{len(db.messages)} DBC messages all exercised, bit flips detected")
    return 0


if __name__ == "__main__":
    sys.exit(main())
