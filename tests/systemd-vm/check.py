#!/usr/bin/env python3
"""Host checks of the systemd VM test (tests/systemd-vm, issue 18).

Reads what the guest brought back (the second boot's results carry both boots'
files: /var/tmp/vmtest-out lives on the root disk), takes the guest's own checks
(checks.txt: name, ok|fail, detail) and adds the checks of the CAN capture,
decoded with the vcan VM test's CANSimple decoder (tests/vcan-vm/check_capture.py):

- `systemctl stop`: between the STOP and STOPPED markers the daemon's last
  torque is exactly 0 and it requests IDLE; the drive reports IDLE with no error;
- SIGSTOP: the frozen daemon's commands stop; the drive idles on its own watchdog
  (WATCHDOG_TIMER_EXPIRED) within watchdog + heartbeat + slack; the restarted
  daemon does not request closed loop by itself (autostart = false).

Writes summary.json: {"ok": bool, "checks": [{"check", "ok", "detail"}], "measured": {...}}.
"""

import argparse
import json
import struct
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "vcan-vm"))
from check_capture import (  # noqa: E402
    CLOSED_LOOP,
    CMD_SET_AXIS_STATE,
    IDLE,
    WATCHDOG_TIMER_EXPIRED,
    CaptureError,
    Report,
    parse_log,
    split_bus,
)

SLACK_S = 0.15  # scheduling slack on a time bound under TCG


def plant_params() -> dict:
    import tomllib

    p = tomllib.loads((HERE / "vm" / "plant.toml").read_text())
    return {
        "node": int(p["can"]["node_id"]),
        "watchdog_s": float(p["drive"]["watchdog_timeout_s"]),
        "heartbeat_s": float(p["can"]["heartbeat_msg_rate_ms"]) / 1000,
        "protocol": str(p["can"]["protocol"]),
    }


def guest_checks(rep: Report, res: Path) -> None:
    f = res / "checks.txt"
    if not f.is_file():
        rep.check("guest checks present", False, f"no {f}")
        return
    seen = set()
    for line in f.read_text().splitlines():
        name, _, rest = line.partition("\t")
        verdict, _, detail = rest.partition("\t")
        rep.check(name, verdict == "ok", detail)
        seen.add(name)
    # Every check the guest must have made (a stage that died half-way fails here).
    want = [
        "boot: /dev/ttyS0 is a device unit (no 90 s job timeout)",
        "install: the README's install and bench-rig commands succeed",
        "vscreen-plant.service runs beside vscreen.service",
        "vcan0 up, from the shipped networkd files",
        "unit active only after READY=1",
        "loop thread under SCHED_FIFO at the unit's priority (80)",
        "a vscreen-operator member applies a profile",
        "a user in neither group is refused",
        "systemctl stop ends cleanly",
        "SIGSTOP: systemd's watchdog kills and restarts the daemon",
        "running before the SIGSTOP",
        "after the watchdog restart: not running, profile kept",
        "after systemctl restart: Idle, profile kept",
        "after a reboot: Idle, profile kept",
        "StartLimitBurst stops a crash loop",
        "exposure of vscreen.service at most 2.0",
        "no seccomp or sandbox denial in the journal (both boots)",
    ]
    missing = [w for w in want if w not in seen]
    rep.check("the guest made every check", not missing, f"missing: {missing}" if missing else f"{len(seen)} checks")


def capture_checks(rep: Report, res: Path, P: dict) -> None:
    try:
        frames = parse_log(res / "capture-boot1.log")
    except (CaptureError, OSError) as e:
        rep.check("boot 1 capture readable", False, str(e))
        return
    b = split_bus(frames, P["node"])
    T = {t: f.t_s for f, t in b.markers}
    need = ["STOP", "STOPPED", "SIGSTOP", "RESTART", "REBOOT"]
    if not rep.check("capture markers", all(k in T for k in need), f"found {sorted(T)}"):
        return
    rel = lambda t: t - T["STOP"]  # noqa: E731
    # systemctl stop: the daemon was running, and its last word is zero torque and IDLE.
    running = [v for f, v in b.torque if T["STOP"] - 1.0 <= f.t_s <= T["STOP"] and v != 0.0]
    cl_hb = [f for f, _e, s in b.heartbeat if T["STOP"] - 1.0 <= f.t_s <= T["STOP"] and s == CLOSED_LOOP]
    rep.check("before systemctl stop the drive runs under torque", bool(running) and bool(cl_hb),
              f"{len(running)} non-zero torques and {len(cl_hb)} CLOSED_LOOP heartbeats in the second before STOP")
    tq = [(f, v) for f, v in b.torque if T["STOP"] <= f.t_s <= T["STOPPED"]]
    idle_req = [f for f, s in b.axis_cmd if T["STOP"] <= f.t_s <= T["STOPPED"] and s == IDLE]
    rep.check("systemctl stop: the last torque on the wire is zero",
              bool(tq) and tq[-1][1] == 0.0,
              f"{len(tq)} torques between STOP and STOPPED, last {tq[-1][1]!r} N*m at +{rel(tq[-1][0].t_s):.3f} s"
              if tq else "no torque command between STOP and STOPPED")
    if idle_req:
        hb = next(((f, e) for f, e, s in b.heartbeat if f.t_s > idle_req[-1].t_s and s == IDLE), None)
        rep.check("systemctl stop: IDLE requested and reported, no drive error",
                  hb is not None and hb[1] == 0,
                  "no IDLE heartbeat after the request" if hb is None else
                  f"IDLE requested at +{rel(idle_req[-1].t_s):.3f} s, heartbeat IDLE "
                  f"{1000 * (hb[0].t_s - idle_req[-1].t_s):.0f} ms later, axis_error 0x{hb[1]:08X}")
        rep.measured["stop_ramp_s"] = round(idle_req[-1].t_s - T["STOP"], 3)
    else:
        rep.check("systemctl stop: IDLE requested and reported, no drive error", False,
                  "no Set_Axis_State IDLE between STOP and STOPPED")
    late = [f for f, _v in b.torque if T["STOPPED"] < f.t_s < T["SIGSTOP"] and _v != 0.0]
    # (the next start is the SIGSTOP phase's: before it, nothing non-zero)
    cl = [f for f, s in b.axis_cmd if T["STOPPED"] < f.t_s < T["SIGSTOP"] and s == CLOSED_LOOP]
    if not cl:
        rep.check("after the stop, no torque until the next start", not late,
                  f"{len(late)} non-zero torques after STOPPED" if late else "none")
    # SIGSTOP: the drive's own watchdog idles the axis.
    cmds = [f for f, _v in b.torque if f.t_s >= T["SIGSTOP"] - 1.0] + [f for f, _s in b.axis_cmd if f.t_s >= T["SIGSTOP"] - 1.0]
    before = [f.t_s for f in cmds if f.t_s <= T["SIGSTOP"] + 0.5]
    if not before:
        rep.check("SIGSTOP: the drive idles on its own watchdog", False, "no daemon command around the SIGSTOP marker")
        return
    # The last command of the frozen daemon: the first gap longer than the watchdog after SIGSTOP.
    ts = sorted(f.t_s for f in cmds)
    t_last = next((a for a, z in zip(ts, ts[1:]) if a >= T["SIGSTOP"] - 0.2 and z - a > P["watchdog_s"]), ts[-1])
    cl_hb = [f for f, _e, s in b.heartbeat if T["SIGSTOP"] - 1.0 <= f.t_s <= t_last and s == CLOSED_LOOP]
    rep.check("before the SIGSTOP the drive runs in closed loop", bool(cl_hb),
              f"{len(cl_hb)} CLOSED_LOOP heartbeats from 1 s before SIGSTOP to the frozen daemon's last command")
    hb = next(((f, e) for f, e, s in b.heartbeat if f.t_s > t_last and s == IDLE), None)
    bound = P["watchdog_s"] + P["heartbeat_s"] + SLACK_S
    bit = WATCHDOG_TIMER_EXPIRED[P["protocol"]]
    if hb is None:
        rep.check("SIGSTOP: the drive idles on its own watchdog", False, "no IDLE heartbeat after the daemon froze")
    else:
        rep.measured["sigstop_drive_idle_after_s"] = round(hb[0].t_s - t_last, 4)
        rep.check("SIGSTOP: the drive idles on its own watchdog",
                  hb[0].t_s - t_last <= bound and bool(hb[1] & bit),
                  f"IDLE {1000 * (hb[0].t_s - t_last):.0f} ms after the frozen daemon's last command "
                  f"(bound {1000 * bound:.0f} ms), axis_error 0x{hb[1]:08X} (watchdog bit 0x{bit:X})")
    cl = [f for f, s in b.axis_cmd if T["SIGSTOP"] < f.t_s < T["REBOOT"] and s == CLOSED_LOOP]
    rep.check("the restarted daemon stays Idle (no CLOSED_LOOP request)", not cl,
              f"CLOSED_LOOP requested at +{cl[0].t_s - T['SIGSTOP']:.3f} s after SIGSTOP" if cl else
              f"none in the {T['REBOOT'] - T['SIGSTOP']:.1f} s from SIGSTOP to the reboot")


def times(rep: Report, res: Path, out: Path) -> None:
    for f in (res / "times.txt", out / "host-times.txt"):
        if f.is_file():
            for line in f.read_text().splitlines():
                k, _, v = line.partition(" ")
                try:
                    rep.measured[k] = float(v)
                except ValueError:
                    rep.measured.setdefault("systemd_analyze", []).append(line.strip())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, required=True)
    ap.add_argument("--summary", type=Path)
    a = ap.parse_args()
    res = a.results / "boot2"
    if not (res / "checks.txt").is_file():
        res = a.results / "boot1"
    rep = Report("systemd-vm")
    try:
        guest_checks(rep, res)
        capture_checks(rep, res, plant_params())
        times(rep, res, a.results)
    except Exception as e:  # a checker bug is a failure, never a pass
        import traceback

        rep.check("checker ran", False, f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
    summary = {"ok": rep.ok} | rep.as_json()
    if a.summary:
        a.summary.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"systemd-vm checks: {'PASS' if rep.ok else 'FAIL'}")
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
