#!/usr/bin/env bash
# Build the Debian package: target/debian/vscreen_VERSION-REV_ARCH.deb.
#
#   debian/build.sh                   # then: sudo apt-get install ./target/debian/vscreen_*.deb
#   debian/build.sh --deb-revision 2  # extra arguments go to `cargo deb`
#
# 1. the release binaries (vscreen, vscreen-plant);
# 2. their man pages and bash/zsh/fish completions, written by the binaries
#    themselves from their clap definitions (`vscreen generate-docs`,
#    `vscreen-plant --generate-docs`), so the package documents exactly the
#    command line it ships;
# 3. `cargo deb --no-build` packs them with the unit, sysusers, tmpfiles, the
#    conffile, profiles, the DBC and the networkd examples (Cargo.toml's
#    [package.metadata.deb]; maintainer scripts in debian/).
# Needs cargo-deb (`cargo install --locked cargo-deb`). Prints the .deb's path last.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo-deb >/dev/null || {
    echo "debian/build.sh: cargo-deb is not installed (cargo install --locked cargo-deb)" >&2
    exit 1
}
target=${CARGO_TARGET_DIR:-target}
cargo build --release --locked -p vscreen -p vscreen-plant
gen=target/package-docs   # a fixed path: Cargo.toml's assets name it
rm -rf "$gen"
"$target/release/vscreen" generate-docs "$gen"
"$target/release/vscreen-plant" --generate-docs "$gen"
cargo deb --no-build --locked --strip -p vscreen "$@" | tail -n 1
