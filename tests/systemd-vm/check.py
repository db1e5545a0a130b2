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
        "package: postinst enabled vscreen.service under systemd and started nothing",
        "package: sysusers made user vscreen, groups vscreen-status and vscreen-operator",
        "package: tmpfiles made /etc/vscreen/profiles (0755 root root), from one tmpfiles.d file",
        "install: the README's after-install and bench-rig commands succeed",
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
        "apt-get remove under systemd stops both units, keeps configuration and state",
    ]
    missing = [w for w in want if w not in seen]
    rep.check("the guest made every check", not missing, f"missing: {missing}" if missing else f"{len(seen)} checks")


def controlled_stop(rep: Report, b, T: dict, start: str, end: str, what: str, measure: str) -> None:
    """Between the markers `start` and `end` a running daemon was stopped: it ran
    under torque before, and its last word is zero torque and IDLE, which the
    drive reports with no error."""
    rel = lambda t: t - T[start]  # noqa: E731
    running = [v for f, v in b.torque if T[start] - 1.0 <= f.t_s <= T[start] and v != 0.0]
    cl_hb = [f for f, _e, s in b.heartbeat if T[start] - 1.0 <= f.t_s <= T[start] and s == CLOSED_LOOP]
    rep.check(f"before {what} the drive runs under torque", bool(running) and bool(cl_hb),
              f"{len(running)} non-zero torques and {len(cl_hb)} CLOSED_LOOP heartbeats in the second before {start}")
    tq = [(f, v) for f, v in b.torque if T[start] <= f.t_s <= T[end]]
    idle_req = [f for f, s in b.axis_cmd if T[start] <= f.t_s <= T[end] and s == IDLE]
    rep.check(f"{what}: the last torque on the wire is zero",
              bool(tq) and tq[-1][1] == 0.0,
              f"{len(tq)} torques between {start} and {end}, last {tq[-1][1]!r} N*m at +{rel(tq[-1][0].t_s):.3f} s"
              if tq else f"no torque command between {start} and {end}")
    if idle_req:
        hb = next(((f, e) for f, e, s in b.heartbeat if f.t_s > idle_req[-1].t_s and s == IDLE), None)
        rep.check(f"{what}: IDLE requested and reported, no drive error",
                  hb is not None and hb[1] == 0,
                  "no IDLE heartbeat after the request" if hb is None else
                  f"IDLE requested at +{rel(idle_req[-1].t_s):.3f} s, heartbeat IDLE "
                  f"{1000 * (hb[0].t_s - idle_req[-1].t_s):.0f} ms later, axis_error 0x{hb[1]:08X}")
        rep.measured[measure] = round(idle_req[-1].t_s - T[start], 3)
    else:
        rep.check(f"{what}: IDLE requested and reported, no drive error", False,
                  f"no Set_Axis_State IDLE between {start} and {end}")


def remove_checks(rep: Report, res: Path, P: dict) -> None:
    """Boot 2's capture: `apt-get remove` of a running screen. The package's prerm
    stops the controller before the plant: the daemon's stop (zero torque, IDLE)
    reaches a drive that is still there to report IDLE.

    apt and dpkg read their databases for 15-30 s of guest time before the prerm
    runs (TCG, loaded host). A guest starved for longer than the drive's watchdog
    in that stretch makes the drive idle itself (WATCHDOG_TIMER_EXPIRED, as it
    must); that is reported as a warning when the capture shows the starvation (a
    gap in the daemon's commands longer than the watchdog), never otherwise."""
    try:
        frames = parse_log(res / "capture-boot2.log")
    except (CaptureError, OSError) as e:
        rep.check("boot 2 capture readable", False, str(e))
        return
    b = split_bus(frames, P["node"])
    T = {t: f.t_s for f, t in b.markers}
    if not rep.check("boot 2 capture markers", all(k in T for k in ("REMOVE", "REMOVED")), f"found {sorted(T)}"):
        return
    # The stop is judged from systemd's "Stopping vscreen.service" (the prerm's
    # deb-systemd-invoke), on the guest's wall clock as the capture is.
    f = res / "remove.txt"
    words = f.read_text().split() if f.is_file() else []
    try:
        T["STOPJOB"] = float(words[1])
    except (IndexError, ValueError):
        rep.check("apt-get remove: systemd began stopping vscreen.service", False, f"no stop job time in {f}: {words}")
        return
    if not rep.check("apt-get remove: systemd began stopping vscreen.service", T["REMOVE"] <= T["STOPJOB"] <= T["REMOVED"],
                     f"'Stopping vscreen.service' {T['STOPJOB'] - T['REMOVE']:.3f} s after REMOVE, "
                     f"{T['REMOVED'] - T['STOPJOB']:.3f} s before apt-get returned"):
        return
    rep.measured["remove_to_stop_job_s"] = round(T["STOPJOB"] - T["REMOVE"], 3)
    running = [v for f, v in b.torque if T["REMOVE"] - 1.0 <= f.t_s <= T["REMOVE"] and v != 0.0]
    cl_hb = [f for f, _e, s in b.heartbeat if T["REMOVE"] - 1.0 <= f.t_s <= T["REMOVE"] and s == CLOSED_LOOP]
    rep.check("before apt-get remove the drive runs under torque", bool(running) and bool(cl_hb),
              f"{len(running)} non-zero torques and {len(cl_hb)} CLOSED_LOOP heartbeats in the second before REMOVE")
    # From REMOVE to the stop job: did the drive idle itself, and was the guest starved?
    wd_bit = WATCHDOG_TIMER_EXPIRED[P["protocol"]]
    ts = sorted(f.t_s for f, _v in b.torque if T["REMOVE"] - 0.1 <= f.t_s <= T["STOPJOB"])
    gaps = [(z - a, a) for a, z in zip(ts, ts[1:])]
    longest = max(gaps, default=(0.0, T["REMOVE"]))
    starved = longest[0] > P["watchdog_s"]
    rep.measured["remove_longest_command_gap_before_stop_s"] = round(longest[0], 3)
    pre_err = sorted({e for f, e, _s in b.heartbeat if T["REMOVE"] <= f.t_s <= T["STOPJOB"] and e != 0})
    pre_ok = not pre_err or (starved and pre_err == [wd_bit])
    rep.check("apt-get remove: no drive error before the stop began (but a starved guest's watchdog)", pre_ok,
              f"errors {[hex(e) for e in pre_err]}; longest gap in the daemon's torque commands "
              f"{1000 * longest[0]:.0f} ms at +{longest[1] - T['REMOVE']:.3f} s (drive watchdog {1000 * P['watchdog_s']:.0f} ms)")
    if pre_err and pre_ok:
        rep.warn("apt-get remove: guest starved before the stop",
                 f"{1000 * longest[0]:.0f} ms without a command at +{longest[1] - T['REMOVE']:.3f} s after REMOVE "
                 f"(apt and dpkg reading their databases): the drive idled on its watchdog, as it must")
    # The stop itself: zero torque, IDLE requested, and the plant still there to report it.
    tq = [(f, v) for f, v in b.torque if T["STOPJOB"] <= f.t_s <= T["REMOVED"]]
    idle_req = [f for f, s in b.axis_cmd if T["STOPJOB"] <= f.t_s <= T["REMOVED"] and s == IDLE]
    rep.check("apt-get remove: the daemon's last torque is zero",
              bool(tq) and tq[-1][1] == 0.0,
              f"{len(tq)} torques after the stop job, last {tq[-1][1]!r} N*m at +{tq[-1][0].t_s - T['STOPJOB']:.3f} s"
              if tq else "no torque command after the stop job")
    if not idle_req:
        rep.check("apt-get remove: IDLE requested, and reported by the plant (stopped after the controller)", False,
                  "no Set_Axis_State IDLE after the stop job")
        return
    hb = next(((f, e) for f, e, s in b.heartbeat if f.t_s > idle_req[-1].t_s and s == IDLE), None)
    err_ok = hb is not None and (hb[1] == 0 or (starved and hb[1] == wd_bit))
    rep.check("apt-get remove: IDLE requested, and reported by the plant (stopped after the controller)", err_ok,
              "no IDLE heartbeat after the request: the plant was gone first" if hb is None else
              f"IDLE requested at +{idle_req[-1].t_s - T['STOPJOB']:.3f} s after the stop job, heartbeat IDLE "
              f"{1000 * (hb[0].t_s - idle_req[-1].t_s):.0f} ms later, axis_error 0x{hb[1]:08X}"
              + (" (the starved guest's watchdog, above)" if hb[1] else ""))
    rep.measured["remove_ramp_s"] = round(idle_req[-1].t_s - T["STOPJOB"], 3)


def package(rep: Report, res: Path) -> None:
    """The package the guest installed (package.txt: its file, dpkg's version, --version)."""
    f = res / "package.txt"
    lines = f.read_text().splitlines() if f.is_file() else []
    info = {k: v for k, _, v in (line.partition(" ") for line in lines) if k in ("package_file", "package_version")}
    info["version_output"] = [v for k, _, v in (line.partition(" ") for line in lines) if k == "version_line"]
    rep.measured["package"] = info
    rep.check("the guest recorded the package it installed", bool(info.get("package_version")),
              f"{info.get('package_file')} version {info.get('package_version')}" if lines else f"no {f}")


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
    controlled_stop(rep, b, T, "STOP", "STOPPED", "systemctl stop", "stop_ramp_s")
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
        package(rep, res)
        capture_checks(rep, res, plant_params())
        remove_checks(rep, res, plant_params())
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
