#!/bin/bash
# The systemd guest's test driver (tests/systemd-vm, issue 18), run by
# vmtest.service at every boot of the image. Boot 1 installs the Debian package
# the way the README says (apt-get install ./...deb, offline), checks what its
# maintainer scripts did under this systemd, sets up the bench rig with the
# README's commands and runs the checks that need one boot; it ends with a
# reboot. Boot 2 checks what must survive the reboot, the crash-loop limit, the
# sandbox and `apt-get remove` under systemd, then powers off. Every check is a line "name<TAB>ok|fail<TAB>detail" in
# checks.txt; the host turns them, and its own checks of the CAN capture, into
# summary.json. At the end of each boot /var/tmp/vmtest-out is written as a tar
# to the results disk (/dev/vdb).
set -u
OUT=/var/tmp/vmtest-out
mkdir -p "$OUT"
STAGE=$(cat /var/lib/vmtest-stage 2>/dev/null || echo 1)
exec >>"$OUT/stage$STAGE.log" 2>&1
SOCK=/run/vscreen/control.sock
PROFILE=/etc/vscreen/profiles/vm-hold-2hz.toml

up() { cut -d' ' -f1 /proc/uptime; }
log() { echo "[$(up)] $*"; echo "vmtest[$STAGE]: $*" > /dev/console; }
check() { # check NAME ok|fail DETAIL (one line: apt's progress output has CRs)
    local d; d=$(printf '%s' "$3" | tr '\r\n\t' '   ')
    printf '%s\t%s\t%s\n' "$1" "$2" "$d" >> "$OUT/checks.txt"
    log "CHECK $1: $2: $d"
}
check_if() { # check_if NAME DETAIL -- COMMAND...: ok when the command succeeds
    local name=$1 detail=$2; shift 3
    if "$@"; then check "$name" ok "$detail"; else check "$name" fail "$detail"; fi
}
mark() { # a marker frame (extended id 0x1FFFFFF0, ASCII tag) and an events line
    cansend vcan0 "1FFFFFF0#$(printf '%s' "$1" | od -An -tx1 | tr -d ' \n')" 2>/dev/null
    echo "$(up) $1" >> "$OUT/events.txt"
}
prop() { systemctl show -p "$2" --value "$1"; }
wait_for() { # wait_for SECONDS COMMAND...: poll every 0.2 s
    local n=$(( $1 * 5 )); shift
    while [ $n -gt 0 ]; do "$@" && return 0; sleep 0.2; n=$((n - 1)); done
    return 1
}
is_running() { [ "$(prop vscreen ActiveState)/$(prop vscreen SubState)" = active/running ]; }
as() { local u=$1; shift; timeout 20 runuser -u "$u" -- "$@"; }
status_json() { timeout 20 vscreen status --json --socket "$SOCK"; }
finish() { # ship the results, then end this boot
    log "stage $STAGE done"
    journalctl -b -o short-monotonic --no-pager > "$OUT/journal-boot$STAGE.txt" 2>&1
    sync
    tar -C "$OUT" -cf /dev/vdb . && sync
    if [ "$1" = reboot ]; then systemctl reboot --no-block; else systemctl poweroff --no-block; fi
    exit 0
}
state_of() { # the state, fault and profile of a status --json reply, one line
    tr -d '\n' < "$1" | grep -oE '"(state|fault|profile_name)": *("[^"]*"|\{[^}]*\}|null)' | tr '\n' ' '
}
reset_if_faulted() { # reset_if_faulted USER WHY: a latched fault is reset by an operator (reported)
    status_json > "$OUT/status-pre-reset.json" 2>&1
    if grep -q '"state": *"fault"' "$OUT/status-pre-reset.json"; then
        echo "fault before $2: $(state_of "$OUT/status-pre-reset.json")" >> "$OUT/faults-reset.txt"
        log "fault latched before $2: $(state_of "$OUT/status-pre-reset.json"); $1 resets it"
        as "$1" vscreen fault-reset --socket "$SOCK" >> "$OUT/faults-reset.txt" 2>&1
    fi
}
capture() { # candump of everything on vcan0 in this boot
    wait_for 30 ip link show vcan0 >/dev/null 2>&1
    candump -L vcan0 > "$OUT/capture-boot$STAGE.log" &
    sleep 0.3
}

log "stage $STAGE at uptime $(up) s"
echo "boot${STAGE}_uptime_at_test_s $(up)" >> "$OUT/times.txt"
systemd-analyze time >> "$OUT/times.txt" 2>&1 || true
systemd-analyze blame --no-pager 2>/dev/null | head -n 15 > "$OUT/blame-boot$STAGE.txt"

if [ "$STAGE" = 1 ]; then
    # ------------------------------------------------------------ boot 1
    # The 90 s wait of a minimal root was dev-ttyS0.device (wanted by
    # serial-getty@ttyS0), which nothing tagged: udev is in the image now.
    check_if "boot: /dev/ttyS0 is a device unit (no 90 s job timeout)" \
        "dev-ttyS0.device $(prop dev-ttyS0.device ActiveState); test unit started at uptime $(up) s" \
        -- [ "$(prop dev-ttyS0.device ActiveState)" = active ]

    useradd -m alice && useradd -m bob
    { read -r deb_name; read -r deb_version; } < /opt/vmtest/package.txt
    log "install: the README's package install (/opt/vmtest/install-package.sh: $deb_name)"
    (cd /opt/vscreen-src && bash -ex /opt/vmtest/install-package.sh) > "$OUT/install-package.log" 2>&1
    rc=$?
    check_if "package: the README's apt-get install ./$deb_name succeeds (offline, the guest's apt)" \
        "exit $rc; $(grep -E '^(vscreen: |W: |E: )' "$OUT/install-package.log" | cut -c1-160 | tr '\n' '|')" -- [ $rc = 0 ]
    if [ $rc != 0 ]; then
        tail -n 15 "$OUT/install-package.log" | sed 's/^/vmtest[1]: install: /' > /dev/console
        finish poweroff   # nothing else can be judged
    fi
    # What the maintainer scripts did under this systemd (PID 1), before any
    # README step after the install touches the system.
    got_version=$(dpkg-query -W -f='${Version} ${Status}' vscreen 2>&1)
    {
        echo "package_file $deb_name"
        echo "package_version $(dpkg-query -W -f='${Version}' vscreen 2>&1)"
        vscreen --version | sed 's/^/version_line /'
    } > "$OUT/package.txt"
    check_if "package: installed version is the one built ($deb_version)" \
        "dpkg: $got_version; $(vscreen --version | head -n 2 | tr '\n' ' '); /usr/bin/vscreen from $(dpkg -S /usr/bin/vscreen 2>&1)" \
        -- [ "$got_version" = "$deb_version install ok installed" ]
    procs=$(pgrep -a -f '^/usr/bin/vscreen' | tr '\n' ' ')
    check_if "package: postinst enabled vscreen.service under systemd and started nothing" \
        "vscreen: $(systemctl is-enabled vscreen 2>&1)/$(prop vscreen ActiveState) (unit $(prop vscreen FragmentPath)); vscreen-plant: $(systemctl is-enabled vscreen-plant 2>&1)/$(prop vscreen-plant ActiveState); vscreen-hmi: $(systemctl is-enabled vscreen-hmi 2>&1)/$(prop vscreen-hmi ActiveState); processes: ${procs:-none}" \
        -- [ "$(systemctl is-enabled vscreen)/$(prop vscreen ActiveState)/$(systemctl is-enabled vscreen-plant)/$(prop vscreen-plant ActiveState)/$(systemctl is-enabled vscreen-hmi)/$(prop vscreen-hmi ActiveState)/${procs:-none}" \
            = "enabled/inactive/disabled/inactive/disabled/inactive/none" ]
    check_if "package: sysusers made user vscreen, groups vscreen-status and vscreen-operator" \
        "$(id vscreen 2>&1); $(getent group vscreen-status vscreen-operator | tr '\n' ' '); shell $(getent passwd vscreen | cut -d: -f7)" \
        -- sh -c 'id -nG vscreen | tr " " "\n" | grep -qx vscreen-status && getent group vscreen-operator >/dev/null && getent passwd vscreen | grep -qE "/(nologin|false)$"'
    # (and one tmpfiles.d file: cargo-deb once shipped copies of it per unit)
    tmpf=$(dpkg -L vscreen | grep 'tmpfiles.d/.' | tr '\n' ' ')
    check_if "package: tmpfiles made /etc/vscreen/profiles (0755 root root), from one tmpfiles.d file" \
        "$(stat -c '%A %U %G %n' /etc/vscreen/profiles 2>&1); the package's tmpfiles.d: $tmpf" \
        -- [ "$(stat -c '%a %U %G' /etc/vscreen/profiles 2>/dev/null)/$tmpf" = "755 root root//usr/lib/tmpfiles.d/vscreen.conf " ]

    log "install: the README's after-install and bench-rig commands (/opt/vmtest/install-setup.sh)"
    (cd /opt/vscreen-src && bash -ex /opt/vmtest/install-setup.sh) > "$OUT/install.log" 2>&1
    rc=$?
    check_if "install: the README's after-install and bench-rig commands succeed" "exit $rc (install.log)" -- [ $rc = 0 ]
    if [ $rc != 0 ]; then
        tail -n 15 "$OUT/install.log" | sed 's/^/vmtest[1]: install: /' > /dev/console
        finish poweroff   # nothing else can be judged
    fi
    capture
    mark BOOT1
    wait_for 60 is_running
    check_if "vscreen-plant.service runs beside vscreen.service" \
        "vscreen-plant $(prop vscreen-plant ActiveState)/$(prop vscreen-plant SubState), vscreen $(prop vscreen ActiveState)/$(prop vscreen SubState)" \
        -- [ "$(prop vscreen-plant SubState)" = running ]
    check_if "vcan0 up, from the shipped networkd files" "$(ip -br link show vcan0 2>&1); networkd: $(networkctl list --no-pager 2>/dev/null | grep vcan0 | tr -s ' ')" \
        -- sh -c 'ip link show vcan0 | grep -q "UP"'

    # Active only after READY=1. For Type=notify, systemd enters "active" when
    # READY=1 arrives (logged "Started"); the daemon sends it once its loop ticks
    # (src/operator/notify.rs), after its real-time set-up (logged by the loop
    # thread). So: exec -> set-up logged -> active, in that order, in one start.
    systemctl stop vscreen
    systemctl start vscreen
    PID=$(prop vscreen MainPID)
    t_exec=$(prop vscreen ExecMainStartTimestampMonotonic)
    t_active=$(prop vscreen ActiveEnterTimestampMonotonic)
    t_rt=$(journalctl _PID="$PID" -b -o short-monotonic --no-pager | grep "real-time: SCHED_FIFO priority" | tail -n 1 | sed 's/^\[ *\([0-9.]*\)\].*/\1/')
    echo "exec_to_active_s $(awk -v a="$t_exec" -v b="$t_active" 'BEGIN { print (b - a) / 1e6 }')" >> "$OUT/times.txt"
    check_if "unit active only after READY=1" \
        "Type=$(prop vscreen Type) NotifyAccess=$(prop vscreen NotifyAccess); exec at $(awk -v a="$t_exec" 'BEGIN { printf "%.3f", a / 1e6 }') s, loop set-up logged at ${t_rt:-never} s, active at $(awk -v a="$t_active" 'BEGIN { printf "%.3f", a / 1e6 }') s (monotonic)" \
        -- awk -v e="$t_exec" -v a="$t_active" -v r="${t_rt:-1e99}" 'BEGIN { exit !(e > 0 && r * 1e6 > e && a >= r * 1e6) }'

    # SCHED_FIFO at the unit's priority on the loop thread.
    : > "$OUT/sched.txt"
    for t in /proc/$PID/task/*; do
        tid=${t##*/}
        echo "$tid $(cat "$t/comm") $(chrt -p "$tid" | tr '\n' ' ')" >> "$OUT/sched.txt"
    done
    loop=$(grep '^[0-9]* vscreen-loop ' "$OUT/sched.txt")
    check_if "loop thread under SCHED_FIFO at the unit's priority (80)" "${loop:-no vscreen-loop thread}; unit CPUSchedulingPriority=$(prop vscreen CPUSchedulingPriority)" \
        -- sh -c "echo '$loop' | grep -q 'SCHED_FIFO.*priority: 80'"
    memlock=$(grep -c "memory locked (mlockall)" <(journalctl -u vscreen -b --no-pager))
    check_if "memory locked under the unit's LimitMEMLOCK" "$memlock 'memory locked' lines; VmLck $(grep VmLck /proc/$PID/status | tr -s ' ')" \
        -- [ "$memlock" -gt 0 ]

    # The operator groups on the control socket.
    ls -l "$SOCK" > "$OUT/socket.txt" 2>&1; id alice bob >> "$OUT/socket.txt"
    as alice vscreen profile apply "$PROFILE" --socket "$SOCK" > "$OUT/alice-apply.txt" 2>&1
    rc=$?
    check_if "a vscreen-operator member applies a profile" "alice: exit $rc: $(tr '\n' ' ' < "$OUT/alice-apply.txt")" -- [ $rc = 0 ]
    as bob vscreen profile apply "$PROFILE" --socket "$SOCK" > "$OUT/bob-apply.txt" 2>&1
    rc=$?
    check_if "a user in neither group is refused" "bob: exit $rc: $(tr '\n' ' ' < "$OUT/bob-apply.txt")" -- [ $rc != 0 ]
    as bob vscreen start --socket "$SOCK" > "$OUT/bob-start.txt" 2>&1
    rc=$?
    check_if "a user in neither group cannot start the drive" "bob: exit $rc: $(tr '\n' ' ' < "$OUT/bob-start.txt")" -- [ $rc != 0 ]

    # Run, then systemctl stop: zero torque and IDLE on the wire (host checks the capture).
    reset_if_faulted alice start-up
    as alice vscreen start --socket "$SOCK" > "$OUT/alice-start.txt" 2>&1
    check_if "a vscreen-operator member starts the drive" "alice: exit $?: $(tr '\n' ' ' < "$OUT/alice-start.txt")" -- grep -qv error "$OUT/alice-start.txt"
    sleep 4
    status_json > "$OUT/status-running.json" 2>&1
    mark STOP
    t0=$(up)
    systemctl stop vscreen
    rc=$?
    t1=$(up)
    mark STOPPED
    check_if "systemctl stop ends cleanly" "exit $rc after $(awk -v a="$t0" -v b="$t1" 'BEGIN { print b - a }') s; Result=$(prop vscreen Result), ExecMainStatus=$(prop vscreen ExecMainStatus)" \
        -- [ "$rc/$(prop vscreen Result)" = 0/success ]

    # SIGSTOP: systemd's watchdog kills and restarts it; the drive idles on its own.
    systemctl start vscreen
    # (the drive's watchdog expired while no daemon ran: that error is latched
    # in the drive and the new daemon reports it until an operator resets it)
    reset_if_faulted alice "start after stop"
    as alice vscreen start --socket "$SOCK" > "$OUT/alice-start2.txt" 2>&1
    sleep 3
    # A TCG guest on a loaded host can starve the 100 Hz loop past the drive's
    # watchdog; that fault is reset and the start repeated once (both listed in
    # faults-reset.txt, and the check below still needs a running daemon).
    if status_json | grep -q '"state": *"fault"'; then
        reset_if_faulted alice "SIGSTOP (after a start)"
        as alice vscreen start --socket "$SOCK" >> "$OUT/alice-start2.txt" 2>&1
        sleep 3
    fi
    status_json > "$OUT/status-before-sigstop.json" 2>&1
    check_if "running before the SIGSTOP" "$(grep -o '"state": *"[a-z]*"' "$OUT/status-before-sigstop.json")" \
        -- grep -q '"state": *"running"' "$OUT/status-before-sigstop.json"
    PID=$(prop vscreen MainPID)
    n0=$(prop vscreen NRestarts)
    mark SIGSTOP
    t0=$(up)
    kill -STOP "$PID"
    restarted() { p=$(prop vscreen MainPID); [ "$p" != 0 ] && [ "$p" != "$PID" ] && is_running; }
    wait_for 60 restarted
    t1=$(up)
    mark RESTART
    n1=$(prop vscreen NRestarts)
    # Measured on the guest's own clock (journal, monotonic): SIGSTOP -> systemd's
    # "Watchdog timeout" must take WatchdogSec (2 s) less the time since the last
    # ping (pings every WatchdogSec/2) and plus scheduling: 0.5..4 s; the new process must start within RestartSec
    # (2 s) plus the kill of the old one (+5 s); it must then become active.
    t_wd=$(journalctl -u vscreen -b -o short-monotonic --no-pager | grep "Watchdog timeout" | tail -n 1 | sed 's/^\[ *\([0-9.]*\)\].*/\1/')
    t_new=$(awk -v t="$(prop vscreen ExecMainStartTimestampMonotonic)" 'BEGIN { printf "%.3f", t / 1e6 }')
    n_wd=$(journalctl -u vscreen -b --no-pager | grep -c "Watchdog timeout")
    check_if "SIGSTOP: systemd's watchdog kills and restarts the daemon" \
        "SIGSTOP at $t0 s, 'Watchdog timeout' at ${t_wd:-never} s, new MainPID $(prop vscreen MainPID) (was $PID) started at $t_new s, active at $t1 s (monotonic); NRestarts $n0 -> $n1" \
        -- awk -v s="$t0" -v w="${t_wd:-1e99}" -v n="$t_new" -v n0="$n0" -v n1="$n1" -v c="$n_wd" \
            'BEGIN { exit !(w - s >= 0.5 && w - s <= 4.0 && n - w >= 1.5 && n - w <= 7.0 && n1 == n0 + 1 && c == 1) }'
    echo "sigstop_to_restart_s $(awk -v a="$t0" -v b="$t1" 'BEGIN { print b - a }')" >> "$OUT/times.txt"
    # The restarted daemon finds the drive's WATCHDOG_TIMER_EXPIRED latched (the
    # drive idled on its own) and reports it as a fault: not running, profile kept.
    status_json > "$OUT/status-after-watchdog.json" 2>&1
    check_if "after the watchdog restart: not running, profile kept" "$(state_of "$OUT/status-after-watchdog.json")" \
        -- sh -c "grep -q '\"profile_name\": *\"vm-hold-2hz\"' '$OUT/status-after-watchdog.json' && grep -qE '\"state\": *\"(idle|fault)\"' '$OUT/status-after-watchdog.json'"
    reset_if_faulted alice "the drive's watchdog error"

    # systemctl restart: the profile survives, Idle (autostart = false).
    systemctl restart vscreen
    status_json > "$OUT/status-after-restart.json" 2>&1
    check_if "after systemctl restart: Idle, profile kept" "$(state_of "$OUT/status-after-restart.json")" \
        -- sh -c "grep -q '\"profile_name\": *\"vm-hold-2hz\"' '$OUT/status-after-restart.json' && grep -q '\"state\": *\"idle\"' '$OUT/status-after-restart.json'"
    mark REBOOT
    sleep 0.3
    echo 2 > /var/lib/vmtest-stage
    : > "$OUT/stage1-complete"
    finish reboot
fi

# ---------------------------------------------------------------- boot 2
capture
mark BOOT2
wait_for 60 is_running
status_json > "$OUT/status-after-reboot.json" 2>&1
check_if "after a reboot: Idle, profile kept" "$(state_of "$OUT/status-after-reboot.json")" \
        -- sh -c "grep -q '\"profile_name\": *\"vm-hold-2hz\"' '$OUT/status-after-reboot.json' && grep -q '\"state\": *\"idle\"' '$OUT/status-after-reboot.json'"

# A crash loop: a broken configuration makes every start fail (exit at once);
# StartLimitBurst=5 within StartLimitIntervalSec=120 must stop the restarts.
cp /etc/vscreen/vscreen.toml /root/vscreen.toml.good
echo "this is not toml" >> /etc/vscreen/vscreen.toml
t0=$(up)
systemctl restart vscreen
failed() { [ "$(prop vscreen ActiveState)" = failed ]; }
wait_for 120 failed
t1=$(up)
sleep 6   # no further start after the limit
starts=$(journalctl -u vscreen -b --no-pager | awk -v s=0 '/Starting vscreen/ { s++ } END { print s }')
res=$(prop vscreen Result)
# (systemd 252 logs the limit and keeps the last start's Result, exit-code.)
limit=$(journalctl -u vscreen -b --no-pager | grep -c "Start request repeated too quickly")
after=$(journalctl -u vscreen -b --no-pager | sed -n '/Start request repeated too quickly/,$p' | grep -c "Starting vscreen")
check_if "StartLimitBurst stops a crash loop" \
    "ActiveState $(prop vscreen ActiveState), Result $res after $(awk -v a="$t0" -v b="$t1" 'BEGIN { print b - a }') s; $starts starts in this boot (boot + restart + auto-restarts, StartLimitBurst=5); NRestarts $(prop vscreen NRestarts); $limit 'repeated too quickly', $after starts after it (6 s later)" \
    -- [ "$(prop vscreen ActiveState)/$limit/$after" = failed/1/0 ]
journalctl -u vscreen -b --no-pager | grep -m 3 -i "error" > "$OUT/crash-loop-errors.txt"
cp /root/vscreen.toml.good /etc/vscreen/vscreen.toml
systemctl reset-failed vscreen
systemctl start vscreen
check_if "after reset-failed and a good config it starts again" "$(prop vscreen ActiveState)/$(prop vscreen SubState)" -- is_running

# The sandbox, as this systemd sees it, and what it refused.
for u in vscreen vscreen-plant; do
    systemd-analyze security "$u.service" --no-pager > "$OUT/security-$u.txt" 2>&1
    e=$(sed -n 's/.*Overall exposure level for [^:]*: \([0-9.]*\).*/\1/p' "$OUT/security-$u.txt")
    check_if "exposure of $u.service at most 2.0" "systemd-analyze security: ${e:-unreadable}" \
        -- awk -v e="${e:-99}" 'BEGIN { exit !(e + 0 <= 2.0) }'
done
journalctl -b -1 -b 0 --no-pager > /dev/null 2>&1
{ journalctl -b -1 --no-pager; journalctl -b 0 --no-pager; } > "$OUT/journal-all.txt" 2>&1
# SystemCallErrorNumber=EPERM turns a filtered call into EPERM without an audit
# record, so look for what the programs say about it as well as the kernel's
# audit records (seccomp kills: type=1326). bob's refusals are the test's own.
bob=$(id -u bob)
{ journalctl -b -1 -u vscreen -u vscreen-plant --no-pager; journalctl -b 0 -u vscreen -u vscreen-plant --no-pager; } \
    | grep -E "vscreen(-plant)?\[[0-9]+\]" \
    | grep -iE "operation not permitted|permission denied|EPERM|EACCES|seccomp|SIGSYS|refused|read-only file system" \
    | grep -vE "from uid $bob |uid $bob may not" > "$OUT/denials.txt"
grep -E "audit(\[[0-9]+\])?: .*(type=1326|seccomp|apparmor=\"DENIED\")|kernel: audit: type=1326" "$OUT/journal-all.txt" >> "$OUT/denials.txt"
n=$(wc -l < "$OUT/denials.txt")
check_if "no seccomp or sandbox denial in the journal (both boots)" "$n suspicious lines (denials.txt): $(head -n 3 "$OUT/denials.txt" | cut -c1-200 | tr '\n' '|')" -- [ "$n" = 0 ]
grep -E "vscreen(-plant)?\[[0-9]+\]" "$OUT/journal-all.txt" | grep -E " (WARN|ERROR) " > "$OUT/warnings.txt"

# apt-get remove of a running screen, under systemd: the package's prerm stops
# the units (deb-systemd-invoke), the controller before the plant, so the daemon
# ramps down to zero torque and IDLE on a drive that is still there (the host
# checks the capture between REMOVE and REMOVED); configuration and state stay.
# apt and dpkg read their databases first (14 s under TCG, cold): warm them, so
# that the screen runs only for the remove itself, not through a stretch of
# guest load in which a starved 100 Hz loop can trip the drive's watchdog.
apt-get remove -s vscreen > /dev/null 2>&1; dpkg -l > /dev/null 2>&1
reset_if_faulted alice "apt-get remove"
as alice vscreen start --socket "$SOCK" > "$OUT/alice-start3.txt" 2>&1
sleep 3
if status_json | grep -q '"state": *"fault"'; then   # TCG starvation, as before the SIGSTOP
    reset_if_faulted alice "apt-get remove (after a start)"
    as alice vscreen start --socket "$SOCK" >> "$OUT/alice-start3.txt" 2>&1
    sleep 3
fi
status_json > "$OUT/status-before-remove.json" 2>&1
mark REMOVE
DEBIAN_FRONTEND=noninteractive apt-get remove -y -q vscreen > "$OUT/apt-remove.log" 2>&1
rc=$?
mark REMOVED
# When the prerm's stop began: systemd's "Stopping" line, on the wall clock the
# capture's timestamps use (the host judges the stop from there on).
t_stopjob=$(journalctl -u vscreen -b -o short-unix --no-pager | grep "Stopping vscreen.service" | tail -n 1 | cut -d' ' -f1)
echo "remove_stop_job_unix ${t_stopjob:-none}" > "$OUT/remove.txt"
procs=$(pgrep -a -f '^/usr/bin/vscreen' | tr '\n' ' ')
journalctl -u vscreen -u vscreen-plant -b --no-pager | grep -E "Stopp(ing|ed)|Deactivated" | tail -n 6 > "$OUT/remove-stops.txt"
check_if "apt-get remove under systemd stops both units, keeps configuration and state" \
    "exit $rc; running before: $(grep -o '"state": *"[a-z]*"' "$OUT/status-before-remove.json"); dpkg $(dpkg-query -W -f='${Status}' vscreen 2>&1); vscreen $(prop vscreen ActiveState) Result=$(prop vscreen Result), vscreen-plant $(prop vscreen-plant ActiveState); processes: ${procs:-none}; kept: $(ls /etc/vscreen/vscreen.toml /var/lib/vscreen 2>&1 | tr '\n' ' ')" \
    -- sh -c "[ $rc = 0 ] && [ '$(dpkg-query -W -f='${Status}' vscreen 2>&1)' = 'deinstall ok config-files' ] \
        && [ '$(prop vscreen ActiveState)/$(prop vscreen Result)/$(prop vscreen-plant ActiveState)/${procs:-none}' = 'inactive/success/inactive/none' ] \
        && [ ! -e /usr/bin/vscreen ] && [ -f /etc/vscreen/vscreen.toml ] && ls /var/lib/vscreen | grep -q ."
finish poweroff
