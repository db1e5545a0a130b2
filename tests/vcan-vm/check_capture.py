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
        self.warnings: list[dict] = []

    def warn(self, name: str, detail: str) -> None:
        """A finding that is reported but does not fail the run (a known gap owned
        elsewhere, stated so it is not lost)."""
        self.warnings.append({"warning": name, "detail": detail})
        print(f"  [WARN] {self.scenario}: {name}: {detail}")

    def check(self, name: str, ok: bool, detail: str) -> bool:
        self.checks.append({"check": name, "ok": bool(ok), "detail": detail})
        mark = "ok  " if ok else "FAIL"
        print(f"  [{mark}] {self.scenario}: {name}: {detail}")
        return ok

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c["ok"] for c in self.checks)

    def as_json(self) -> dict:
        return {"ok": self.ok, "checks": self.checks, "warnings": self.warnings, "measured": self.measured}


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
    exp += [(0x200 + i % 16, False, False, struct.pack(">I", i)) for i in range(20)]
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


# ----------------------------------------------------------------- probe

# The frames vcan-probe sends for its ordered-delivery check (probe/src/main.rs,
# order_frames): (id, extended, rtr, data).
PROBE_ORDER_FRAMES = [
    (0x100, False, False, b""),
    (0x7FF, False, False, bytes(range(1, 9))),
    (0x1ABCDEF0, True, False, b"\xaa"),
    (0x00000001, True, False, b""),
    (0x029, False, True, b""),
    (0x1FFFFFFE, True, True, b""),
] + [(0x300 + i % 8, False, False, struct.pack("<I", i)) for i in range(64)]
PROBE_LATENCY_SAMPLES = 200


def check_probe(sdir: Path) -> Report:
    rep = Report("probe")
    scenario_status(rep, sdir)
    try:
        own = json.loads((sdir / "probe.json").read_text())
    except (OSError, ValueError) as e:
        rep.check("vcan-probe result readable", False, f"{sdir / 'probe.json'}: {e}")
        own = None
    if own is not None:
        for c in own.get("checks", []):
            rep.check(f"vcan-probe: {c['check']}", c["ok"], c["detail"])
        rep.measured.update(own.get("measured", {}))
    try:
        frames = parse_log(sdir / "capture.log")
    except CaptureError as e:
        rep.check("capture parses", False, str(e))
        return rep
    # Independently of what the probe says: its frames are on the bus, in order.
    got = [(f.can_id, f.extended, f.rtr, f.data) for f in frames]
    n = len(PROBE_ORDER_FRAMES)
    rep.check("capture: the probe's ordered frames, exactly", got[:n] == PROBE_ORDER_FRAMES,
              f"first {n} captured frames " + ("match" if got[:n] == PROBE_ORDER_FRAMES else
              f"differ: {[f.text() for f in frames[:n]][:8]}..."))
    lat = [f for f in frames if f.can_id == 0x400 and not f.extended]
    seq = [struct.unpack("<I", f.data)[0] for f in lat if len(f.data) == 4]
    rep.check("capture: every latency frame once, in order", seq == list(range(PROBE_LATENCY_SAMPLES)),
              f"{len(seq)} of {PROBE_LATENCY_SAMPLES}")
    flood = [f for f in frames if f.can_id == 0x500 and not f.extended]
    rep.measured["flood_in_capture"] = len(flood)
    if own is not None and "flood_sent" in own.get("measured", {}):
        sent = int(own["measured"]["flood_sent"])
        # candump reads with a large socket buffer; the kernel may still drop for a
        # slow reader, so the capture may hold fewer, never more, than were sent.
        rep.check("capture: no flood frame invented", len(flood) <= sent,
                  f"{len(flood)} in the capture, {sent} accepted by the kernel")
        m = own["measured"]
        received = int(m.get("flood_received", 0))
        dropped = int(m.get("flood_rx_dropped", 0))
        overflows = int(m.get("flood_rx_overflow_events", 0))
        lost = sent - received
        # The reading socket's receive queue overflows in a flood nobody reads; SocketCanBus
        # must count every frame it lost (SO_RXQ_OVFL), never drop silently.
        rep.check("flood: frames that did not arrive are counted as dropped",
                  lost <= 0 or (dropped > 0 and overflows > 0),
                  f"{lost} of {sent} flood frames did not reach the reading socket; "
                  f"BusStats.rx_dropped = {dropped}, {overflows} RxOverflow events")
        rep.check("flood: sent = received + dropped", received + dropped == sent,
                  f"{sent} sent, {received} received, {dropped} dropped "
                  f"({received + dropped - sent:+d})")
    return rep


# ----------------------------------------------------------------- CANSimple, independently

# Command ids (ODrive "CAN Protocol" page); direction is implied by the command.
CMD_HEARTBEAT = 0x01
CMD_SET_AXIS_STATE = 0x07
CMD_ENCODER = 0x09
CMD_SET_CONTROLLER_MODE = 0x0B
CMD_SET_INPUT_TORQUE = 0x0E
CMD_CLEAR_ERRORS = 0x18
MASTER_CMDS = {0x02, 0x07, 0x0B, 0x0E, 0x0F, 0x16, 0x18}  # what a master sends
AXIS_STATE_NAMES = {0: "UNDEFINED", 1: "IDLE", 8: "CLOSED_LOOP_CONTROL"}
IDLE, CLOSED_LOOP = 1, 8
# ODrive 0.6.x axis error bit for an expired watchdog (0.5.x uses 0x800).
WATCHDOG_TIMER_EXPIRED = {"0.6": 0x100_0000, "0.5": 0x800}

# Test markers: the guest scenario puts one extended frame with an ASCII tag on
# the bus at each step it takes, so the capture carries its own timeline in the
# same clock as every other frame (busybox has no sub-second date).
MARKER_ID = 0x1FFFFFF0


def state_name(s: int) -> str:
    return AXIS_STATE_NAMES.get(s, f"state {s}")


def cansimple(f: Frame) -> tuple[int, int] | None:
    """(node, cmd) of a standard-id frame, else None."""
    if f.extended:
        return None
    return f.can_id >> 5, f.can_id & 0x1F


def f32(data: bytes, off: int) -> float:
    return struct.unpack_from("<f", data, off)[0]


@dataclasses.dataclass
class Bus:
    """The capture split by meaning, for one node."""

    torque: list[tuple[Frame, float]]  # Set_Input_Torque, N*m
    axis_cmd: list[tuple[Frame, int]]  # Set_Axis_State requested state
    heartbeat: list[tuple[Frame, int, int]]  # (frame, axis_error, axis_state)
    encoder: list[tuple[Frame, float, float]]  # (frame, pos turns, vel turns/s)
    markers: list[tuple[Frame, str]]
    telemetry: list[Frame]  # other 29-bit frames (vscreen's own)
    malformed: list[str]  # frames on the node's ids that break the layout


def split_bus(frames: list[Frame], node: int) -> Bus:
    b = Bus([], [], [], [], [], [], [])
    for f in frames:
        if f.extended:
            if f.can_id == MARKER_ID:
                b.markers.append((f, f.data.rstrip(b"\0").decode("ascii", "replace")))
            else:
                b.telemetry.append(f)
            continue
        n, cmd = cansimple(f)
        if n != node or f.rtr:
            continue
        need = {CMD_SET_INPUT_TORQUE: 4, CMD_SET_AXIS_STATE: 4, CMD_HEARTBEAT: 5, CMD_ENCODER: 8}.get(cmd)
        if need is not None and len(f.data) < need:
            b.malformed.append(f"line {f.line_no} t={f.t_s:.6f}: {f.text()} shorter than {need} bytes")
            continue
        if cmd == CMD_SET_INPUT_TORQUE:
            b.torque.append((f, f32(f.data, 0)))
        elif cmd == CMD_SET_AXIS_STATE:
            b.axis_cmd.append((f, struct.unpack_from("<I", f.data)[0]))
        elif cmd == CMD_HEARTBEAT:
            err, st = struct.unpack_from("<IB", f.data)
            b.heartbeat.append((f, err, st))
        elif cmd == CMD_ENCODER:
            b.encoder.append((f, f32(f.data, 0), f32(f.data, 4)))
    return b


def percentile(xs: list[float], p: float) -> float:
    if not xs:
        return float("nan")
    ys = sorted(xs)
    k = min(len(ys) - 1, max(0, int(math.ceil(p / 100 * len(ys))) - 1))
    return ys[k]


def state_runs(hb: list[tuple[Frame, int, int]]) -> list[tuple[int, float, float]]:
    """Heartbeat axis states collapsed into runs: (state, first t, last t)."""
    runs: list[list] = []
    for f, _err, st in hb:
        if runs and runs[-1][0] == st:
            runs[-1][2] = f.t_s
        else:
            runs.append([st, f.t_s, f.t_s])
    return [tuple(r) for r in runs]


# ----------------------------------------------------------------- main (issue 7)


def read_env(path: Path) -> dict[str, str]:
    """KEY=VALUE lines of vm/scenario.env (comments and blanks skipped)."""
    env = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        k, eq, v = line.partition("=")
        if not eq:
            raise CaptureError(f"{path}:{n}: expected KEY=VALUE, found {line!r}")
        env[k.strip()] = v.strip()
    return env


@dataclasses.dataclass
class Params:
    """What the capture is checked against: the VM's own config files, read here
    so that the checker and the programs cannot disagree about a limit."""

    node_id: int
    loop_hz: float  # daemon control rate (one Set_Input_Torque per tick)
    torque_limit_nm: float  # daemon's |torque| limit (profiles may only tighten it)
    meas_timeout_s: float  # daemon: no encoder estimate for this long -> fault, zero torque
    watchdog_s: float  # plant: no command for this long -> axis IDLE
    heartbeat_s: float  # plant heartbeat period
    encoder_s: float  # plant encoder estimate period
    protocol: str  # "0.6" or "0.5"
    hold_a_hz: float
    hold_b_hz: float
    max_gap_periods: float  # torque gap allowed while running, in loop periods
    tcg_slack_s: float  # scheduling slack granted on every time bound (TCG)


def load_params(vm: Path) -> Params:
    import tomllib

    env = read_env(vm / "scenario.env")
    daemon = tomllib.loads((vm / "vscreen.toml").read_text())
    plant = tomllib.loads((vm / "plant.toml").read_text())
    P = params_from(env, daemon, plant)
    prof = profile_torque_limit_nm(vm)
    if prof is not None:
        P.torque_limit_nm = min(P.torque_limit_nm, prof)
    return P


def params_from(env: dict, daemon: dict, plant: dict) -> Params:
    """Pick the checked values out of the configs (a missing key is an error naming it)."""

    def get(d: dict, path: str, what: str):
        cur = d
        for k in path.split("."):
            if not isinstance(cur, dict) or k not in cur:
                raise CaptureError(f"{what}: missing {path}")
            cur = cur[k]
        return cur

    can = plant.get("can", {})
    drive = plant.get("drive", {})
    if not drive.get("enable_watchdog", False):
        raise CaptureError("vm/plant.toml: drive.enable_watchdog must be true for the SIGKILL check")
    return Params(
        node_id=int(env["NODE_ID"]),
        loop_hz=float(get(daemon, DAEMON_KEYS["loop_hz"], "vm/vscreen.toml")),
        torque_limit_nm=float(get(daemon, DAEMON_KEYS["torque_limit_nm"], "vm/vscreen.toml")),
        meas_timeout_s=daemon_meas_timeout_s(daemon),
        watchdog_s=float(drive.get("watchdog_timeout_s", 0.1)),
        heartbeat_s=float(can.get("heartbeat_msg_rate_ms", 100)) / 1000,
        encoder_s=float(can.get("encoder_msg_rate_ms", 10)) / 1000,
        protocol=str(can.get("protocol", "0.6")),
        hold_a_hz=float(env["HOLD_A_HZ"]),
        hold_b_hz=float(env["HOLD_B_HZ"]),
        max_gap_periods=float(env.get("MAX_GAP_PERIODS", 5)),
        tcg_slack_s=float(env.get("TCG_SLACK_S", 0.1)),
    )


# Where the daemon's config keeps the checked values (src/config.rs).
DAEMON_KEYS = {"loop_hz": "loop.rate_hz", "torque_limit_nm": "limits.torque_nm"}
# src/control/params.rs FaultThresholds::default().encoder_silent_periods
DEFAULT_ENCODER_SILENT_PERIODS = 5


def daemon_meas_timeout_s(daemon: dict) -> float:
    """The daemon's encoder-silence timeout, s: faults.encoder_silent_periods loop periods."""
    periods = daemon.get("faults", {}).get("encoder_silent_periods", DEFAULT_ENCODER_SILENT_PERIODS)
    return float(periods) / float(daemon["loop"]["rate_hz"])


def profile_torque_limit_nm(vm: Path) -> float | None:
    """The largest of the VM profiles' own torque limits (each may only tighten the daemon's)."""
    import tomllib

    lims = []
    for p in sorted((vm / "profiles").glob("*.toml")):
        lim = tomllib.loads(p.read_text()).get("limits", {}).get("torque_nm")
        if lim is not None:
            lims.append(float(lim))
    return max(lims) if lims else None


def check_main(sdir: Path, vm: Path) -> Report:
    rep = Report("main")
    scenario_status(rep, sdir)
    try:
        P = load_params(vm)
        frames = parse_log(sdir / "capture.log")
    except (CaptureError, KeyError, ValueError) as e:
        rep.check("capture and configs readable", False, str(e))
        return rep
    rep.check("capture parses", True, f"{len(frames)} frames in candump -L format")
    cpu = sdir / "cpu.txt"
    if cpu.is_file():
        # /proc in the guest just before the kill: CPU-s per second of the run, per program.
        vals = dict(line.split(None, 1) for line in cpu.read_text().splitlines() if line.strip())
        try:
            el = float(vals["elapsed_s"])
            rep.measured["guest_cpu_fraction"] = {k[:-10]: round(int(v) / 100 / el, 3)
                                                  for k, v in vals.items() if k.endswith("_cpu_ticks")}
        except (KeyError, ValueError, ZeroDivisionError):
            pass
    return check_main_frames(rep, frames, P, find_dbc())


def check_main_frames(rep: Report, frames: list[Frame], P: Params, dbc: Path | None) -> Report:
    rep.measured["params"] = dataclasses.asdict(P)
    rep.check("all frames on vcan0", {f.iface for f in frames} == {"vcan0"}, "")
    b = split_bus(frames, P.node_id)
    nonfinite = [f for f, p, v in b.encoder if not (math.isfinite(p) and math.isfinite(v))]
    rep.check("encoder estimates finite", not nonfinite,
              f"{len(nonfinite)} non-finite, first at line {nonfinite[0].line_no} ({nonfinite[0].text()})"
              if nonfinite else f"{len(b.encoder)} estimates")
    rep.check("CANSimple payloads well-formed", not b.malformed, "; ".join(b.malformed[:3]) or
              f"{len(b.torque)} torque, {len(b.heartbeat)} heartbeat, {len(b.encoder)} encoder frames")

    # The timeline, from the markers the scenario put on the bus.
    tags = [t for _f, t in b.markers]
    want = ["PLANT", "DAEMON", "START1", "PROF_B", "FLTRST", "START2", "KILL", "END"]
    if not rep.check("scenario markers in order", tags == want, f"found {tags}"):
        return rep
    T = {t: f.t_s for f, t in b.markers}
    t0 = T["PLANT"]
    rel = lambda t: t - t0  # noqa: E731  (times in messages: s since the plant started)

    starved = report_starvation(rep, b, frames)
    check_torque_values(rep, b, P)
    t_fault = check_fault(rep, b, P, T, rel)
    if t_fault is None:
        return rep
    # Running spans: from the first torque after each start to the fault / the kill.
    check_torque_rate(rep, b, P, T["START1"], t_fault, "run 1 (start -> fault)", rel, starved)
    check_torque_rate(rep, b, P, T["START2"], T["KILL"], "run 2 (restart -> kill)", rel, starved)
    check_speed_hold(rep, b, P, T, t_fault, rel)
    check_states(rep, b, P, T, rel)
    check_watchdog(rep, b, P, T, rel)
    check_telemetry(rep, b, dbc, frames, P)
    check_encoder_rate(rep, b, P, T, t_fault, rel)
    return rep


# Overrun fraction (the daemon's own VS_Loop_Counters, in the capture) above which
# the guest counts as starved of CPU. Under TCG on a busy host, 5-15 % was seen on
# runs whose every functional check passed; on a quiet host, under 1 %.
STARVED_OVERRUN_FRACTION = 0.02


def strict_timing() -> bool:
    """VCAN_VM_STRICT_TIMING=1 (a dedicated CI runner): the rate and gap bounds are
    judged even when the guest was starved."""
    import os

    return os.environ.get("VCAN_VM_STRICT_TIMING", "0") == "1"


def report_starvation(rep: Report, b: Bus, frames: list[Frame]) -> bool:
    """How starved the guest was, for attributing a timing failure: the daemon's own
    tick and overrun counters (VS_Loop_Counters, from the capture) and the longest
    stretch in which nothing at all appeared on the bus (every node stalled at
    once: the emulator or the host, not one program)."""
    counters = [f for f in b.telemetry if f.can_id == 0x1A5C0005 and len(f.data) == 8]
    if len(counters) >= 2:
        t0, o0 = struct.unpack("<II", counters[0].data)
        t1, o1 = struct.unpack("<II", counters[-1].data)
        ticks, over = (t1 - t0) & 0xFFFFFFFF, o1 - o0
        rep.measured["daemon_ticks_overruns"] = [ticks, over]
    else:
        ticks, over = 0, 0
    ts = [f.t_s for f in frames]
    if len(ts) > 1:
        gap, i = max((q - p, k) for k, (p, q) in enumerate(zip(ts, ts[1:])))
        rep.measured["longest_bus_silence_ms"] = round(1000 * gap, 1)
    starved = ticks > 0 and over > STARVED_OVERRUN_FRACTION * ticks
    rep.measured["guest_starved"] = starved
    if starved:
        rep.warn("guest starved of CPU", f"the daemon overran {over} of {ticks} ticks (VS_Loop_Counters in the "
                 f"capture, > {100 * STARVED_OVERRUN_FRACTION:g} %): TCG on a busy host. The strict rate and gap "
                 "bounds are " + ("still judged (VCAN_VM_STRICT_TIMING=1)" if strict_timing() else
                 "reported as warnings; the hard bounds (half the rate, no gap as long as the drive watchdog) still hold"))
    return starved




def check_torque_values(rep: Report, b: Bus, P: Params) -> None:
    bad = [(f, v) for f, v in b.torque if not math.isfinite(v) or abs(v) > P.torque_limit_nm + 1e-6]
    peak = max((abs(v) for _f, v in b.torque if math.isfinite(v)), default=float("nan"))
    rep.measured["torque_peak_abs_nm"] = peak
    rep.check(
        "every torque finite and within the limit",
        bool(b.torque) and not bad,
        (f"{len(bad)} of {len(b.torque)} out of +-{P.torque_limit_nm} N*m, first at line "
         f"{bad[0][0].line_no}: {bad[0][1]} N*m") if bad else
        f"{len(b.torque)} commands, peak |torque| {peak:.4f} N*m <= {P.torque_limit_nm} N*m",
    )


def check_fault(rep: Report, b: Bus, P: Params, T: dict, rel) -> float | None:
    """The plant went silent between PROF_B and FLTRST; from the last encoder
    estimate before the silence, the daemon must command zero within its timeout."""
    enc_t = [f.t_s for f, _p, _v in b.encoder if T["PROF_B"] < f.t_s < T["FLTRST"]]
    gaps = [(b2 - a, a, b2) for a, b2 in zip(enc_t, enc_t[1:])]
    if not gaps:
        rep.check("plant silence visible in the capture", False, "no encoder frames between PROF_B and FLTRST")
        return None
    gap, t_last, t_back = max(gaps)
    if not rep.check(
        "plant silence visible in the capture",
        gap > 0.5,
        f"longest encoder gap {gap * 1000:.0f} ms, from t={rel(t_last):.3f} s to t={rel(t_back):.3f} s",
    ):
        return None
    rep.measured["silence_s"] = [round(rel(t_last), 4), round(rel(t_back), 4)]
    bound = P.meas_timeout_s + 2 / P.loop_hz + P.tcg_slack_s
    after = [(f, v) for f, v in b.torque if t_last < f.t_s < T["START2"]]
    first_zero = next((f for f, v in after if v == 0.0), None)
    idle_cmd = next((f for f, st in b.axis_cmd if t_last < f.t_s < T["START2"] and st == IDLE), None)
    safe = [x for x in (first_zero, idle_cmd) if x is not None]
    if not safe:
        rep.check("zero torque after the encoder stops", False,
                  f"no zero torque and no IDLE request after t={rel(t_last):.3f} s")
        return t_last
    t_safe = min(f.t_s for f in safe)
    rep.measured["fault_reaction_s"] = round(t_safe - t_last, 4)
    rep.check(
        "zero torque after the encoder stops, within the bound",
        t_safe - t_last <= bound,
        f"first safe command {1000 * (t_safe - t_last):.1f} ms after the last estimate "
        f"(bound {1000 * bound:.1f} ms = timeout {1000 * P.meas_timeout_s:.1f} + 2 periods + slack "
        f"{1000 * P.tcg_slack_s:.0f})",
    )
    late = [(f, v) for f, v in after if f.t_s > t_safe and v != 0.0]
    rep.check(
        "torque stays zero until the operator restarts",
        not late,
        f"nonzero {late[0][1]} N*m at line {late[0][0].line_no}, t={rel(late[0][0].t_s):.3f} s" if late
        else f"{sum(1 for f, _v in after if f.t_s > t_safe)} commands after the fault, all 0.0 N*m",
    )
    return t_last


def check_torque_rate(rep: Report, b: Bus, P: Params, t_from: float, t_to: float, what: str, rel,
                      starved: bool = False) -> None:
    ts = [f.t_s for f, _v in b.torque if t_from < f.t_s <= t_to]
    if len(ts) < 10:
        rep.check(f"torque stream {what}", False, f"only {len(ts)} commands between t={rel(t_from):.3f} and {rel(t_to):.3f} s")
        return
    dts = [q - p for p, q in zip(ts, ts[1:])]
    period = 1 / P.loop_hz
    rate = (len(ts) - 1) / (ts[-1] - ts[0])
    worst = max(dts)
    i = dts.index(worst)
    rep.measured[f"torque_{what}"] = {
        "commands": len(ts), "rate_hz": round(rate, 2),
        "dt_p50_ms": round(1000 * percentile(dts, 50), 3), "dt_p99_ms": round(1000 * percentile(dts, 99), 3),
        "dt_max_ms": round(1000 * worst, 3),
        "gaps_over_2_periods": sum(1 for d in dts if d > 2 * period),
    }
    rate_detail = f"{rate:.1f} Hz over {ts[-1] - ts[0]:.2f} s (configured {P.loop_hz:g} Hz, +-10%)"
    gap_detail = (f"longest gap {1000 * worst:.1f} ms ({worst / period:.1f} periods) ending t={rel(ts[i + 1]):.3f} s; "
                  f"p99 {1000 * percentile(dts, 99):.2f} ms")
    strict = [(f"torque rate {what}", abs(rate - P.loop_hz) <= 0.1 * P.loop_hz, rate_detail),
              (f"no torque gap over {P.max_gap_periods:g} periods {what}", worst <= P.max_gap_periods * period, gap_detail)]
    # A few isolated long gaps with the rate on target are the host preempting the
    # TCG guest (seen at 07:49 on 2026-12-15: one 56 ms gap in 960 periods while a
    # release build ran beside it); a daemon that is late by itself shows many. Those
    # are reported, not judged, unless VCAN_VM_STRICT_TIMING=1; the hard bounds below
    # (half the rate, no gap as long as the drive's watchdog) are always judged.
    long_gaps = sum(1 for d in dts if d > 2 * period)
    isolated = long_gaps <= 3 and abs(rate - P.loop_hz) <= 0.1 * P.loop_hz
    for name, ok, detail in strict:
        if ok or not (starved or isolated) or strict_timing():
            rep.check(name, ok, detail)
        else:
            why = "guest starved" if starved else f"{long_gaps} isolated gap(s) over 2 periods: host preemption"
            rep.warn(f"{name} (not judged: {why})", detail)
    # Hard bounds, judged always: a gap as long as the drive's watchdog would idle the
    # axis, and half the rate is no longer the configured controller.
    rep.check(f"torque rate at least half the configured {what}", rate >= 0.5 * P.loop_hz, rate_detail)
    rep.check(f"no torque gap as long as the drive watchdog {what}", worst < P.watchdog_s,
              f"{gap_detail} (watchdog {1000 * P.watchdog_s:.0f} ms)")


def check_speed_hold(rep: Report, b: Bus, P: Params, T: dict, t_fault: float, rel) -> None:
    """The crank speed, from the plant's own encoder estimates, near each target
    over the last second before the next step (ramps and transients are over)."""
    for name, target_hz, t_end in (("A", P.hold_a_hz, T["PROF_B"]), ("B", P.hold_b_hz, t_fault)):
        vs = [v for f, _p, v in b.encoder if t_end - 1.0 < f.t_s <= t_end]
        if not vs:
            rep.check(f"speed hold {name}", False, f"no encoder estimates in the second before t={rel(t_end):.3f} s")
            continue
        mean = sum(vs) / len(vs)
        rep.measured[f"speed_hold_{name}"] = {"target_hz": target_hz, "mean_turn_s": round(mean, 4),
                                             "min": round(min(vs), 4), "max": round(max(vs), 4)}
        rep.check(f"speed hold {name}", abs(abs(mean) - target_hz) <= 0.1 * target_hz,
                  f"mean {mean:.3f} turn/s over the second before t={rel(t_end):.3f} s (target {target_hz} Hz, +-10%)")


def check_states(rep: Report, b: Bus, P: Params, T: dict, rel) -> None:
    runs = state_runs(b.heartbeat)
    seq = [s for s, _a, _b in runs]
    rep.measured["axis_states"] = [[state_name(s), round(rel(a), 3), round(rel(z), 3)] for s, a, z in runs]
    # IDLE at power-up, closed loop after start, (the fault: IDLE), closed loop
    # after the restart, IDLE after the watchdog.
    want = [IDLE, CLOSED_LOOP, IDLE, CLOSED_LOOP, IDLE]
    rep.check("heartbeat axis states in order", seq == want,
              " -> ".join(f"{state_name(s)}@{rel(a):.2f}s" for s, a, _z in runs) +
              f" (expected {' -> '.join(state_name(s) for s in want)})")
    first_cl = next((a for s, a, _z in runs if s == CLOSED_LOOP), None)
    if first_cl is not None:
        rep.check("closed loop only after the operator's start", first_cl > T["START1"],
                  f"CLOSED_LOOP_CONTROL first at t={rel(first_cl):.3f} s, start at t={rel(T['START1']):.3f} s")


def check_watchdog(rep: Report, b: Bus, P: Params, T: dict, rel) -> None:
    """After SIGKILL, no more commands; the plant's watchdog idles the axis."""
    master = [f for f in (x[0] for x in b.torque)] + [f for f, _s in b.axis_cmd]
    t_last_cmd = max((f.t_s for f in master if f.t_s <= T["END"]), default=None)
    # The scenario sends the KILL marker after the daemon was killed and reaped.
    late = [f for f in master if f.t_s > T["KILL"]]
    rep.check("no commands after SIGKILL", not late,
              f"{len(late)} commands after the kill, first at line {late[0].line_no}" if late else
              f"last command at t={rel(t_last_cmd):.3f} s, kill marker at t={rel(T['KILL']):.3f} s")
    if t_last_cmd is None:
        return
    idle = next(((f, e) for f, e, s in b.heartbeat if f.t_s > t_last_cmd and s == IDLE), None)
    bound = P.watchdog_s + P.heartbeat_s + P.tcg_slack_s
    if idle is None:
        rep.check("watchdog idles the axis after the kill", False, "no IDLE heartbeat after the last command")
        return
    f, err = idle
    rep.measured["watchdog_idle_after_s"] = round(f.t_s - t_last_cmd, 4)
    rep.check("watchdog idles the axis after the kill",
              f.t_s - t_last_cmd <= bound,
              f"IDLE heartbeat {1000 * (f.t_s - t_last_cmd):.0f} ms after the last command (bound "
              f"{1000 * bound:.0f} ms = watchdog {1000 * P.watchdog_s:.0f} + heartbeat {1000 * P.heartbeat_s:.0f} + slack)")
    bit = WATCHDOG_TIMER_EXPIRED[P.protocol]
    rep.check("heartbeat reports WATCHDOG_TIMER_EXPIRED", bool(err & bit),
              f"axis_error 0x{err:08X} at line {f.line_no} (bit 0x{bit:X})")


def check_encoder_rate(rep: Report, b: Bus, P: Params, T: dict, t_fault: float, rel) -> None:
    ts = [f.t_s for f, _p, _v in b.encoder if T["START1"] < f.t_s < t_fault]
    if len(ts) < 2:
        rep.check("encoder estimates at the configured rate", False, "too few estimates")
        return
    rate = (len(ts) - 1) / (ts[-1] - ts[0])
    rep.measured["encoder_rate_hz"] = round(rate, 2)
    want = 1 / P.encoder_s
    rep.check("encoder estimates at the configured rate", abs(rate - want) <= 0.1 * want,
              f"{rate:.1f} Hz (configured {want:g} Hz, +-10%)")


def is_sentinel(sig, raw: int) -> bool:
    """The 'invalid' value of a telemetry signal (crates/can telemetry.rs): the most
    negative raw value of a signed signal, the largest of an unsigned one."""
    if sig.is_signed:
        return raw == -(1 << (sig.length - 1))
    return raw == (1 << sig.length) - 1


def check_telemetry(rep: Report, b: Bus, dbc: Path | None, frames: list[Frame] | None = None,
                    P: Params | None = None) -> None:
    """vscreen's 29-bit frames decode per the project's DBC (cantools), values in
    their DBC ranges or the documented invalid sentinel; the DBC's CANSimple
    messages agree with the published layout; VS_Torque reports what went on the wire."""
    if dbc is None:
        rep.check("telemetry decodes per the DBC", False, "no dbc/vscreen.dbc in the repository")
        return
    import cantools

    db = cantools.database.load_file(str(dbc), strict=True)
    by_id = {m.frame_id: m for m in db.messages if m.is_extended_frame}
    counts: dict[str, int] = {}
    sentinels: dict[str, int] = {}
    errors = []
    vs_torque = []
    for f in b.telemetry:
        m = by_id.get(f.can_id)
        if m is None:
            errors.append(f"line {f.line_no}: 29-bit id 0x{f.can_id:08X} not in {dbc.name}")
            continue
        if len(f.data) != m.length:
            errors.append(f"line {f.line_no}: {m.name} has {len(f.data)} bytes, DBC says {m.length}")
            continue
        try:
            raw = m.decode(f.data, decode_choices=False, scaling=False)
            vals = m.decode(f.data, decode_choices=False, scaling=True)
        except Exception as e:  # cantools raises several types for a bad payload
            errors.append(f"line {f.line_no}: {m.name} does not decode: {e}")
            continue
        for sig in m.signals:
            v = vals[sig.name]
            if is_sentinel(sig, int(raw[sig.name])):
                key = f"{m.name}.{sig.name}"
                sentinels[key] = sentinels.get(key, 0) + 1
            elif sig.minimum is not None and sig.maximum is not None and not (
                    sig.minimum - 1e-9 <= v <= sig.maximum + 1e-9):
                errors.append(f"line {f.line_no}: {m.name}.{sig.name} = {v} outside [{sig.minimum}, {sig.maximum}]")
        counts[m.name] = counts.get(m.name, 0) + 1
        if m.name == "VS_Torque":
            vs_torque.append((f, vals))
    rep.measured["telemetry_counts"] = counts
    rep.measured["telemetry_invalid_sentinels"] = sentinels
    rep.check("telemetry frames present", bool(b.telemetry), f"{len(b.telemetry)} frames: {counts}")
    rep.check("telemetry decodes per the DBC, values in range", not errors, "; ".join(errors[:3]) if errors else
              f"all {len(b.telemetry)} decode with {dbc.name} (invalid sentinels: {sentinels or 'none'})")

    # The DBC's CANSimple messages (node 0 ids) against the published layout.
    if frames is not None and P is not None and P.node_id == 0:
        std = {m.frame_id: m for m in db.messages if not m.is_extended_frame}
        disagree = []
        for f, v in b.torque:
            d = std[CMD_SET_INPUT_TORQUE].decode(f.data)["Input_Torque"]
            if not (d == v or (math.isnan(d) and math.isnan(v))):
                disagree.append(f"line {f.line_no}: DBC Input_Torque {d}, layout {v}")
        for f, err, st in b.heartbeat:
            d = std[CMD_HEARTBEAT].decode(f.data, decode_choices=False)
            if d["Axis_Error"] != err or d["Axis_State"] != st:
                disagree.append(f"line {f.line_no}: DBC heartbeat {d}, layout {err:#x}/{st}")
        for f, p, vel in b.encoder:
            d = std[CMD_ENCODER].decode(f.data)
            if not (d["Pos_Estimate"] == p and d["Vel_Estimate"] == vel):
                disagree.append(f"line {f.line_no}: DBC encoder {d}, layout {p}/{vel}")
        rep.check("DBC's CANSimple messages agree with the published layout", not disagree,
                  "; ".join(disagree[:3]) if disagree else
                  f"{len(b.torque)} torque, {len(b.heartbeat)} heartbeat, {len(b.encoder)} encoder frames decoded both ways")

    # VS_Torque's command is what the daemon put on the wire (same tick: within 2 periods).
    if P is not None and vs_torque and b.torque:
        import bisect

        tt = [f.t_s for f, _v in b.torque]
        unmatched = []
        for f, vals in vs_torque:
            cmd = vals["Torque_Command"]
            if not math.isfinite(cmd):
                continue
            i = bisect.bisect_left(tt, f.t_s - 2 / P.loop_hz)
            near = [v for (g, v) in b.torque[i:i + 8] if abs(g.t_s - f.t_s) <= 2 / P.loop_hz]
            if not any(abs(v - cmd) <= 2e-6 + 1e-6 * abs(v) for v in near):
                unmatched.append(f"line {f.line_no}: VS_Torque {cmd:.6f} N*m, wire {near[:3]}")
        rep.check("VS_Torque telemetry matches the commanded torque on the wire",
                  len(unmatched) <= 0.02 * len(vs_torque),
                  f"{len(vs_torque) - len(unmatched)} of {len(vs_torque)} match a Set_Input_Torque within 2 periods"
                  + (f"; e.g. {unmatched[0]}" if unmatched else ""))


def find_dbc() -> Path | None:
    p = Path(__file__).resolve().parents[2] / "dbc" / "vscreen.dbc"
    return p if p.is_file() else None


# ----------------------------------------------------------------- plant only


def check_plantonly(sdir: Path, vm: Path) -> Report:
    """The plant against a scripted master made of cansend (guest/plantonly.sh)."""
    rep = Report("plantonly")
    scenario_status(rep, sdir)
    try:
        P = load_plant_params(vm)
        frames = parse_log(sdir / "capture.log")
    except (CaptureError, KeyError, ValueError) as e:
        rep.check("capture and configs readable", False, str(e))
        return rep
    b = split_bus(frames, P["node_id"])
    nonfinite = [f for f, p, v in b.encoder if not (math.isfinite(p) and math.isfinite(v))]
    rep.check("encoder estimates finite", not nonfinite,
              f"{len(nonfinite)} non-finite, first at line {nonfinite[0].line_no} ({nonfinite[0].text()})"
              if nonfinite else f"{len(b.encoder)} estimates")
    tags = [t for _f, t in b.markers]
    if not rep.check("scenario markers in order", tags == ["PLANT", "ARM", "STOP", "END"], f"found {tags}"):
        return rep
    T = {t: f.t_s for f, t in b.markers}
    runs = state_runs(b.heartbeat)
    seq = [s for s, _a, _z in runs]
    rep.measured["axis_states"] = [[state_name(s), round(a - T["PLANT"], 3)] for s, a, _z in runs]
    rep.check("axis states IDLE -> CLOSED_LOOP_CONTROL -> IDLE", seq == [IDLE, CLOSED_LOOP, IDLE],
              " -> ".join(f"{state_name(s)}@{a - T['PLANT']:.2f}s" for s, a, _z in runs))
    hb = [f.t_s for f, _e, _s in b.heartbeat]
    enc = [f.t_s for f, _p, _v in b.encoder]
    for name, ts, period in (("heartbeat", hb, P["heartbeat_s"]), ("encoder estimates", enc, P["encoder_s"])):
        if len(ts) < 3:
            rep.check(f"{name} at the configured rate", False, f"{len(ts)} frames")
            continue
        rate = (len(ts) - 1) / (ts[-1] - ts[0])
        dts = [q - p for p, q in zip(ts, ts[1:])]
        rep.measured[f"{name}_rate_hz"] = round(rate, 2)
        rep.measured[f"{name}_dt_max_ms"] = round(1000 * max(dts), 1)
        rep.check(f"{name} at the configured rate", abs(rate * period - 1) <= 0.1,
                  f"{rate:.1f} Hz (configured {1 / period:g} Hz, +-10%), longest gap {1000 * max(dts):.0f} ms")
    cmds = [f.t_s for f, _v in b.torque]
    if cmds:
        t_last = cmds[-1]
        p_arm = [p for f, p, _v in b.encoder if f.t_s <= T["ARM"]]
        p_run = [p for f, p, _v in b.encoder if T["ARM"] < f.t_s <= t_last]
        if p_arm and p_run:
            # 0.05 N*m for 1 s turns the crank over several times; gravity alone only
            # swings it back and forth (less than a turn).
            rep.check("crank turns over under the commanded torque", p_run[-1] - p_arm[-1] > 1.0,
                      f"position {p_arm[-1]:.3f} turn at arming, {p_run[-1]:.3f} turn at the last command")
        else:
            rep.check("crank turns over under the commanded torque", False, "no encoder estimates around the commands")
        idle = next(((f, e) for f, e, st in b.heartbeat if f.t_s > t_last and st == IDLE), None)
        bound = P["watchdog_s"] + P["heartbeat_s"] + 0.1
        rep.check("watchdog idles the axis when the master falls silent",
                  idle is not None and idle[0].t_s - t_last <= bound and bool(idle[1] & WATCHDOG_TIMER_EXPIRED[P["protocol"]]),
                  "no IDLE heartbeat after the last command" if idle is None else
                  f"IDLE {1000 * (idle[0].t_s - t_last):.0f} ms after the last command (bound {1000 * bound:.0f} ms), "
                  f"axis_error 0x{idle[1]:08X}")
    return rep


def load_plant_params(vm: Path) -> dict:
    import tomllib

    plant = tomllib.loads((vm / "plant.toml").read_text())
    can, drive = plant.get("can", {}), plant.get("drive", {})
    return {
        "node_id": int(can.get("node_id", 0)),
        "heartbeat_s": float(can.get("heartbeat_msg_rate_ms", 100)) / 1000,
        "encoder_s": float(can.get("encoder_msg_rate_ms", 10)) / 1000,
        "watchdog_s": float(drive.get("watchdog_timeout_s", 0.1)),
        "protocol": str(can.get("protocol", "0.6")),
    }


def check_plantcost(sdir: Path, vm: Path) -> Report:
    """Diagnostic: the plant alone for 3 s; what it costs the guest's CPU."""
    rep = Report("plantcost")
    scenario_status(rep, sdir)
    log = (sdir / "scenario.log").read_text() if (sdir / "scenario.log").is_file() else ""
    cpu = {k: float(m) * 60 + float(s_) for k, m, s_ in re.findall(r"^(real|user|sys)\s+(\d+)m\s*([\d.]+)s", log, re.M)}
    try:
        summ = json.loads((sdir / "plant-summary.json").read_text())
    except (OSError, ValueError) as e:
        rep.check("plant summary readable", False, str(e))
        return rep
    sim_s = float(summ["seconds"])
    rt = summ["realtime"]
    if "user" in cpu and sim_s > 0:
        rep.measured["cpu_s_per_sim_s"] = round((cpu["user"] + cpu.get("sys", 0)) / sim_s, 3)
    rep.measured["realtime"] = rt
    rep.check("plant keeps real time in the guest", rt["periods"] > 0 and rt["overruns"] <= 0.1 * rt["periods"],
              f"{rt['overruns']} of {rt['periods']} wake-ups more than a period late, worst {rt['max_late_us'] / 1000:.1f} ms; "
              f"CPU {rep.measured.get('cpu_s_per_sim_s', 'n/a')} s per simulated s")
    return rep


# ----------------------------------------------------------------- replay


def master_frames(frames: list[Frame], node: int) -> list[Frame]:
    return [f for f in frames if not f.extended and not f.rtr and f.can_id >> 5 == node
            and (f.can_id & 0x1F) in MASTER_CMDS]


def check_replay(sdir: Path, vm: Path) -> Report:
    rep = Report("replay")
    scenario_status(rep, sdir)
    try:
        P = load_params(vm)
        fed = parse_log(sdir / "replayed.log")
        got = parse_log(sdir / "capture.log")
        orig = parse_log(sdir.parent / "main" / "capture.log")
    except (CaptureError, KeyError, ValueError) as e:
        rep.check("captures readable", False, str(e))
        return rep
    rep.check("captures parse", True, f"{len(fed)} frames fed to canplayer, {len(got)} captured")
    sent = master_frames(got, P.node_id)
    # 1. candump -L -> canplayer -> vcan0 -> candump -L: same frames, same order.
    a = [(f.can_id, f.data) for f in fed]
    z = [(f.can_id, f.data) for f in sent]
    diff = next((i for i, (p, q) in enumerate(zip(a, z)) if p != q), None)
    rep.check(
        "canplayer replays every frame of the log, in order",
        diff is None and len(a) == len(z) and len(a) > 0,
        f"{len(a)} fed, {len(z)} on the bus" + ("" if diff is None else
            f"; first difference at frame {diff}: fed {fed[diff].text()} (line {fed[diff].line_no}), "
            f"bus {sent[diff].text()} (line {sent[diff].line_no})"),
    )
    if diff is None and len(a) == len(z) and a:
        dev = [abs((g.t_s - sent[0].t_s) - (f.t_s - fed[0].t_s)) for f, g in zip(fed, sent)]
        rep.measured["replay_timing_dev_ms"] = {"p50": round(1000 * percentile(dev, 50), 2),
                                                "p99": round(1000 * percentile(dev, 99), 2),
                                                "max": round(1000 * max(dev), 2)}
        # canplayer sleeps between frames by the recorded gaps. How closely it keeps
        # the schedule is the guest's CPU, not the log format (seen: 155 ms late at
        # host load 21); a format fault (times misread, frames sent at once) is off by
        # a large part of the stream. Bound: a tenth of the stream plus the slack.
        span = fed[-1].t_s - fed[0].t_s
        bound = 0.1 * span + P.watchdog_s / 2 + P.tcg_slack_s
        rep.check("replayed timing follows the recording", max(dev) <= bound,
                  f"offset from the recorded schedule p99 {1000 * percentile(dev, 99):.1f} ms, "
                  f"max {1000 * max(dev):.1f} ms (bound {1000 * bound:.0f} ms)")
    # 2. the plant, fed the recorded stream, does what it did under the daemon.
    check_replay_plant(rep, P, read_env(vm / "scenario.env"), fed, sent, got, orig)
    # What the guest gave the plant: its service ticks and simulated time (its own
    # summary) and its CPU time, reported so a starved run can be told from a defect.
    try:
        summ = json.loads((sdir / "plant-summary.json").read_text())
        rep.measured["plant_served"] = {"seconds": summ["seconds"], "ticks": summ["plant"]["ticks"],
                                        "sim_time_s": summ["plant"]["sim_time_s"]} | \
            {k: summ["realtime"][k] for k in ("periods", "overruns", "max_late_us")}
    except (OSError, ValueError, TypeError, KeyError) as e:
        rep.warn("plant summary", f"unreadable: {e}")
    cpu = sdir / "cpu.txt"
    if cpu.is_file():
        kv = dict(line.split(None, 1) for line in cpu.read_text().splitlines() if " " in line)
        try:
            rep.measured["plant_cpu_s"] = float(kv["plant_cpu_ticks"]) / 100
            rep.measured["elapsed_s"] = round(float(kv["elapsed_s"]), 2)
        except (KeyError, ValueError):
            pass
    return rep


def encoder_at(b: Bus, t_s: float) -> float | None:
    """The last encoder position estimate at or before t_s, turns."""
    ps = [p for f, p, _v in b.encoder if f.t_s <= t_s]
    return ps[-1] if ps else None


def check_replay_plant(rep: Report, P: Params, env: dict, fed: list[Frame], sent: list[Frame],
                       got: list[Frame], orig: list[Frame]) -> None:
    """What the replayed plant did, against what the recording's plant did under the
    same commands (issue 16: nothing here depends on how much CPU the guest got)."""
    end_tq = float(env["REPLAY_END_TORQUE_NM"])
    ratio = float(env["REPLAY_ADVANCE_RATIO"])
    run_s = float(env["REPLAY_RUN_S"])
    b = split_bus(got, P.node_id)
    ob = split_bus(orig, P.node_id)
    # The window (guest/replay.sh): it must end on a small torque, before profile B.
    fed_tq = [(f, f32(f.data, 0)) for f in fed if (f.can_id & 0x1F) == CMD_SET_INPUT_TORQUE and len(f.data) >= 4]
    t_prof = next((f.t_s for f, t in ob.markers if t == "PROF_B"), None)
    if not fed_tq or t_prof is None:
        rep.check("replay window ends on a small torque, before profile B", False,
                  "no torques fed" if not fed_tq else "main capture has no PROF_B marker")
        return
    last_f, last_tq = fed_tq[-1]
    rep.measured["replay_last_torque_nm"] = round(last_tq, 5)
    rep.check("replay window ends on a small torque, before profile B",
              abs(last_tq) <= end_tq and fed[-1].t_s < t_prof,
              f"last torque {last_tq * 1000:.2f} mN*m (bound {end_tq * 1000:g}), "
              f"{t_prof - fed[-1].t_s:.2f} s before PROF_B")
    # The known state: both plants at rest until their first CLOSED_LOOP request.
    def cl_request(frames: list[Frame]) -> Frame | None:
        return next((f for f in frames if (f.can_id & 0x1F) == CMD_SET_AXIS_STATE and len(f.data) >= 4
                     and struct.unpack_from("<I", f.data)[0] == CLOSED_LOOP), None)
    cl_rec, cl_rep = cl_request(fed), cl_request(sent)
    if cl_rec is None or cl_rep is None:
        rep.check("the stream requests CLOSED_LOOP_CONTROL", False, "no Set_Axis_State CLOSED_LOOP fed/on the bus")
        return
    for what, bus, t_cl in (("recorded", ob, cl_rec.t_s), ("replayed", b, cl_rep.t_s)):
        ps = [p for f, p, _v in bus.encoder if f.t_s <= t_cl]
        spread = max(ps) - min(ps) if ps else float("nan")
        rep.check(f"{what} plant at rest until the stream starts it", len(ps) > 10 and spread < 1e-3,
                  f"{len(ps)} estimates before the CLOSED_LOOP request, position spread {spread:.6f} turn")
    # Axis states and errors.
    runs = state_runs(b.heartbeat)
    seq = [st for st, _a, _z in runs]
    rep.measured["axis_states"] = [state_name(st) for st in seq]
    rep.check("plant axis states: IDLE -> CLOSED_LOOP_CONTROL -> IDLE",
              seq == [IDLE, CLOSED_LOOP, IDLE], " -> ".join(state_name(st) for st in seq))
    t_end = sent[-1].t_s
    idle = next(((f, e) for f, e, st in b.heartbeat if f.t_s > t_end and st == IDLE), None)
    bound = P.watchdog_s + P.heartbeat_s + P.tcg_slack_s
    bit = WATCHDOG_TIMER_EXPIRED[P.protocol]
    if idle is None:
        rep.check("watchdog idles the axis when the stream ends", False, "no IDLE heartbeat after the stream")
    else:
        f, err = idle
        rep.measured["watchdog_idle_after_s"] = round(f.t_s - t_end, 4)
        rep.check("watchdog idles the axis when the stream ends", f.t_s - t_end <= bound,
                  f"IDLE {1000 * (f.t_s - t_end):.0f} ms after the last command (bound {1000 * bound:.0f} ms)")
        # Exactly the watchdog's bit: an overspeed (VELOCITY_LIMIT_VIOLATION) or any
        # other error means the replay drove the plant somewhere the recording did not.
        rep.check("axis_error is exactly WATCHDOG_TIMER_EXPIRED", err == bit,
                  f"axis_error 0x{err:08X} at line {f.line_no} (expected 0x{bit:08X})")
    early = [(f, e) for f, e, _st in b.heartbeat if e != 0 and (idle is None or f.t_s < idle[0].t_s)]
    rep.check("no drive error while the stream runs", not early,
              f"axis_error 0x{early[0][1]:08X} at line {early[0][0].line_no}" if early else
              f"{len([1 for f, _e, _s in b.heartbeat if idle is None or f.t_s < idle[0].t_s])} heartbeats with axis_error 0")
    # Speeds: reported (an open-loop replay of a speed loop's torques drifts).
    vr = [abs(v) for f, _p, v in b.encoder if cl_rep.t_s <= f.t_s <= t_end + P.watchdog_s + P.heartbeat_s]
    vo = [abs(v) for f, _p, v in ob.encoder if cl_rec.t_s <= f.t_s <= fed[-1].t_s]
    if vr and vo:
        rep.measured["replay_max_speed_turn_s"] = {"recorded": round(max(vo), 3), "replayed": round(max(vr), 3)}
    # The crank advance under the same commands, from the same state, REPLAY_RUN_S
    # after the CLOSED_LOOP request: the recording's plant is the reference, so a
    # starved guest (commands applied late, in bursts) still passes and torques that
    # never reach the plant (the crank stays at rest: advance 0) fail.
    p0r, p1r = encoder_at(ob, cl_rec.t_s), encoder_at(ob, cl_rec.t_s + run_s)
    p0p, p1p = encoder_at(b, cl_rep.t_s), encoder_at(b, cl_rep.t_s + run_s)
    name = f"the replayed torques turn the crank as far as the recorded ones ({run_s:g} s)"
    if None in (p0r, p1r, p0p, p1p):
        rep.check(name, False, "no encoder estimates around the stream")
        return
    adv_rec, adv_rep = p1r - p0r, p1p - p0p
    rep.measured["crank_advance_turn"] = {"recorded": round(adv_rec, 3), "replayed": round(adv_rep, 3),
                                          "after_s": run_s}
    rep.check("the recorded torques moved the crank", adv_rec >= 0.5,
              f"recorded crank advance {adv_rec:.2f} turn {run_s:g} s after the CLOSED_LOOP request (at least 0.5)")
    rep.check(name, adv_rec > 0 and ratio * adv_rec <= adv_rep <= adv_rec / ratio,
              f"replayed {adv_rep:.3f} turn, recorded {adv_rec:.3f} turn (within a factor {1 / ratio:g})")


# ----------------------------------------------------------------- driver

VM_DIR = Path(__file__).resolve().parent / "vm"

CHECKS = {"smoke": check_smoke, "probe": check_probe, "plantonly": check_plantonly, "plantcost": check_plantcost, "main": check_main, "replay": check_replay}


def synthetic_main(P: Params, mutate: str = "") -> list[Frame]:
    """A capture of the main scenario as it should look, built from the
    published CANSimple layout, optionally broken one way (`mutate`); the
    checker must pass the first and fail every mutant."""
    out: list[tuple[float, int, bool, bytes]] = []
    node = P.node_id << 5
    T = {"PLANT": 0.0, "DAEMON": 0.1, "START1": 1.5, "PROF_B": 4.5, "FLTRST": 9.0,
         "START2": 9.3, "KILL": 11.5, "END": 12.8}
    silent, resume = 7.5, 8.5
    for tag, t in T.items():
        out.append((t, MARKER_ID, True, tag.encode()))
    dt = 1 / P.loop_hz
    # the daemon: commands while running, zeros after the fault until restart
    t = T["START1"] + 0.01
    out.append((T["START1"] + 0.005, node | CMD_SET_AXIS_STATE, False, struct.pack("<I", CLOSED_LOOP)))
    out.append((T["START2"] + 0.005, node | CMD_SET_AXIS_STATE, False, struct.pack("<I", CLOSED_LOOP)))
    while t < T["KILL"]:
        tq = 0.1
        if silent + P.meas_timeout_s <= t < T["START2"]:
            tq = 0.0
        if mutate == "late-zero" and t < silent + P.meas_timeout_s + 0.5:
            tq = 0.1 if t < T["START2"] else tq
        if mutate == "nonzero-after-fault" and abs(t - 8.0) < dt / 2:
            tq = 0.05
        if mutate == "over-limit" and abs(t - 3.0) < dt / 2:
            tq = P.torque_limit_nm * 1.01
        if mutate == "starved-long-gap" and 3.0 < t < 3.0 + P.watchdog_s + 0.01:
            t += dt
            continue
        if not (mutate == "gap" and 3.0 < t < 3.0 + (P.max_gap_periods + 1) * dt):
            out.append((t, node | CMD_SET_INPUT_TORQUE, False, struct.pack("<f", tq)))
        t += dt
    # the plant: encoder + heartbeat unless silent
    t, hb = 0.0, 0.0
    while t < T["END"]:
        if not (silent <= t < resume):
            hz = P.hold_a_hz if t < T["PROF_B"] else P.hold_b_hz
            if mutate == "slow" and t > 2:
                hz *= 0.8
            out.append((t, node | CMD_ENCODER, False, struct.pack("<ff", hz * t, hz)))
            if t >= hb:
                running = T["START1"] + 0.01 < t < silent + 0.05 or T["START2"] + 0.01 < t < T["KILL"] + P.watchdog_s
                if mutate == "no-watchdog" and t > T["KILL"]:
                    running = True
                err = WATCHDOG_TIMER_EXPIRED[P.protocol] if t > T["KILL"] + P.watchdog_s else 0
                out.append((t, node | CMD_HEARTBEAT, False, struct.pack("<IBBBB", err, CLOSED_LOOP if running else IDLE, 0, 0, 0)))
                hb += P.heartbeat_s
        t += P.encoder_s
    if mutate.startswith("starved"):
        # The daemon's VS_Loop_Counters say 10 % of its ticks overran.
        out.append((T["START1"], 0x1A5C0005, True, struct.pack("<II", 0, 0)))
        out.append((T["KILL"] - 0.01, 0x1A5C0005, True, struct.pack("<II", 1000, 100)))
    out.sort(key=lambda x: x[0])
    return [Frame(1000.0 + t, "vcan0", i, e, False, d, n) for n, (t, i, e, d) in enumerate(out, 1)]


def self_test_main() -> None:
    P = Params(node_id=0, loop_hz=250, torque_limit_nm=0.5, meas_timeout_s=0.02, watchdog_s=0.1,
               heartbeat_s=0.05, encoder_s=0.004, protocol="0.6", hold_a_hz=2.0, hold_b_hz=3.0,
               max_gap_periods=5, tcg_slack_s=0.1)
    import contextlib
    import io

    def run(mutate: str) -> Report:
        rep = Report(f"self-test {mutate or 'clean'}")
        with contextlib.redirect_stdout(io.StringIO()):
            check_main_frames(rep, synthetic_main(P, mutate), P, None)
        return rep

    clean = run("")
    failed = [c for c in clean.checks if not c["ok"] and not c["check"].startswith("telemetry")]
    assert not failed, f"clean synthetic capture fails: {failed}"
    expect = {
        "late-zero": "zero torque after the encoder stops, within the bound",
        "nonzero-after-fault": "torque stays zero until the operator restarts",
        "over-limit": "every torque finite and within the limit",
        "gap": "no torque gap over 5 periods run 1 (start -> fault)",
        "slow": "speed hold B",
        "no-watchdog": "watchdog idles the axis after the kill",
        # Starved, the strict bounds become warnings, but a gap as long as the
        # drive's watchdog still fails.
        "starved-long-gap": "no torque gap as long as the drive watchdog run 1 (start -> fault)",
    }
    for mutate, check in expect.items():
        rep = run(mutate)
        bad = {c["check"] for c in rep.checks if not c["ok"]}
        assert check in bad, f"mutant {mutate!r} not caught by {check!r}; failed: {bad}"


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
    self_test_main()
    print("check_capture self-test: ok")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, help="the folder run.sh unpacked the guest's results into")
    ap.add_argument("--scenarios", default="smoke,probe,main,replay")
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
        try:
            rep = fn(a.results / name) if name in ("smoke", "probe") else fn(a.results / name, VM_DIR)
        except Exception as e:  # a checker bug or an unforeseen capture: a failure, never a pass
            import traceback

            rep = Report(name)
            rep.check("checker ran", False, f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
        summary["scenarios"][name] = rep.as_json()
        summary["ok"] &= rep.ok
    if a.summary:
        a.summary.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"host checks: {'PASS' if summary['ok'] else 'FAIL'}")
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
