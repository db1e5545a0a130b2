#!/usr/bin/env bash
# DBC cross-check: frames encoded by vscreen's codec (crates/can/examples/dbc_vectors.rs),
# decoded by Python cantools with dbc/vscreen.dbc, every signal compared (tests/dbc/check_dbc.py).
set -euo pipefail
cd "$(dirname "$0")/../.."
out=target/dbc-vectors
rm -rf "$out"
cargo run -q --locked -p vscreen-can --example dbc_vectors -- "$out"
python3 tests/dbc/check_dbc.py dbc/vscreen.dbc "$out"
