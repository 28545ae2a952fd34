#!/usr/bin/env bash
# Frames/s through the cluster bridge against the same actors on the
# learner's host, side by side in one run (docs/CLUSTER.md, BENCHMARKS.md).
#
#   scripts/bench_cluster.sh [--env E] [--actors N] [--episodes K] [--reps R]
#
# Two network namespaces joined by veth (needs root and iproute2); the actor
# host has its own /dev/shm and /tmp. For each rep, three collections of K
# random-policy episodes with N actors: all local; all on the actor host over
# the bare veth; all on the actor host with the link shaped to 1 Gbit/s and
# 1 ms each way (tc netem; tbf at 1 Gbit/s without the delay where the
# kernel has no netem); the two remote cases again with transitions
# LZ4-compressed (SAFEPIX_CLUSTER_COMPRESS=lz4). Prints one JSON object: per case the frames the
# learner took per second of the run (median over reps), the bytes on the
# wire per frame (from the veth counters) and the ratios to local. Frames/s
# is the learner's own: valid frames from its first frame to its last, so
# neither start-up nor the wait for the remote host counts.
set -euo pipefail
cd "$(dirname "$0")/.."

ENV_NAME=point-goal1; ACTORS=2; EPISODES=20; REPS=3
while [ $# -gt 0 ]; do
    case "$1" in
        --env) ENV_NAME=$2; shift 2 ;;
        --actors) ACTORS=$2; shift 2 ;;
        --episodes) EPISODES=$2; shift 2 ;;
        --reps) REPS=$2; shift 2 ;;
        -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
        *) echo "bench_cluster.sh: unknown flag $1" >&2; exit 2 ;;
    esac
done
BIN=$(realpath "${SAFEPIX_BIN:-${CARGO_TARGET_DIR:-target}/release/safepix}")
[ "$(id -u)" = 0 ] || { echo "bench_cluster.sh: needs root (network namespaces)" >&2; exit 2; }

T=$$; A=spxbencha$T; B=spxbenchb$T; VA=vba$T; VB=vbb$T
WORK=$(mktemp -d /var/tmp/spx-bench-cluster-XXXX)
cleanup() { ip netns del "$A" 2>/dev/null || true; ip netns del "$B" 2>/dev/null || true; rm -rf "$WORK"; }
trap cleanup EXIT
ip netns add "$A"; ip netns add "$B"
ip link add "$VA" netns "$A" type veth peer name "$VB" netns "$B"
ip -n "$A" addr add 10.89.0.1/24 dev "$VA"; ip -n "$B" addr add 10.89.0.2/24 dev "$VB"
for ns in "$A" "$B"; do ip -n "$ns" link set lo up; done
ip -n "$A" link set "$VA" up; ip -n "$B" link set "$VB" up
KEY=$WORK/key; (umask 077; od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$KEY"; echo >> "$KEY")

rx_bytes() { ip netns exec "$A" cat "/sys/class/net/$VA/statistics/rx_bytes"; }

# one CASE: prints "frames_per_s bytes_per_frame"
run_case() {
    local case=$1 port=$2 out=$WORK/$1.mcap summary
    rm -f "$out"
    if [ "$case" = local ]; then
        summary=$(ip netns exec "$A" "$BIN" collect --env "$ENV_NAME" --policy random \
            --episodes "$EPISODES" --actors "$ACTORS" --out "$out" 2>/dev/null | tail -1)
        echo "$summary" | python3 -c 'import json,sys; s=json.load(sys.stdin); print(s["learner"]["frames_per_sec"], 0)'
        return
    fi
    local before; before=$(rx_bytes)
    ip netns exec "$B" unshare -m --propagation private sh -c \
        'mount -t tmpfs tmpfs /dev/shm && mount -t tmpfs tmpfs /tmp && exec "$0" "$@"' \
        "$BIN" agent --connect "tcp/10.89.0.1:$port" --host-index 0 --key-file "$KEY" >/dev/null 2>&1 &
    local agent=$!
    local compress=none
    case "$case" in *lz4) compress=lz4 ;; esac
    summary=$(SAFEPIX_CLUSTER_LISTEN=tcp/10.89.0.1:$port SAFEPIX_CLUSTER_KEY=$KEY SAFEPIX_CLUSTER_COMPRESS=$compress \
        SAFEPIX_CLUSTER_HOSTS=1 SAFEPIX_CLUSTER_ACTORS_PER_HOST=$ACTORS \
        ip netns exec "$A" "$BIN" collect --env "$ENV_NAME" --policy random \
        --episodes "$EPISODES" --actors 0 --out "$out" 2>/dev/null | tail -1)
    wait "$agent" || true
    local after; after=$(rx_bytes)
    echo "$summary" | python3 -c 'import json,sys; s=json.load(sys.stdin); f=s["frames"]; r=f["remote"]; assert f["balanced"], f; print(s["learner"]["frames_per_sec"], ('"$after"'-'"$before"')/max(r["received"],1))'
}

results=()
SHAPER=netem
for rep in $(seq "$REPS"); do
    for case in local remote remote-lz4 netem netem-lz4; do
        if [ "${case#netem}" != "$case" ]; then
            for side in "$A $VA" "$B $VB"; do
                set -- $side
                # netem where the kernel has it (rate and delay), else tbf (rate only).
                ip netns exec "$1" tc qdisc replace dev "$2" root netem rate 1gbit delay 1ms 2>/dev/null \
                    || { SHAPER=tbf; ip netns exec "$1" tc qdisc replace dev "$2" root tbf rate 1gbit burst 1mb latency 50ms; }
            done
        else
            ip netns exec "$A" tc qdisc del dev "$VA" root 2>/dev/null || true
            ip netns exec "$B" tc qdisc del dev "$VB" root 2>/dev/null || true
        fi
        port=$((18000 + rep * 20 + ${#case}))
        read -r fps bpf < <(run_case "$case" "$port")
        results+=("$case $fps $bpf")
        echo "bench_cluster: rep $rep $case: $fps frames/s, $bpf bytes/frame on the wire" >&2
    done
done
printf '%s\n' "${results[@]}" | python3 -c '
import json, statistics, sys
rows = [l.split() for l in sys.stdin if l.strip()]
med = lambda c, i: statistics.median(float(r[i]) for r in rows if r[0] == c)
local = med("local", 1)
out = {"env": sys.argv[1], "actors": int(sys.argv[2]), "episodes": int(sys.argv[3]), "reps": int(sys.argv[4]),
       "cpu": [l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")][0],
       "cores": len([l for l in open("/proc/cpuinfo") if l.startswith("processor")])}
out["shaped_link"] = "1 Gbit/s, 1 ms each way (netem)" if sys.argv[5] == "netem" else "1 Gbit/s (tbf: this kernel has no sch_netem, so no added delay)"
for c in ("local", "remote", "remote-lz4", "netem", "netem-lz4"):
    out[c] = {"frames_per_s": round(med(c, 1), 1), "ratio_to_local": round(med(c, 1) / local, 3)}
    if c != "local":
        out[c]["wire_bytes_per_frame"] = round(med(c, 2), 1)
print(json.dumps(out))
' "$ENV_NAME" "$ACTORS" "$EPISODES" "$REPS" "$SHAPER"
