#!/usr/bin/env bash
# The operators' screen in a real browser and a real Prometheus (issue 15):
# builds vscreen, then tests/hmi/check.py starts `vscreen run` on the
# in-process bus, `vscreen hmi`, Prometheus (scraping every second) and
# headless Chromium driven by selenium, and prints its named checks.
# The screenshot of the running page: target/hmi/hmi.png (logs next to it).
#
# Needs: chromium, chromium-driver, prometheus (Debian), selenium (PyPI);
# .ci/run installs them. Missing tools: a failure under CI=true, a skip
# (exit 0, saying what is missing) elsewhere.
#   tests/hmi/run.sh                 # the checks
#   tests/hmi/run.sh --jitter-s 60   # item 8: loop jitter with/without the page
set -euo pipefail
cd "$(dirname "$0")/../.."

missing=()
for tool in chromium chromedriver prometheus promtool python3; do
    command -v "$tool" >/dev/null || missing+=("$tool")
done
python3 -c 'import selenium' 2>/dev/null || missing+=("python3 selenium")
if [ ${#missing[@]} -gt 0 ]; then
    msg="missing: ${missing[*]} (apt-get install chromium chromium-driver prometheus; pip install selenium)"
    if [ "${CI:-}" = true ]; then
        echo "FAILED: tests/hmi: $msg" >&2
        exit 1
    fi
    echo "skipped: tests/hmi: $msg"
    exit 0
fi

target=${CARGO_TARGET_DIR:-target}
cargo build --locked -p vscreen --bin vscreen
exec python3 tests/hmi/check.py --bin "$target/debug/vscreen" --out "$target/hmi" "$@"
