#!/usr/bin/env bash
# The load test (docs/RELIABILITY.md): 8 actors training Safe SLAC at the
# smoke sizes for SAFEPIX_LOAD_SECONDS (default 600) seconds; asserts no
# deadlock, flat learner and actor memory after the warm-up, and that every
# frame is accounted for; prints its figures as a JSON line.
set -euo pipefail
cd "$(dirname "$0")/.."
exec cargo test --release --locked --test load -- --ignored --nocapture "$@"
