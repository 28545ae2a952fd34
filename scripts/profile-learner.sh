#!/usr/bin/env bash
# The top of a CPU profile of each `safepix bench learner` workload
# (BENCHMARKS.md, "Where the learner's time goes").
#
#   scripts/profile-learner.sh [TOP] [WORKLOAD…]     # TOP symbols each (default 12), all five workloads
#
# Needs `perf` (Debian's linux-perf); samples the cpu-clock software event,
# so it works in VMs without hardware counters. Uses the release binary in
# $CARGO_TARGET_DIR (or target/), building it if missing.
set -euo pipefail
cd "$(dirname "$0")/.."

top=${1:-12}
shift || true
workloads=("$@")
[ ${#workloads[@]} -gt 0 ] || workloads=(ls3-vae ls3-cem slac-latent slac-sac slac-actor)

command -v perf >/dev/null || { echo "profile-learner: perf is not installed (apt-get install linux-perf)" >&2; exit 2; }
bin="${CARGO_TARGET_DIR:-target}/release/safepix"
[ -x "$bin" ] || cargo build --release --locked --bin safepix
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//'), $(nproc) cores; $(date -u +%F)"
for w in "${workloads[@]}"; do
    reps=3
    [ "$w" = slac-actor ] && reps=200
    perf record -q -e cpu-clock -F 1999 -o "$tmp/$w.data" -- \
        "$bin" bench learner --workload "$w" --reps "$reps" --json >"$tmp/$w.json" 2>/dev/null
    echo
    echo "## $w: $(cat "$tmp/$w.json")"
    # "pct dso [k|.] symbol": generic parameters and closures folded, kernel symbols marked.
    perf report -i "$tmp/$w.data" --no-children --sort dso,symbol --stdio 2>/dev/null |
        grep -E '^ +[0-9.]+%' |
        awk -v top="$top" '{
            pct=$1; kind=$3; $1=""; $2=""; $3="";
            sym=$0; sub(/^ +/, "", sym); sub(/( +-)+ *$/, "", sym);
            while (gsub(/<[^<>]*>/, "", sym)) {}
            gsub(/\{\{closure\}\}/, "{closure}", sym);
            if (kind == "[k]") sym = sym " [kernel]";
            if (n++ < top) printf "%7s  %s\n", pct, sym
        }'
done
