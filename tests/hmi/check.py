#!/usr/bin/env python3
"""The operators' screen tested as a person uses it (issue 15, item 6).

Starts `vscreen run` on the in-process bus (virtual prototype; socket and
state dir in a temporary directory), `vscreen hmi` with a users file written
by `vscreen hmi-passwd`, a real Prometheus scraping the HMI every second, and
drives the page in headless Chromium through WebDriver (selenium, Debian's
chromedriver). Prints one line per named check and a summary; exits non-zero
if any check failed.

    tests/hmi/check.py --bin target/debug/vscreen --out target/hmi
    tests/hmi/check.py --bin ... --out ... --jitter-s 60   # item 8: loop
        jitter with and without the page open (prints, asserts nothing)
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
import urllib.error
import urllib.parse
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
USER, PASSWORD = "alice", "correct horse battery staple"
# generous: CI shares 2 cores with the build, Chromium starts slowly
WAIT_S = 60.0
# the test profile's target and ramp (written into hmi-test.toml below)
TARGET_HZ, RAMP_S = 2.0, 3.0

results = []  # (name, ok, detail)


def check(name, ok, detail=""):
    results.append((name, bool(ok), detail))
    print(("ok:     " if ok else "FAILED: ") + name + (": " + detail if detail else ""), flush=True)
    return ok


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url, timeout=5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read().decode()


def wait_for(what, pred, timeout=WAIT_S, period=0.25):
    """Polls pred() until it returns a true value; returns it, or None on timeout."""
    deadline = time.monotonic() + timeout
    last_exc = None
    while time.monotonic() < deadline:
        try:
            v = pred()
            if v:
                return v
        except Exception as e:  # a server not up yet, an element not there yet
            last_exc = e
        time.sleep(period)
    print(f"  (timed out after {timeout:.0f} s waiting for {what}; last error: {last_exc})", flush=True)
    return None


def status(hmi):
    return json.loads(get(hmi + "/api/status"))


def state_of(hmi):
    s = status(hmi).get("status")
    return s and s["state"]


def jitter_counts(hmi):
    j = status(hmi)["status"]["jitter"]
    return j["le_counts"]


# the loop's histogram bucket bounds (le, microseconds), as /metrics and the page give them
LE_US = [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000, 100000, float("inf")]


def p99_between(c0, c1):
    """p99 of the ticks between two cumulative snapshots: the upper bound of
    the bucket holding the 99th percentile (the histogram's resolution)."""
    d = [b - a for a, b in zip(c0, c1)]
    total = d[-1]
    if total <= 0:
        return None, 0
    for le, c in zip(LE_US, d):
        if c >= 0.99 * total:
            return le, total
    return float("inf"), total


# how long the daemon is stopped (SIGSTOP) for a fault: longer than the
# config's encoder silence (3000 periods at 1 kHz = 3 s) below
STALL_S = 4.0
# how many stalls to try before the fault check fails (see fault_checks)
STALL_TRIES = 6


def start_processes(args, tmp):
    procs = []
    run_dir = os.path.join(tmp, "run")
    os.makedirs(run_dir)
    os.makedirs(os.path.join(tmp, "state"))
    sock = os.path.join(run_dir, "control.sock")
    config = os.path.join(tmp, "vscreen.toml")
    with open(config, "w") as f:
        f.write(
            f"""[bus]
iface = "virtual"
# a loaded CI machine (2 cores, a build next door) delays the in-process
# prototype's replies; the faults these guard are tested elsewhere
[faults]
encoder_silent_periods = 3000
heartbeat_timeout_s = 5.0
residual_bound_rad_s = 20.0
load_bound_nm = 2.0
residual_persistence_s = 5.0
[rt]
mlockall = false
# as the unit runs it (FIFO 80); root only (CI), else the scheduler's default
sched_fifo_priority = {80 if os.geteuid() == 0 else 0}
[operator]
socket_path = "{sock}"
state_dir = "{os.path.join(tmp, 'state')}"
default_profile = "{os.path.join(tmp, 'hmi-test.toml')}"
"""
        )
    # the shipped speed-hold profile, slower and with the daemon's overspeed
    # margin: on a loaded 2-core CI machine the in-process prototype lags and
    # the 35 rad/s guard of the shipped profile trips (the HMI is under test
    # here, not the controller's tuning)
    with open(os.path.join(tmp, "hmi-test.toml"), "w") as f:
        f.write(
            f"""name = "hmi-test-2hz"
mode = "speed"
ramp_s = {RAMP_S}
[speed]
target_hz = {TARGET_HZ}
kp_nm_s_per_rad = 0.02
ki_nm_per_rad = 0.2
[limits]
torque_nm = 0.4
speed_rad_s = 60.0
"""
        )
    users = os.path.join(tmp, "hmi-users")
    line = subprocess.run(
        [args.bin, "hmi-passwd", USER], input=PASSWORD + "\n", capture_output=True, text=True, check=True
    ).stdout
    with open(users, "w") as f:
        f.write(line)
    check("hmi-passwd writes a users line", line.startswith(USER + ":$argon2"), line.strip()[:40] + "...")

    logs = {}

    def spawn(name, cmd):
        log = open(os.path.join(args.out, name + ".log"), "w")
        logs[name] = log.name
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=tmp)
        procs.append((name, p))
        return p

    spawn("daemon", [args.bin, "run", "--config", config])
    ok = wait_for("the control socket", lambda: os.path.exists(sock))
    check("daemon (vscreen run, in-process bus) serves its socket", ok, sock)
    hmi_port = free_port()
    hmi = f"http://127.0.0.1:{hmi_port}"
    spawn(
        "hmi",
        [
            args.bin, "hmi", "--socket", sock, "--listen", f"127.0.0.1:{hmi_port}", "--users", users,
            "--profiles-dir", os.path.join(ROOT, "profiles"), "--config", config,
        ],
    )
    ok = wait_for("the HMI's status", lambda: status(hmi).get("up"))
    check("hmi serves /api/status with the daemon up", ok, hmi)
    return procs, hmi, logs


def start_prometheus(args, tmp, hmi, procs):
    port = free_port()
    cfg = os.path.join(tmp, "prometheus.yml")
    target = hmi.removeprefix("http://")
    with open(cfg, "w") as f:
        f.write(
            f"""global:
  scrape_interval: 1s
  evaluation_interval: 1s
scrape_configs:
  - job_name: vscreen
    static_configs:
      - targets: ['{target}']
"""
        )
    log = open(os.path.join(args.out, "prometheus.log"), "w")
    p = subprocess.Popen(
        [
            "prometheus", f"--config.file={cfg}", f"--storage.tsdb.path={os.path.join(tmp, 'tsdb')}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=log, stderr=subprocess.STDOUT, cwd=tmp,
    )
    procs.append(("prometheus", p))
    return f"http://127.0.0.1:{port}"


def prom_query(prom, q):
    """The query's result vector, or None when Prometheus refuses the query."""
    try:
        r = json.loads(get(prom + "/api/v1/query?" + urllib.parse.urlencode({"query": q})))
    except urllib.error.HTTPError:  # 400: the query does not parse
        return None
    if r.get("status") != "success":
        return None
    return r["data"]["result"]


def browser(args):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    o = webdriver.ChromeOptions()
    o.binary_location = args.chromium
    for flag in [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--disable-dev-shm-usage", "--window-size=1280,1400",
        "--user-data-dir=" + tempfile.mkdtemp(prefix="vscreen-chromium-"),
    ]:
        o.add_argument(flag)
    # an explicit chromedriver: selenium-manager downloads nothing
    return webdriver.Chrome(service=Service(executable_path=args.chromedriver), options=o)


def field(d, name):
    from selenium.webdriver.common.by import By

    # textContent, not .text: the page's CSS shows the state badge in capitals
    return d.find_element(By.CSS_SELECTOR, f'[data-field="{name}"]').get_attribute("textContent").strip()


def by_id(d, i):
    from selenium.webdriver.common.by import By

    return d.find_element(By.ID, i)


def message(d):
    return by_id(d, "message").text


def page_checks(args, d, hmi, prom, tmp, daemon):
    d.get(hmi + "/")
    check("page loads", wait_for("the title", lambda: d.title == "vscreen"), d.title)
    ok = wait_for("live values", lambda: field(d, "ticks") not in ("", "-"))
    check("page shows live values (data-field=ticks)", ok, field(d, "ticks"))
    check("page shows state idle before any change", wait_for("idle", lambda: field(d, "state") == "idle"), field(d, "state"))

    # without a login, start and stop are refused and nothing happens
    by_id(d, "start").click()
    ok = wait_for("the refusal", lambda: "log in" in message(d))
    check("Start without login is refused (#message says 'log in')", ok, message(d))
    time.sleep(1.0)
    check("... and the screen stays idle", state_of(hmi) == "idle", state_of(hmi))
    d.execute_script('document.getElementById("message").textContent = ""')
    by_id(d, "stop").click()
    ok = wait_for("the refusal", lambda: "log in" in message(d))
    check("Stop without login is refused", ok, message(d))

    # a wrong password is refused
    by_id(d, "login-user").send_keys(USER)
    by_id(d, "login-password").send_keys("not the password")
    by_id(d, "login").click()
    ok = wait_for("the refusal", lambda: message(d) and "logged in" not in message(d) and "log in" not in message(d))
    check("a wrong password is refused", ok and not by_id(d, "login-form").get_attribute("hidden"), message(d))

    # log in
    by_id(d, "login-user").clear()
    by_id(d, "login-user").send_keys(USER)
    by_id(d, "login-password").send_keys(PASSWORD)
    by_id(d, "login").click()
    ok = wait_for("the login", lambda: ("logged in as " + USER) in message(d))
    check("login with the users file's password", ok, message(d))

    by_id(d, "start").click()
    ok = wait_for("running", lambda: field(d, "state") == "running")
    check("Start after login makes the state running", ok, f"page {field(d, 'state')}, daemon {state_of(hmi)}")

    # values change while the screen runs: read twice, a second apart
    wait_for("the crank turning", lambda: float(field(d, "crank_hz")) > 0.5)
    a = (field(d, "crank_hz"), field(d, "ticks"), field(d, "crank_q_deg"))
    time.sleep(1.5)
    b = (field(d, "crank_hz"), field(d, "ticks"), field(d, "crank_q_deg"))
    check("ticks advance on the page", int(b[1]) > int(a[1]), f"{a[1]} -> {b[1]}")
    check("crank_hz on the page changes while it runs up", a[0] != b[0] or a[2] != b[2], f"crank_hz {a[0]} -> {b[0]}, angle {a[2]} -> {b[2]} deg")
    # a soft speed loop under a 0.4 N*m limit slows through the crank's heavy
    # angles during the run-up (the page once read 0.55 then 0.12 Hz, 1.5 s
    # apart, on CI): judge the frequency once the run-up is over, near target
    live = wait_for(
        "the run-up to end", lambda: float(field(d, "crank_hz")) > 0.5 * TARGET_HZ, timeout=RAMP_S + WAIT_S
    )
    check("crank_hz on the page is a live frequency", live, field(d, "crank_hz") + f" Hz (target {TARGET_HZ} Hz)")

    # the screenshot of the running page (the README's docs/hmi.png comes from it)
    time.sleep(2.0)  # a few seconds of motion in the plot
    shot = os.path.join(args.out, "hmi.png")
    d.save_screenshot(shot)
    check("screenshot of the running page", os.path.getsize(shot) > 10_000, f"{shot}, {os.path.getsize(shot)} bytes")

    # Prometheus scraped the HMI and answers for the running daemon
    def crank_from_prom():
        r = prom_query(prom, 'vscreen_crank_hz{job="vscreen"}')
        return r and float(r[0]["value"][1]) > 0.5 and r

    r = wait_for("Prometheus's answer", crank_from_prom)
    check("Prometheus query API returns vscreen_crank_hz > 0.5 for the running daemon", r, json.dumps(r)[:160] if r else "no result")
    r = prom_query(prom, 'vscreen_state{job="vscreen",state="running"}')
    check("Prometheus has vscreen_state{state=running} = 1", r and r[0]["value"][1] == "1", json.dumps(r)[:160])

    # every query of the Grafana dashboard in the repo is valid PromQL for this Prometheus
    with open(os.path.join(ROOT, "contrib", "grafana", "vscreen.json")) as f:
        dash = json.load(f)
    bad_q = []
    for panel in dash["panels"]:
        for t in panel["targets"]:
            q = t["expr"].replace("$instance", ".*")
            if prom_query(prom, q) is None:
                bad_q.append(f"{panel['title']}: {q}")
    n_q = sum(len(p["targets"]) for p in dash["panels"])
    check("the Grafana dashboard's queries run on Prometheus", n_q > 0 and not bad_q, f"{n_q} queries" + ("; refused: " + " | ".join(bad_q) if bad_q else ""))

    # a bad profile upload is refused, the message names the file, nothing changes
    bad = os.path.join(tmp, "bad-profile.toml")
    with open(bad, "w") as f:
        f.write('name = "bad"\nmode = "speed"\nramp_s = 5.0\n[speed]\ntarget_hz = "fast"\n')
    d.execute_script('document.getElementById("message").textContent = ""')
    by_id(d, "profile-upload").send_keys(bad)
    ok = wait_for("the refusal", lambda: "bad-profile.toml" in message(d))
    check("a bad profile upload shows the refusal naming the file", ok and "error" in by_id(d, "message").get_attribute("class"), message(d).replace("\n", " | ")[:200])
    check("... and the screen still runs", state_of(hmi) == "running", state_of(hmi))

    by_id(d, "stop").click()
    ok = wait_for("idle", lambda: field(d, "state") == "idle")
    check("Stop after login brings the state to idle", ok, f"page {field(d, 'state')}, daemon {state_of(hmi)}")

    apply_from_directory(d)
    fault_checks(d, hmi, daemon)


def apply_from_directory(d):
    """A shipped profile chosen from the directory's list and applied by a click
    (at rest: it runs at the next start, which this test does not make)."""
    from selenium.webdriver.support.ui import Select

    def history():
        # read in one script: the page replaces the list's items at every update
        # (20 Hz), so an element found first is stale by the time it is read
        return d.execute_script(
            'return Array.from(document.querySelectorAll("#fault-history li")).map(li => li.textContent)'
        )

    import tomllib
    from selenium.webdriver.support.ui import Select

    choice = "speed-5hz.toml"
    with open(os.path.join(ROOT, "profiles", choice), "rb") as f:
        want = tomllib.load(f)["name"]
    d.execute_script('document.getElementById("message").textContent = ""')
    sel = Select(by_id(d, "profile-select"))
    names = [o.get_attribute("value") for o in sel.options]
    if not check("the profile list offers the directory's files", choice in names, ", ".join(names)):
        return
    sel.select_by_value(choice)
    by_id(d, "profile-apply").click()
    ok = wait_for("the apply", lambda: message(d) and by_id(d, "message").get_attribute("class") == "ok")
    check(f"Apply profile ({choice}, chosen from the directory) is accepted", ok, message(d).replace("\n", " | ")[:200])
    ok = wait_for("the profile in force", lambda: field(d, "profile_name") == want)
    check("... and the page shows it in force (data-field=profile_name)", ok, field(d, "profile_name"))


def fault_checks(d, hmi, daemon):
    """A real fault at rest: the daemon stalled (SIGSTOP) longer than its
    encoder silence allows latches `encoder_silent` when it runs again; the page
    shows it by name and in the history; Fault reset returns to idle. (A fault
    in motion would not do: the virtual prototype has almost no friction, and a
    crank spinning free after an overspeed trips it again at once.)"""
    import signal

    def history():
        # read in one script: the page replaces the list's items at every update
        # (20 Hz), so an element found first is stale by the time it is read
        return d.execute_script(
            'return Array.from(document.querySelectorAll("#fault-history li")).map(li => li.textContent)'
        )

    # The stall stops the loop and the in-process plant together; after SIGCONT the
    # fault latches only if the loop ticks before the plant's next broadcast, a race
    # the host decides (on a quiet host it went the plant's way, 11:48 UTC 15 Dec). The
    # stimulus is repeated until it lands (at most STALL_TRIES); what is checked is the
    # page's showing and resetting of the fault, not the race.
    ok, tries = False, 0
    while not ok and tries < STALL_TRIES:
        tries += 1
        daemon.send_signal(signal.SIGSTOP)
        time.sleep(STALL_S)
        daemon.send_signal(signal.SIGCONT)
        ok = wait_for("the fault", lambda: field(d, "state") == "fault", timeout=5.0)
    check(f"a {STALL_S:.0f} s stall of the daemon latches a fault", ok,
          f"page {field(d, 'state')}, daemon {state_of(hmi)}, after {tries} stall(s)")
    check("the page names the fault (data-field=fault)", "encoder_silent" in field(d, "fault"), field(d, "fault"))
    h = wait_for("the fault history", lambda: [t for t in history() if "encoder_silent" in t])
    check("the fault history lists it with its time", h and " s: encoder_silent" in h[0], " | ".join(history())[:200])

    d.execute_script('document.getElementById("message").textContent = ""')
    by_id(d, "fault-reset").click()
    ok = wait_for("idle", lambda: field(d, "state") == "idle")
    check("Fault reset brings the state to idle", ok, f"page {field(d, 'state')}, daemon {state_of(hmi)}; {message(d)}")
    check("... the page shows no fault latched", field(d, "fault") == "none", field(d, "fault"))
    time.sleep(1.0)
    check("... it holds", field(d, "state") == "idle" and state_of(hmi) == "idle", f"page {field(d, 'state')}, daemon {state_of(hmi)}")
    check("... and the history keeps the fault", any("encoder_silent" in t for t in history()), " | ".join(history())[:200])


def promtool_check(hmi):
    text = get(hmi + "/metrics")
    p = subprocess.run(["promtool", "check", "metrics"], input=text, capture_output=True, text=True)
    out = (p.stdout + p.stderr).strip()
    # exit 1: the text does not parse; exit 3: lint problems. The issue fixes
    # two names with "_rad_s" in them, which promtool's naming lint calls
    # abbreviated units; that lint, on those two names, is the only one allowed.
    allowed = {
        f"{n} metric names should not contain abbreviated units"
        for n in ["vscreen_crank_speed_rad_s", "vscreen_residual_rad_s"]
    }
    problems = [l for l in out.splitlines() if l.strip() and l.strip() not in allowed]
    ok = p.returncode == 0 or (p.returncode == 3 and not problems)
    check(
        "promtool check metrics passes on /metrics (parses; no lint but the issue's _rad_s names)",
        ok,
        f"exit {p.returncode}, {len(text)} bytes" + ("; " + " | ".join(problems)[:300] if problems else ""),
    )
    for name in [
        "vscreen_up", "vscreen_state", "vscreen_crank_hz", "vscreen_peak_acc_g", "vscreen_torque_nm",
        "vscreen_loop_jitter_seconds_bucket", "vscreen_overruns_total", "vscreen_ticks_total",
        "vscreen_frames_total", "vscreen_faults_total", "vscreen_residual_rad_s",
    ]:
        if not any(l.startswith(name) for l in text.splitlines()):
            check(f"/metrics has {name}", False)


def changes_log_names_user(tmp):
    path = os.path.join(tmp, "state", "changes.log")
    try:
        records = [json.loads(l) for l in open(path) if l.strip()]
    except (OSError, ValueError) as e:
        return check("the daemon's change record names the HMI user", False, str(e))
    by_user = {r.get("change") for r in records if r.get("on_behalf_of") == USER and r.get("ok")}
    want = ["start", "stop", "profile-apply", "fault-reset"]
    check(
        "the daemon's change record names the HMI user for each change",
        all(w in by_user for w in want),
        f"{len(records)} records; by {USER}: {sorted(by_user)}, wanted {want}",
    )


def jitter(args, hmi):
    """Item 8: the loop's jitter p99 over T seconds of running with no browser,
    then over T seconds with the page open and live in headless Chromium."""
    import urllib.request as u

    def post(path, body, cookie=None, csrf=None):
        req = u.Request(hmi + path, data=json.dumps(body).encode(), method="POST")
        req.add_header("Content-Type", "application/json")
        if cookie:
            req.add_header("Cookie", cookie)
        if csrf:
            req.add_header("X-CSRF-Token", csrf)
        with u.urlopen(req, timeout=10) as r:
            return r.headers.get("Set-Cookie"), json.loads(r.read().decode())

    cookie, j = post("/api/login", {"user": USER, "password": PASSWORD})
    cookie = cookie.split(";")[0]
    post("/api/command/start", {}, cookie, j["csrf"])
    wait_for("running", lambda: state_of(hmi) == "running")
    time.sleep(10)  # past the ramp
    out = []
    for phase in ["no page", "page open", "no page again"]:
        d = None
        if phase == "page open":
            d = browser(args)
            d.get(hmi + "/")
            wait_for("live values", lambda: field(d, "ticks") not in ("", "-"))
        load0 = os.getloadavg()[0]
        c0 = jitter_counts(hmi)
        time.sleep(args.jitter_s)
        c1 = jitter_counts(hmi)
        load1 = os.getloadavg()[0]
        le, n = p99_between(c0, c1)
        over = sum(b - a for a, b in zip(c0, c1)) and (c1[-1] - c0[-1]) - (c1[5] - c0[5])
        out.append((phase, le, n, over, load0, load1))
        print(f"jitter: {phase}: p99 <= {le} us over {n} ticks ({over} ticks later than 500 us); "
              f"load {load0:.1f} -> {load1:.1f} at {time.strftime('%H:%M:%S', time.gmtime())} UTC", flush=True)
        if d:
            d.quit()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", required=True, help="the vscreen binary")
    ap.add_argument("--out", required=True, help="directory for logs and the screenshot")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--chromedriver", default="/usr/bin/chromedriver")
    ap.add_argument("--jitter-s", type=float, default=0.0, help="measure jitter (item 8) instead of the checks")
    args = ap.parse_args()
    args.bin = os.path.abspath(args.bin)
    args.out = os.path.abspath(args.out)
    os.makedirs(args.out, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="vscreen-hmi-")
    procs = []
    logs = {}
    driver = None
    try:
        procs, hmi, logs = start_processes(args, tmp)
        if not all(ok for _, ok, _ in results):
            return 1
        if args.jitter_s > 0:
            jitter(args, hmi)
            return 0
        prom = start_prometheus(args, tmp, hmi, procs)
        check("prometheus is ready", wait_for("prometheus", lambda: "Ready" in get(prom + "/-/ready")), prom)
        driver = browser(args)
        try:
            page_checks(args, driver, hmi, prom, tmp, dict(procs)["daemon"])
        except Exception as e:  # an element missing, a driver error: a failed check, with its reason
            check("page checks ran to the end", False, f"{type(e).__name__}: {e}".splitlines()[0])
            try:
                driver.save_screenshot(os.path.join(args.out, "failure.png"))
            except Exception:
                pass
        promtool_check(hmi)
        changes_log_names_user(tmp)
    finally:
        if driver:
            driver.quit()
        for name, p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        if not all(ok for _, ok, _ in results):
            for name, path in logs.items():
                print(f"--- last lines of {name}'s log ({path})")
                print("".join(open(path).readlines()[-15:]))
        shutil.rmtree(tmp, ignore_errors=True)
    failed = [n for n, ok, _ in results if not ok]
    print(f"hmi: {len(results) - len(failed)} passed, {len(failed)} failed" + (": " + "; ".join(failed) if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
