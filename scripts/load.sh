#!/usr/bin/env bash
# The load tests (docs/RELIABILITY.md): 8 actors training Safe SLAC, then
# LS³, at the smoke sizes for SAFEPIX_LOAD_SECONDS (default 600) seconds each;
# they assert no deadlock, flat learner and actor memory after the warm-up
# (LS³'s learner may grow by the data it keeps), and that every frame is
# accounted for; each prints its figures as a JSON line. Pass a test name
# (`safe_slac`, `ls3`) to run one.
set -euo pipefail
cd "$(dirname "$0")/.."
# The persistent build directory of .ci/run, when this machine has one.
if [ -z "${CARGO_TARGET_DIR:-}" ] && [ -d /var/tmp/safepix-target ]; then
    export CARGO_TARGET_DIR=/var/tmp/safepix-target
fi
exec cargo test --release --locked --test load -- --ignored --nocapture --test-threads 1 "$@"
