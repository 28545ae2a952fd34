#!/usr/bin/env bash
# Collects every offline dataset the LS³ tasks specify (envs.md) through the
# multi-process pipeline, into one MCAP file per (env, policy):
#   navigation: 50 demos, 50 constraint runs
#   reacher:    50 demos, 50 constraint runs, 100 interaction runs (20 steps)
#   pushing:    500 demos, 300 outburst (constraint) runs
# Usage: scripts/datasets.sh [OUT_DIR] [ACTORS]   (defaults: data, 2)
# Each collection prints a JSON summary (episodes, successes, violations);
# this script gathers them into OUT_DIR/summary.jsonl.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-data}"
actors="${2:-2}"
mkdir -p "$out"
bin="${SAFEPIX_BIN:-}"
if [[ -z "$bin" ]]; then
  cargo build --release --locked --bin safepix
  bin="${CARGO_TARGET_DIR:-target}/release/safepix"
fi
: > "$out/summary.jsonl"
collect() {
  local env="$1" policy="$2" episodes="$3"
  "$bin" collect --env "$env" --policy "$policy" --episodes "$episodes" \
    --actors "$actors" --out "$out/$env-$policy.mcap" | tee -a "$out/summary.jsonl"
}
collect navigation teacher 50
collect navigation constraint 50
collect reacher teacher 50
collect reacher constraint 50
collect reacher interaction 100
collect pushing teacher 500
collect pushing constraint 300
