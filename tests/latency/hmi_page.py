#!/usr/bin/env python3
"""The loop's jitter against cyclictest, without and with the operators' page open
(issue 15 item 8): does a live browser on the HMI change the loop's ratio?

Per round and rate, back to back on the same machine:
  1. cyclictest -m -p 50 -t 1 -i INTERVAL -D S   (the host's floor, p99 of lateness)
  2. `vscreen run` on the in-process bus (loop SCHED_FIFO 50, memory locked, the
     screen started and held at 2 Hz), S seconds: the loop's own jitter p99 (the
     lateness of each wake-up against its absolute deadline, the measure
     cyclictest makes), from `vscreen status --json`;
  3. the same, with `vscreen hmi` serving the page and headless Chromium showing
     it live the whole time (its Server-Sent Events at 20 Hz, uPlot redrawing):
     the page's tick counter must move during the window, or the run is void.
Ratio = loop p99 / cyclictest p99 in the same round. Prints one JSON line per
measurement and a table; asserts nothing about timing (the host decides it).
Exit non-zero only when it could not measure (a tool missing, the page not live).

Usage: tests/latency/hmi_page.py --bin target/release/vscreen [--seconds 20]
       [--rounds 2] [--rates 1000] [--out DIR]
Needs root (SCHED_FIFO, mlockall), cyclictest, chromium, chromedriver, selenium.
"""

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time


def cyclictest_p99_us(interval_us: int, seconds: float) -> dict:
    out = subprocess.run(
        ["cyclictest", "-m", "-p", "50", "-t", "1", "-i", str(interval_us), "-D", f"{int(seconds)}s",
         "-q", "-h", "20000"],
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
        except Exception as e:  # not up yet
            last = e
        time.sleep(period)
    raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what} (last error: {last})")


def status(binary, sock) -> dict:
    out = subprocess.run([binary, "status", "--json", "--socket", sock], capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip())
    return json.loads(out.stdout)["status"]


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
        # prototype follows on a loaded 2-core machine
        f.write('name = "lat-2hz"\nmode = "speed"\nramp_s = 1.5\n[speed]\ntarget_hz = 2.0\n'
                'kp_nm_s_per_rad = 0.03\nki_nm_per_rad = 0.25\n[limits]\ntorque_nm = 0.4\nspeed_rad_s = 60.0\n')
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
sched_fifo_priority = 50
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
        dlog = open(os.path.join(out_dir, f"daemon-{tag}.log"), "w")
        procs.append(subprocess.Popen([args.bin, "run", "--config", config], stdout=dlog, stderr=subprocess.STDOUT))
        wait_for("the control socket", lambda: os.path.exists(sock) and status(args.bin, sock))
        live = None
        if with_page:
            port = free_port()
            hlog = open(os.path.join(out_dir, f"hmi-{tag}.log"), "w")
            procs.append(subprocess.Popen(
                [args.bin, "hmi", "--socket", sock, "--listen", f"127.0.0.1:{port}", "--users",
                 os.path.join(tmp, "no-users"), "--profiles-dir", tmp, "--config", config],
                stdout=hlog, stderr=subprocess.STDOUT))
            url = f"http://127.0.0.1:{port}/"
            driver = browser(args.chromium, args.chromedriver)
            wait_for("the page", lambda: (driver.get(url), True)[1], timeout=60)
            wait_for("live values on the page", lambda: page_ticks(driver) not in ("", "-"))
        r = subprocess.run([args.bin, "start", "--socket", sock], capture_output=True, text=True, timeout=20)
        if r.returncode != 0:
            raise RuntimeError(f"vscreen start: {r.stderr.strip()}")
        wait_for("running", lambda: status(args.bin, sock)["state"] == "running", timeout=30)
        s0 = status(args.bin, sock)
        p0 = page_ticks(driver) if driver else None
        load0 = os.getloadavg()[0]
        time.sleep(args.seconds)
        s1 = status(args.bin, sock)
        load1 = os.getloadavg()[0]
        if driver:
            p1 = page_ticks(driver)
            live = {"page_ticks_before": p0, "page_ticks_after": p1}
            if p0 == p1:
                raise RuntimeError(f"the page was not live: its tick counter stayed at {p0}")
        j = s1["jitter"]
        # the window's own histogram (the loop's buckets: 10, 20, 50, 100, 200, 500 us, ...)
        le_us = [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000, 100000, float("inf")]
        d = [b - a for a, b in zip(s0["jitter"]["le_counts"], s1["jitter"]["le_counts"])]
        win_p99 = next((le for le, c in zip(le_us, d) if d[-1] and c >= 0.99 * d[-1]), None)
        return {
            "with_page": with_page, "state": s1["state"], "fault": s1["fault"],
            "loop_p99_us": j["p99_ns"] / 1e3, "loop_p50_us": j["p50_ns"] / 1e3, "loop_max_us": j["max_ns"] / 1e3,
            "loop_ticks": j["count"], "window_ticks": d[-1], "window_p99_le_us": win_p99,
            "window_overruns": s1["overruns"] - s0["overruns"], "load": [round(load0, 2), round(load1, 2)], **(live or {}),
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
    for tool in ["cyclictest", args.chromium, args.chromedriver]:
        if not shutil.which(tool):
            print(f"hmi_page: {tool} is missing", file=sys.stderr)
            return 1
    os.makedirs(args.out, exist_ok=True)
    print(f"hmi_page: {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}, {os.cpu_count()} CPUs, "
          f"load {' '.join(f'{x:.2f}' for x in os.getloadavg())}, {args.seconds:.0f} s per run", flush=True)
    rows = []
    for rnd in range(1, args.rounds + 1):
        for rate in [int(r) for r in args.rates.split(",")]:
            cyc = cyclictest_p99_us(1_000_000 // rate, args.seconds)
            for with_page in (False, True):
                m = daemon_run(args, rate, with_page, args.out)
                m |= {"round": rnd, "rate_hz": rate, "utc": time.strftime("%H:%M:%S", time.gmtime()),
                      "cyclictest_p99_us": cyc["p99_us"], "cyclictest_max_us": cyc["max_us"],
                      "ratio": round(m["loop_p99_us"] / cyc["p99_us"], 2) if cyc["p99_us"] else None}
                rows.append(m)
                print(json.dumps(m), flush=True)
    print("\nround rate  page   cyclictest p99   loop p99 (p50, max)        ratio  window p99<=  overruns  load")
    for m in rows:
        print(f"{m['round']:>5} {m['rate_hz']:>4}  {'open' if m['with_page'] else 'none':5} "
              f"{m['cyclictest_p99_us']:8.0f} us   {m['loop_p99_us']:8.1f} us ({m['loop_p50_us']:.1f}, {m['loop_max_us']:.0f})"
              f"   {m['ratio']:5.2f}  {m['window_p99_le_us']} us  {m['window_overruns']:>8}  {m['load'][0]}-{m['load'][1]}")
    with open(os.path.join(args.out, "hmi_page.json"), "w") as f:
        json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
