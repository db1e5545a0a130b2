#!/usr/bin/env python3
"""The loop's jitter against cyclictest, without and with the operators' page open
(issue 15 item 8): does a live browser on the HMI change the loop's ratio?

Per round and rate, back to back on the same machine:
  1. cyclictest -m -p 50 -t 1 -i INTERVAL -D S   (the host's floor, p99 of lateness)
  2. `vscreen run` on the in-process bus (loop SCHED_FIFO 50, memory locked, the
     screen started and held at 2 Hz), S seconds: the loop's own jitter (the
     lateness of each wake-up against its absolute deadline, the measure
     cyclictest makes);
  3. the same, with `vscreen hmi` serving the page (at nice 10, as
     systemd/vscreen-hmi.service runs it) and headless Chromium showing it live
     the whole time (its Server-Sent Events at 20 Hz, uPlot redrawing): the
     page's tick counter must move during the window, or the run is void.
Steps 2 and 3 swap in odd rounds (page first in rounds 1, 3, ...), so a host
that drifts over the run does not look like an effect of the page.

The loop's p99 is the measurement window's own: the difference of the status's
cumulative histogram (`jitter.le_counts`) at the window's two ends, so the
daemon's start-up, Chromium's start-up and the run-up are not in it. The status
gives that histogram only on the bounds 10, 20, 50, 100, 200, 500 us, ...: the
p99 is known to lie in one bucket (`window_p99_bucket_us`); `window_p99_us` is
the linear interpolation inside it (as Prometheus's histogram_quantile does),
and the ratio's bounds from the bucket's edges are given with it. The daemon's
whole-life p99 (`life_p99_us`, 3 % resolution) is printed for reference only.

Ratio = window p99 / cyclictest p99 of the same round. Prints one JSON line per
measurement, a table and a summary per rate; asserts nothing about timing (the
host decides it). It refuses to report (exit 1) when it could not measure what
it says: not root, a tool missing, SCHED_FIFO 50 or mlockall not granted to the
daemon's loop thread (its log and /proc must both say so), the screen not
running through the window, or the page not live.

The browser runs on the controller here, which a plant would not do (the panel
or tablet is another machine): the result is pessimistic for the page.

Usage: tests/latency/hmi_page.py --bin target/release/vscreen [--seconds 20]
       [--rounds 2] [--rates 1000] [--out DIR]
Needs root (SCHED_FIFO, mlockall), cyclictest, chromium, chromedriver, selenium.
"""

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time

# the loop's histogram bounds (le, us), as `vscreen status --json` gives
# jitter.le_counts (src/control/histogram.rs LE_BOUNDS_NS; the last is +Inf)
LE_US = [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000, 100000, float("inf")]
# the loop's priority, as cyclictest's -p (and the demo's loop)
FIFO_PRIORITY = 50
SCHED_FIFO = 1  # policy number in /proc/PID/task/TID/stat
# the profile's run-up (ramp_s below) plus settling, before the window opens
SETTLE_S = 3.0


class Void(RuntimeError):
    """The run did not measure what it says: nothing is reported for it."""


def cyclictest_p99_us(interval_us: int, seconds: float) -> dict:
    out = subprocess.run(
        ["cyclictest", "-m", "-p", str(FIFO_PRIORITY), "-t", "1", "-i", str(interval_us),
         "-D", f"{int(seconds)}s", "-q", "-h", "20000"],
        capture_output=True, text=True, check=True,
    ).stdout
    counts, over, mx = [], 0, 0
    for line in out.splitlines():
        if line.startswith("# Histogram Overflows:"):
            over = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            mx = int(line.split(":")[1].split()[0])
        elif line[:1].isdigit():
            us, n = line.split()[:2]
            counts.append((int(us), int(n)))
    total = sum(n for _, n in counts) + over
    seen, p99 = 0, None
    for us, n in counts:
        seen += n
        if seen >= 0.99 * total:
            p99 = us
            break
    if p99 is None:
        p99 = counts[-1][0] + 1 if counts else 0
    return {"p99_us": float(p99), "max_us": mx, "samples": total}


def window_p99(c0, c1):
    """The p99 of the ticks between two cumulative snapshots of the loop's
    histogram: (bucket (lo, hi] in us, linear estimate in it, ticks)."""
    d = [b - a for a, b in zip(c0, c1)]
    total = d[-1]
    if total <= 0:
        return None, None, 0
    want = 0.99 * total
    below = 0
    for i, (le, c) in enumerate(zip(LE_US, d)):
        if c >= want:
            lo = LE_US[i - 1] if i else 0
            if le == float("inf"):
                return (lo, le), float(lo), total
            inside = c - below
            frac = (want - below) / inside if inside else 1.0
            return (lo, le), lo + frac * (le - lo), total
        below = c
    return None, None, total


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait_for(what, pred, timeout=60.0, period=0.2):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            v = pred()
            if v:
                return v
        except Void:
            raise
        except Exception as e:  # not up yet
            last = e
        time.sleep(period)
    raise Void(f"timed out after {timeout:.0f} s waiting for {what} (last error: {last})")


def status(binary, sock) -> dict:
    out = subprocess.run([binary, "status", "--json", "--socket", sock], capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip())
    return json.loads(out.stdout)["status"]


def loop_thread_sched(pid: int):
    """(policy, rt_priority) of the daemon's `vscreen-loop` thread, from /proc."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                if f.read().strip() != "vscreen-loop":
                    continue
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                # fields after "(comm)": state is field 3; rt_priority 40, policy 41
                rest = f.read().rsplit(")", 1)[1].split()
            return int(rest[41 - 3]), int(rest[40 - 3])
        except OSError:  # the thread ended meanwhile
            continue
    return None


def check_realtime(pid: int, log_path: str):
    """Refuses (Void) unless the loop thread got SCHED_FIFO at FIFO_PRIORITY and
    memory is locked: the daemon only logs a refusal and runs on, and a loop on
    the default scheduler against cyclictest at FIFO 50 compares nothing."""
    want = [f"real-time: SCHED_FIFO priority {FIFO_PRIORITY}", "real-time: memory locked (mlockall)"]

    def logged():
        text = open(log_path).read()
        refusals = [l for l in text.splitlines() if "real-time:" in l and "refused" in l]
        if refusals:
            raise Void("the daemon was refused real time: " + " | ".join(refusals))
        return all(w in text for w in want)

    wait_for("the daemon's real-time log lines (" + "; ".join(want) + ")", logged, timeout=20)
    sched = loop_thread_sched(pid)
    if sched != (SCHED_FIFO, FIFO_PRIORITY):
        raise Void(f"the vscreen-loop thread runs with (policy, priority) {sched}, "
                   f"not SCHED_FIFO {FIFO_PRIORITY}")


def browser(chromium, chromedriver):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    o = webdriver.ChromeOptions()
    o.binary_location = chromium
    for flag in ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", "--window-size=1280,1400",
                 "--user-data-dir=" + tempfile.mkdtemp(prefix="vscreen-chromium-")]:
        o.add_argument(flag)
    return webdriver.Chrome(service=Service(executable_path=chromedriver), options=o)


def page_ticks(d) -> str:
    from selenium.webdriver.common.by import By

    return d.find_element(By.CSS_SELECTOR, '[data-field="ticks"]').get_attribute("textContent").strip()


def daemon_run(args, rate_hz: int, with_page: bool, out_dir: str) -> dict:
    tmp = tempfile.mkdtemp(prefix="vscreen-lat-")
    sock = os.path.join(tmp, "run", "control.sock")
    os.makedirs(os.path.join(tmp, "run"))
    os.makedirs(os.path.join(tmp, "state"))
    profile = os.path.join(tmp, "hold-2hz.toml")
    with open(profile, "w") as f:
        # the HMI test's profile (tests/hmi/check.py): a slow hold the in-process
        # prototype follows on a loaded 2-core machine, with the shipped gains
        # (the daemon's speed-loop check refuses kp 0.03 at 1 kHz)
        f.write('name = "lat-2hz"\nmode = "speed"\nramp_s = 1.5\n[speed]\ntarget_hz = 2.0\n'
                'kp_nm_per_rad_s = 0.02\nki_nm_per_rad = 0.2\n[limits]\ntorque_nm = 0.4\nspeed_rad_s = 60.0\n')
    config = os.path.join(tmp, "vscreen.toml")
    with open(config, "w") as f:
        f.write(f"""[bus]
iface = "virtual"
[loop]
rate_hz = {rate_hz}
# the faults a loaded 2-core machine trips with the in-process prototype are
# tested elsewhere; this run measures timing
[faults]
encoder_silent_periods = {3 * rate_hz}
heartbeat_timeout_s = 5.0
residual_bound_rad_s = 20.0
load_bound_nm = 2.0
residual_persistence_s = 5.0
[rt]
# as cyclictest -p 50 -m (and the demo's loop)
sched_fifo_priority = {FIFO_PRIORITY}
mlockall = true
[operator]
socket_path = "{sock}"
state_dir = "{os.path.join(tmp, 'state')}"
default_profile = "{profile}"
""")
    tag = f"{rate_hz}hz-{'page' if with_page else 'alone'}"
    procs = []
    driver = None
    try:
        dlog_path = os.path.join(out_dir, f"daemon-{tag}.log")
        dlog = open(dlog_path, "w")
        daemon = subprocess.Popen([args.bin, "run", "--config", config], stdout=dlog, stderr=subprocess.STDOUT)
        procs.append(daemon)
        wait_for("the control socket", lambda: os.path.exists(sock) and status(args.bin, sock))
        check_realtime(daemon.pid, dlog_path)
        live = None
        if with_page:
            port = free_port()
            hlog = open(os.path.join(out_dir, f"hmi-{tag}.log"), "w")
            # nice 10: as the unit runs it (Nice=10; its CPUWeight=20 needs systemd)
            procs.append(subprocess.Popen(
                ["nice", "-n", "10", args.bin, "hmi", "--socket", sock, "--listen", f"127.0.0.1:{port}", "--users",
                 os.path.join(tmp, "no-users"), "--profiles-dir", tmp, "--config", config],
                stdout=hlog, stderr=subprocess.STDOUT))
            url = f"http://127.0.0.1:{port}/"
            driver = browser(args.chromium, args.chromedriver)
            wait_for("the page", lambda: (driver.get(url), True)[1], timeout=60)
            wait_for("live values on the page", lambda: page_ticks(driver) not in ("", "-"))
        r = subprocess.run([args.bin, "start", "--socket", sock], capture_output=True, text=True, timeout=20)
        if r.returncode != 0:
            raise Void(f"vscreen start: {r.stderr.strip()}")
        wait_for("running", lambda: status(args.bin, sock)["state"] == "running", timeout=30)
        time.sleep(SETTLE_S)
        # the window is what lies between the two snapshots; its wall time
        # spans both status calls (a bound for the tick-count check below)
        t0 = time.monotonic()
        s0 = status(args.bin, sock)
        p0 = page_ticks(driver) if driver else None
        load0 = os.getloadavg()[0]
        time.sleep(args.seconds)
        s1 = status(args.bin, sock)
        window_s = time.monotonic() - t0
        load1 = os.getloadavg()[0]
        if s1["state"] != "running" or s0["state"] != "running":
            raise Void(f"the screen was not running through the window: {s0['state']} -> {s1['state']}, "
                       f"fault {s1['fault']}")
        if driver:
            p1 = page_ticks(driver)
            live = {"page_ticks_before": p0, "page_ticks_after": p1}
            if p0 == p1:
                raise Void(f"the page was not live: its tick counter stayed at {p0}")
        bucket, p99_us, n = window_p99(s0["jitter"]["le_counts"], s1["jitter"]["le_counts"])
        if bucket is None:
            raise Void("no ticks in the window")
        # a loop that ran much less than the window's ticks is not measuring
        if n < 0.9 * window_s * rate_hz:
            raise Void(f"{n} ticks in {window_s:.1f} s at {rate_hz} Hz")
        j = s1["jitter"]
        return {
            "with_page": with_page, "window_s": round(window_s, 2), "window_ticks": n,
            "window_p99_bucket_us": list(bucket), "window_p99_us": round(p99_us, 1),
            "window_overruns": s1["overruns"] - s0["overruns"],
            "life_p99_us": j["p99_ns"] / 1e3, "life_max_us": j["max_ns"] / 1e3, "life_ticks": j["count"],
            "load": [round(load0, 2), round(load1, 2)], **(live or {}),
        }
    finally:
        if driver:
            driver.quit()
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", required=True)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--rates", default="1000")
    ap.add_argument("--out", default="target/latency-hmi")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--chromedriver", default="/usr/bin/chromedriver")
    args = ap.parse_args()
    if os.geteuid() != 0:
        print("hmi_page: needs root (SCHED_FIFO, mlockall, cyclictest)", file=sys.stderr)
        return 1
    for tool in ["cyclictest", "nice", args.chromium, args.chromedriver]:
        if not shutil.which(tool):
            print(f"hmi_page: {tool} is missing", file=sys.stderr)
            return 1
    try:
        import selenium  # noqa: F401
    except ImportError:
        print("hmi_page: selenium is missing (pip install --break-system-packages selenium)", file=sys.stderr)
        return 1
    os.makedirs(args.out, exist_ok=True)
    print(f"hmi_page: {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}, {os.cpu_count()} CPUs, "
          f"load {' '.join(f'{x:.2f}' for x in os.getloadavg())}, {args.seconds:.0f} s per run, "
          f"{args.rounds} round(s), {args.bin}", flush=True)
    rows = []
    for rnd in range(1, args.rounds + 1):
        # page first in odd rounds, alone first in even ones
        order = (True, False) if rnd % 2 else (False, True)
        for rate in [int(r) for r in args.rates.split(",")]:
            cyc = cyclictest_p99_us(1_000_000 // rate, args.seconds)
            for pos, with_page in enumerate(order):
                try:
                    m = daemon_run(args, rate, with_page, args.out)
                except Void as e:
                    print(f"hmi_page: round {rnd}, {rate} Hz, {'page' if with_page else 'alone'}: "
                          f"not measured: {e}; refusing to report", file=sys.stderr)
                    return 1
                c = cyc["p99_us"]
                lo, hi = m["window_p99_bucket_us"]
                m |= {"round": rnd, "rate_hz": rate, "order": pos + 1,
                      "utc": time.strftime("%H:%M:%S", time.gmtime()),
                      "cyclictest_p99_us": c, "cyclictest_max_us": cyc["max_us"],
                      "ratio": round(m["window_p99_us"] / c, 2) if c else None,
                      "ratio_bounds": [round(lo / c, 2), round(hi / c, 2) if hi != float("inf") else None] if c else None}
                rows.append(m)
                print(json.dumps(m), flush=True)
    print("\nround rate  page  #  cyclictest p99   window p99 (bucket)        ratio (bounds)      "
          "overruns  life p99  load")
    for m in rows:
        lo, hi = m["window_p99_bucket_us"]
        b = m["ratio_bounds"] or [None, None]
        print(f"{m['round']:>5} {m['rate_hz']:>4}  {'open' if m['with_page'] else 'none':4} {m['order']}  "
              f"{m['cyclictest_p99_us']:8.0f} us   {m['window_p99_us']:7.1f} us ({lo}, {hi}] us"
              f"   {m['ratio']:5.2f} ({b[0]}-{b[1]})   {m['window_overruns']:>8}  {m['life_p99_us']:6.1f} us"
              f"  {m['load'][0]}-{m['load'][1]}")
    print()
    for rate in sorted({m["rate_hz"] for m in rows}):
        alone = [m["ratio"] for m in rows if m["rate_hz"] == rate and not m["with_page"]]
        page = [m["ratio"] for m in rows if m["rate_hz"] == rate and m["with_page"]]
        same = {tuple(m["window_p99_bucket_us"]) for m in rows if m["rate_hz"] == rate}
        print(f"{rate} Hz: median ratio alone {statistics.median(alone):.2f} ({len(alone)} runs), "
              f"page open {statistics.median(page):.2f} ({len(page)} runs); window p99 bucket(s): "
              + ", ".join(f"({lo}, {hi}] us" for lo, hi in sorted(same)))
    with open(os.path.join(args.out, "hmi_page.json"), "w") as f:
        json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
