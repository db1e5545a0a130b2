#!/usr/bin/env python3
"""Host-side checks of what the vcan guest recorded (tests/vcan-vm/run.sh).

Every verdict here comes from the candump capture itself (`candump -L`, one
frame per line: `(seconds.micros) iface ID#DATA`), decoded independently of the
Rust codec: CANSimple by its published layout (arbitration id =
node_id << 5 | cmd_id, little-endian payloads), vscreen's 29-bit telemetry with
the project's DBC through cantools. What the programs say about themselves
(their logs and summaries) is reported next to it, never trusted for a verdict.

Usage: check_capture.py --results DIR --scenarios smoke,main,replay [--summary FILE]
       check_capture.py --self-test
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import struct
import sys
from pathlib import Path

# ----------------------------------------------------------------- the log format

LOG_LINE = re.compile(
    r"^\((?P<ts>\d+\.\d+)\)\s+(?P<iface>\S+)\s+(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    r"(?P<sep>##?)(?P<rest>\S*)$"
)


@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame of a candump -L capture."""

    t_s: float  # receive time on the guest's wall clock, s
    iface: str
    can_id: int  # raw id bits, without the extended flag
    extended: bool  # 29-bit id (written with 8 hex digits by candump)
    rtr: bool
    data: bytes
    line_no: int  # 1-based line in the capture, for error messages

    def text(self) -> str:
        """The frame as cansend/candump write it (for error messages)."""
        ident = f"{self.can_id:08X}" if self.extended else f"{self.can_id:03X}"
        body = "R" if self.rtr else self.data.hex().upper()
        return f"{ident}#{body}"


class CaptureError(Exception):
    """A capture that cannot be read at all (names file and line)."""


def parse_log(path: Path) -> list[Frame]:
    """Parse a candump -L file; any malformed line is an error naming it."""
    if not path.is_file():
        raise CaptureError(f"{path}: capture missing")
    frames = []
    for n, raw in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        m = LOG_LINE.match(line)
        if not m:
            raise CaptureError(f"{path}:{n}: not a candump -L line: {line!r}")
        if m["sep"] == "##":
            raise CaptureError(f"{path}:{n}: CAN FD frame on a classic CAN bus: {line!r}")
        ident = m["id"]
        rest = m["rest"]
        rtr = rest.startswith("R")
        if rtr:
            data = b""
        else:
            if len(rest) % 2 or len(rest) > 16:
                raise CaptureError(f"{path}:{n}: bad data field {rest!r}")
            data = bytes.fromhex(rest)
        frames.append(
            Frame(float(m["ts"]), m["iface"], int(ident, 16), len(ident) == 8, rtr, data, n)
        )
    return frames


# ----------------------------------------------------------------- check bookkeeping


class Report:
    """Collects named checks; each failure says which check, which frame, when."""

    def __init__(self, scenario: str):
        self.scenario = scenario
        self.checks: list[dict] = []
        self.measured: dict = {}

    def check(self, name: str, ok: bool, detail: str) -> bool:
        self.checks.append({"check": name, "ok": bool(ok), "detail": detail})
        mark = "ok  " if ok else "FAIL"
        print(f"  [{mark}] {self.scenario}: {name}: {detail}")
        return ok

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c["ok"] for c in self.checks)

    def as_json(self) -> dict:
        return {"ok": self.ok, "checks": self.checks, "measured": self.measured}


def scenario_status(rep: Report, sdir: Path) -> None:
    status = (sdir / "status").read_text().strip() if (sdir / "status").is_file() else "missing"
    rep.check("guest scenario ran", status == "exit 0", f"guest status '{status}'")


# ----------------------------------------------------------------- smoke


def smoke_expected() -> list[tuple[int, bool, bool, bytes]]:
    """The frames guest/smoke.sh sends, in order (id, extended, rtr, data)."""
    exp = [
        (0x123, False, False, bytes.fromhex("DEADBEEF")),
        (0x7FF, False, False, b""),
        (0x000, False, False, b"\x00"),
        (0x12345678, True, False, bytes(range(1, 9))),
        (0x00E, False, False, struct.pack("<f", 0.25)),
        (0x001, False, True, b""),
        (0x1FFFFFFF, True, False, bytes.fromhex("11223344556677")),
    ]
    exp += [(0x200 + i % 16, False, False, struct.pack(">I", i)) for i in range(100)]
    return exp


def check_smoke(sdir: Path) -> Report:
    rep = Report("smoke")
    scenario_status(rep, sdir)
    try:
        frames = parse_log(sdir / "capture.log")
    except CaptureError as e:
        rep.check("capture parses", False, str(e))
        return rep
    rep.check("capture parses", True, f"{len(frames)} frames in candump -L format")
    got = [(f.can_id, f.extended, f.rtr, f.data) for f in frames]
    exp = smoke_expected()
    first_diff = next((i for i, (g, e) in enumerate(zip(got, exp)) if g != e), None)
    if first_diff is None and len(got) == len(exp):
        rep.check("cansend -> candump, every frame, in order", True, f"{len(exp)} frames match")
    elif first_diff is None:
        rep.check(
            "cansend -> candump, every frame, in order",
            False,
            f"{len(got)} frames captured, {len(exp)} sent",
        )
    else:
        f = frames[first_diff]
        e = exp[first_diff]
        rep.check(
            "cansend -> candump, every frame, in order",
            False,
            f"frame {first_diff} (capture line {f.line_no}) is {f.text()}, expected id {e[0]:X} data {e[3].hex()}",
        )
    ifaces = sorted({f.iface for f in frames})
    rep.check("all frames on vcan0", ifaces == ["vcan0"], f"interfaces seen: {ifaces}")
    ts = [f.t_s for f in frames]
    rep.check(
        "timestamps non-decreasing",
        all(b >= a for a, b in zip(ts, ts[1:])),
        f"span {ts[-1] - ts[0]:.3f} s" if ts else "no frames",
    )
    if len(ts) > 1:
        rep.measured["frames"] = len(ts)
        rep.measured["span_s"] = round(ts[-1] - ts[0], 4)
    return rep


# ----------------------------------------------------------------- driver

CHECKS = {"smoke": check_smoke}


def self_test() -> int:
    """Checks of the checker: the parser on known lines and a known-bad capture."""
    import tempfile

    good = "(1.000000) vcan0 123#DEADBEEF\n(1.000100) vcan0 12345678#R\n(1.0002) vcan0 7FF#\n"
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "c.log"
        p.write_text(good)
        fr = parse_log(p)
        assert [f.text() for f in fr] == ["123#DEADBEEF", "12345678#R", "7FF#"], fr
        assert fr[1].extended and fr[1].rtr and not fr[0].extended
        for bad in ["(1.0) vcan0 123#DEADBEE\n", "(1.0) vcan0 1234#00\n", "garbage\n"]:
            p.write_text(bad)
            try:
                parse_log(p)
            except CaptureError:
                pass
            else:
                raise AssertionError(f"parser accepted {bad!r}")
    print("check_capture self-test: ok")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, help="the folder run.sh unpacked the guest's results into")
    ap.add_argument("--scenarios", default="smoke,main,replay")
    ap.add_argument("--summary", type=Path, help="write the verdicts as JSON here")
    ap.add_argument("--self-test", action="store_true")
    a = ap.parse_args()
    if a.self_test:
        return self_test()
    if a.results is None:
        ap.error("--results is required")
    summary = {"ok": True, "scenarios": {}}
    for name in [s for s in a.scenarios.split(",") if s]:
        fn = CHECKS.get(name)
        if fn is None:
            print(f"  [FAIL] unknown scenario '{name}'")
            summary["ok"] = False
            continue
        rep = fn(a.results / name)
        summary["scenarios"][name] = rep.as_json()
        summary["ok"] &= rep.ok
    if a.summary:
        a.summary.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"host checks: {'PASS' if summary['ok'] else 'FAIL'}")
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
