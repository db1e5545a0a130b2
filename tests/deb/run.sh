#!/usr/bin/env bash
# The Debian package, tested as a user installs it, on this machine (root, Debian):
# build the .deb (debian/build.sh), lintian (no errors), `apt-get install ./...deb`,
# `vscreen --version`, the files with their owners and modes, the sysusers users
# and groups, the tmpfiles directories, the unit enabled and not started,
# `systemd-analyze verify` and `security` on the installed unit, the man pages
# (`man -w`), the shell completions (bash completes for real, zsh and fish parse
# them), an upgrade that keeps an edited conffile, then `remove` (config and state
# stay) and `purge` (they go; the system users stay, as Debian's convention is).
#
#   tests/deb/run.sh              # build, then test
#   tests/deb/run.sh --no-build   # test the .debs an earlier run left in target/deb-test
#
# The machine is not booted with systemd (PID 1 is not systemd): the maintainer
# scripts must behave as Debian's do in a chroot or container, without failing.
# Needs root, apt-get, lintian, cargo-deb, systemd-analyze, man; under CI=true a
# missing one is a failure, elsewhere the script says what is missing and stops.
set -euo pipefail
cd "$(dirname "$0")/../.."
repo=$PWD

passed=0 failed=0
ok() { echo "ok: $*"; passed=$((passed + 1)); }
bad() { echo "FAILED: $*"; failed=$((failed + 1)); }
check() { # check "what" command...
    local what=$1; shift
    if "$@"; then ok "$what"; else bad "$what"; fi
}
quiet() { "$@" >/dev/null; }  # for check: the command's output hidden, not check's
missing() {
    if [ "${CI:-}" = true ]; then
        echo "FAILED: $* (CI=true: the package test must run here)"; exit 1
    fi
    echo "skipped: $*"; exit 0
}

[ "$(id -u)" -eq 0 ] || missing "needs root (it installs and purges the package)"
for tool in apt-get dpkg lintian systemd-analyze man git; do
    command -v "$tool" >/dev/null || missing "$tool is not installed"
done

build=1
[ "${1:-}" = "--no-build" ] && build=0
work=target/deb-test
if [ "$build" = 1 ]; then
    command -v cargo-deb >/dev/null || missing "cargo-deb is not installed (cargo install --locked cargo-deb)"
    echo "--- debian/build.sh"
    built=$(debian/build.sh | tail -n 1)
    rm -rf "$work" && mkdir -p "$work"
    cp "$built" "$work/"
    # a second revision of the same build, for the upgrade below (cargo deb clears
    # other versions out of target/debian: the first one is put back)
    cargo deb --no-build --locked --strip -p vscreen --deb-revision 2 -o "$work/" >/dev/null
    cp "$work/$(basename "$built")" "$built"
fi
deb1=$(ls "$work"/vscreen_*-1_*.deb 2>/dev/null | head -n 1)
deb2=$(ls "$work"/vscreen_*-2_*.deb 2>/dev/null | head -n 1)
[ -f "$deb1" ] || { echo "FAILED: no package $work/vscreen_*-1_*.deb"; exit 1; }
[ -f "$deb2" ] || { echo "FAILED: no package $work/vscreen_*-2_*.deb"; exit 1; }
deb1=$(realpath "$deb1") deb2=$(realpath "$deb2")
version=$(dpkg-deb -f "$deb1" Version)
echo "--- packages: $deb1 ($version), $deb2"

export DEBIAN_FRONTEND=noninteractive
apt() { apt-get -y -q -o DPkg::Lock::Timeout=300 "$@"; }
if dpkg-query -W -f='${Status}' vscreen 2>/dev/null | grep -q 'installed\|config-files'; then
    echo "--- purging a vscreen package left on this machine by an earlier run"
    apt purge vscreen >/dev/null
fi
state_before=$( [ -e /var/lib/vscreen ] && echo present || echo absent )

echo "--- lintian"
if lintian --allow-root --fail-on error "$deb1"; then ok "lintian: no errors"; else bad "lintian reported errors"; fi

echo "--- apt-get install ./$(basename "$deb1")"
if apt install "$deb1" >/tmp/vscreen-deb-install.log 2>&1; then
    ok "apt-get install"
else
    cat /tmp/vscreen-deb-install.log; bad "apt-get install"; echo "deb: $passed passed, $failed failed"; exit 1
fi
check "the install said: enabled, not started" grep -q "installed and enabled, not started" /tmp/vscreen-deb-install.log

echo "--- vscreen --version"
v=$(vscreen --version)
echo "$v" | sed 's/^/    /'
check "--version names the package's version ${version%-*}" test "$(echo "$v" | head -n 1)" = "vscreen ${version%-*}"
if head=$(git -C "$repo" rev-parse HEAD 2>/dev/null); then
    check "--version names the commit it was built from ($head)" grep -qx "commit $head" <<<"$v"
else
    check "--version names a commit" grep -qE '^commit [0-9a-f]{7,}$' <<<"$v"
fi
check "--version names the CANSimple dialects 0.6 and 0.5" \
    grep -qE '^CANSimple dialects: 0\.6 .*; 0\.5 ' <<<"$v"
check "vscreen-plant --version" grep -q '^CANSimple dialects: 0\.6' <<<"$(vscreen-plant --version)"

echo "--- files, owners, modes"
# path type mode owner group
expect() {
    local path=$1 type=$2 mode=$3 owner=$4 group=$5 got
    if { [ "$type" = d ] && [ ! -d "$path" ]; } || { [ "$type" = f ] && [ ! -f "$path" ]; }; then
        bad "$path: missing (want type $type)"; return
    fi
    got=$(stat -c '%a %U %G' "$path")
    if [ "$got" = "$mode $owner $group" ]; then ok "$path $got"; else bad "$path is $got, want $mode $owner $group"; fi
}
expect /usr/bin/vscreen f 755 root root
expect /usr/bin/vscreen-plant f 755 root root
unit=$(dpkg -L vscreen | grep -E '/systemd/system/vscreen\.service$' | head -n 1)
expect "$unit" f 644 root root
expect /usr/lib/sysusers.d/vscreen.conf f 644 root root
expect /usr/lib/tmpfiles.d/vscreen.conf f 644 root root
expect /etc/vscreen d 755 root root
expect /etc/vscreen/vscreen.toml f 644 root root
check "/etc/vscreen/vscreen.toml is a conffile" \
    grep -q '^ /etc/vscreen/vscreen.toml ' <<<"$(dpkg-query -W -f='${Conffiles}\n' vscreen)"
check "the conffile is the shipped example" cmp -s /etc/vscreen/vscreen.toml systemd/vscreen.toml.example
check "the conffile is a valid configuration, its default profile shipped" \
    quiet vscreen profile check --config /etc/vscreen/vscreen.toml \
    "$(sed -n 's/^default_profile *= *"\([^"]*\)".*/\1/p' /etc/vscreen/vscreen.toml)"
expect /usr/share/vscreen/vscreen.dbc f 644 root root
for p in profiles/*.toml; do expect "/usr/share/vscreen/$p" f 644 root root; done
check "the shipped profiles pass vscreen profile check" \
    quiet vscreen profile check --config /etc/vscreen/vscreen.toml /usr/share/vscreen/profiles/*.toml
for n in systemd/network/*; do expect "/usr/share/doc/vscreen/examples/network/$(basename "$n")" f 644 root root; done
expect /usr/share/doc/vscreen/copyright f 644 root root
for page in vscreen vscreen-run vscreen-demo vscreen-profile-check vscreen-plant; do
    expect "/usr/share/man/man1/$page.1.gz" f 644 root root
done
expect /usr/share/man/man5/vscreen.toml.5.gz f 644 root root
expect /usr/share/bash-completion/completions/vscreen f 644 root root
expect /usr/share/zsh/vendor-completions/_vscreen f 644 root root
expect /usr/share/fish/vendor_completions.d/vscreen.fish f 644 root root

echo "--- sysusers: users and groups"
while read -r kind name _; do
    case $kind in
        u) check "user $name exists (sysusers)" quiet getent passwd "$name" ;;
        g) check "group $name exists (sysusers)" quiet getent group "$name" ;;
    esac
done < <(grep -E '^[ug] ' /usr/lib/sysusers.d/vscreen.conf)
check "user vscreen has no login shell" \
    grep -qE '/(nologin|false)$' <<<"$(getent passwd vscreen)"

echo "--- tmpfiles: directories (applied by postinst although systemd is not running)"
while read -r kind path mode user group _; do
    [ "$kind" = d ] || continue
    [ "$mode" = - ] && mode=0755
    [ "$user" = - ] && user=root
    [ "$group" = - ] && group=root
    case $path in /run/*) continue ;; esac  # /run is the boot's, not the package's
    expect "$path" d "${mode#0}" "$user" "$group"
done < <(grep -E '^d ' /usr/lib/tmpfiles.d/vscreen.conf)
# One tmpfiles.d and one sysusers.d file: cargo-deb falls back to the package's
# tmpfile for every unit that has none in its own unit-scripts directory, and
# shipped vscreen-hmi.conf and vscreen-plant.conf as copies of vscreen.conf
# (every line a duplicate for systemd-tmpfiles at boot).
check "tmpfiles.d and sysusers.d: only vscreen.conf each ($(dpkg -L vscreen | grep -E '/(tmpfiles|sysusers)\.d/.' | tr '\n' ' '))" \
    test "$(dpkg -L vscreen | grep -E '/(tmpfiles|sysusers)\.d/.' | sort | tr '\n' ' ')" = \
    "/usr/lib/sysusers.d/vscreen.conf /usr/lib/tmpfiles.d/vscreen.conf "

echo "--- the unit: enabled, not started"
check "vscreen.service is enabled (systemctl --root=/ is-enabled)" \
    test "$(systemctl --root=/ is-enabled vscreen.service)" = enabled
check "enabled by a multi-user.target.wants symlink" \
    test -L /etc/systemd/system/multi-user.target.wants/vscreen.service
postinst=/var/lib/dpkg/info/vscreen.postinst
check "postinst never starts or restarts a unit" \
    bash -c "! grep -E '^[[:space:]]*(deb-systemd-invoke|systemctl)( +--[a-z-]+)* +(start|restart|try-restart|reload-or-restart)' $postinst"
check "no /usr/bin/vscreen process runs" bash -c "! pgrep -f '^/usr/bin/vscreen( |$)' >/dev/null"

echo "--- systemd-analyze on the installed unit"
out=$(systemd-analyze verify "$unit" 2>&1) && [ -z "$out" ] && ok "systemd-analyze verify $unit: clean" \
    || { echo "$out"; bad "systemd-analyze verify $unit"; }
# --threshold is in tenths: exit non-zero above an exposure of 2.0
if score=$(systemd-analyze security --offline=yes --no-pager --threshold=20 "$unit" | tail -n 1); then
    ok "systemd-analyze security: $score"
else
    bad "systemd-analyze security above 2.0: $score"
fi

echo "--- man pages"
for page in vscreen vscreen-run vscreen-demo vscreen-status vscreen-profile-apply vscreen-plant; do
    check "man -w $page: $(man -w "$page" 2>&1)" test "$(man -w "$page" 2>/dev/null)" = "/usr/share/man/man1/$page.1.gz"
done
check "man -w 5 vscreen.toml: $(man -w 5 vscreen.toml 2>&1)" \
    test "$(man -w 5 vscreen.toml 2>/dev/null)" = /usr/share/man/man5/vscreen.toml.5.gz
toml_page=$(MANPAGER=cat man 5 vscreen.toml 2>/dev/null)
check "vscreen.toml(5) documents loop.rate_hz with unit and default" \
    grep -qE 'Unit: Hz\. +Default: 1000\.' <<<"$(grep -A4 'rate_hz' <<<"$toml_page")"
check "man vscreen-run shows its --config option" grep -q -- '--config' <<<"$(MANPAGER=cat man vscreen-run 2>/dev/null)"
# every subcommand of the binary has its page
for sub in $(vscreen --help | sed -n '/^Commands:/,/^$/p' | awk 'NR>1 && $1 != "help" {print $1}'); do
    check "vscreen $sub has a man page" test -f "/usr/share/man/man1/vscreen-$sub.1.gz"
done

echo "--- completions"
compl=$(bash -c 'source /usr/share/bash-completion/completions/vscreen
    COMP_WORDS=(vscreen prof); COMP_CWORD=1; COMP_LINE="vscreen prof"; COMP_POINT=${#COMP_LINE}
    _vscreen vscreen prof vscreen; printf "%s\n" "${COMPREPLY[@]}"')
check "bash completes 'vscreen prof' to profile (got: $(echo $compl))" grep -qx profile <<<"$compl"
if command -v zsh >/dev/null; then
    check "zsh parses _vscreen" zsh -n /usr/share/zsh/vendor-completions/_vscreen
else
    [ "${CI:-}" = true ] && bad "zsh is not installed (CI installs it)" || echo "skipped: zsh not installed"
fi
if command -v fish >/dev/null; then
    check "fish parses vscreen.fish" fish --no-execute /usr/share/fish/vendor_completions.d/vscreen.fish
else
    [ "${CI:-}" = true ] && bad "fish is not installed (CI installs it)" || echo "skipped: fish not installed"
fi

echo "--- upgrade to $(dpkg-deb -f "$deb2" Version): an edited conffile is kept"
echo "# edited by the operator $(date -u +%FT%TZ)" >>/etc/vscreen/vscreen.toml
edited=$(sha256sum </etc/vscreen/vscreen.toml)
# the daemon's state, as the daemon leaves it (StateDirectory=vscreen)
install -d -m 0750 -o vscreen -g vscreen /var/lib/vscreen
echo 'name = "kept"' >/var/lib/vscreen/state-sentinel
if apt install "$deb2" >/tmp/vscreen-deb-upgrade.log 2>&1; then ok "apt-get install (upgrade)"; else
    cat /tmp/vscreen-deb-upgrade.log; bad "apt-get install (upgrade)"; fi
check "installed version is now $(dpkg-deb -f "$deb2" Version)" \
    test "$(dpkg-query -W -f='${Version}' vscreen)" = "$(dpkg-deb -f "$deb2" Version)"
check "the edited /etc/vscreen/vscreen.toml survived the upgrade" test "$(sha256sum </etc/vscreen/vscreen.toml)" = "$edited"
check "still enabled after the upgrade" test "$(systemctl --root=/ is-enabled vscreen.service)" = enabled

echo "--- apt-get remove: configuration and state stay"
if apt remove vscreen >/tmp/vscreen-deb-remove.log 2>&1; then ok "apt-get remove"; else
    cat /tmp/vscreen-deb-remove.log; bad "apt-get remove"; fi
check "dpkg: removed, config-files kept" \
    test "$(dpkg-query -W -f='${Status}' vscreen)" = "deinstall ok config-files"
check "/usr/bin/vscreen is gone" test ! -e /usr/bin/vscreen
check "the unit is gone" test ! -e "$unit"
check "the man page is gone" test ! -e /usr/share/man/man1/vscreen.1.gz
check "the edited conffile stays" test "$(sha256sum </etc/vscreen/vscreen.toml)" = "$edited"
check "the daemon's state stays (/var/lib/vscreen)" test -f /var/lib/vscreen/state-sentinel
check "user vscreen stays" quiet getent passwd vscreen

echo "--- apt-get purge: configuration and state go"
if apt purge vscreen >/tmp/vscreen-deb-purge.log 2>&1; then ok "apt-get purge"; else
    cat /tmp/vscreen-deb-purge.log; bad "apt-get purge"; fi
check "dpkg no longer knows vscreen" bash -c "! dpkg-query -W -f='\${Status}' vscreen 2>/dev/null | grep -q 'config-files\|installed'"
check "/etc/vscreen is gone" test ! -e /etc/vscreen
check "/var/lib/vscreen is gone" test ! -e /var/lib/vscreen
check "the enablement symlink is gone" test ! -e /etc/systemd/system/multi-user.target.wants/vscreen.service
check "no mask is left behind" test ! -L /etc/systemd/system/vscreen.service
check "users and groups stay after purge (Debian convention)" quiet getent group vscreen-operator
[ "$state_before" = absent ] || echo "note: /var/lib/vscreen existed before this test"

echo "deb: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
