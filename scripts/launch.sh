#!/usr/bin/env bash
# Starts safepix on one host or on a local cluster (docs/CLUSTER.md).
#
#   one host:     scripts/launch.sh [-- SAFEPIX ARGS]            (default: train)
#   learner host: scripts/launch.sh --role learner --listen tcp/ADDR:PORT \
#                     --remote-hosts H --remote-actors N --key-file F [-- SAFEPIX ARGS]
#   actor host I: scripts/launch.sh --role actors --connect tcp/LEARNER:PORT \
#                     --host-index I --key-file F
#   whole cluster from here: scripts/launch.sh --hosts FILE [-- SAFEPIX ARGS]
#
# SAFEPIX ARGS is any supervising command: `train` (either algorithm, any
# preset, --config / --set, --seeds), `resume`, `collect`. The learner host
# runs it as on one host (it supervises and restarts its own processes) and
# serves the other hosts through its cluster hub; each actor host runs
# `safepix agent`, which starts, restarts and stops that host's actors for
# every run the hub announces and exits when the learner host is done.
#
# Flags override environment variables, which override defaults:
#   --role all|learner|actors   SAFEPIX_ROLE            (all)
#   --listen ENDPOINT           SAFEPIX_CLUSTER_LISTEN  learner: where the hub listens
#   --remote-hosts H            SAFEPIX_CLUSTER_HOSTS   learner: actor hosts
#   --remote-actors N           SAFEPIX_CLUSTER_ACTORS_PER_HOST  learner: actors on each
#   --connect ENDPOINT          SAFEPIX_CONNECT         actors: the learner host's hub
#   --host-index I              SAFEPIX_HOST_INDEX      actors: this host's index (0-based)
#   --key-file F                SAFEPIX_CLUSTER_KEY     the cluster key (0600); --hosts writes one
#   --hosts FILE                SAFEPIX_HOSTS           start the cluster (format below)
#   --bin PATH                  SAFEPIX_BIN             (target/release/safepix; the same path on every host)
#
# The hosts file, one host a line ('#' starts a comment):
#   learner HOST ADDR:PORT   the learner host (HOST `local`: this machine); the hub listens on ADDR:PORT
#   actors  HOST N           an actor host running N actors (host indices in file order)
# Remote hosts are reached with SAFEPIX_REMOTE_EXEC HOST 'COMMAND' (default
# `ssh`; tests use a network-namespace wrapper that, as ssh does, runs its
# one command string with `sh -c`): every remote command goes as one string
# whose words are single-quoted here, so the remote login shell splits it
# back into exactly these words. The key goes to each host over the remote
# command's stdin into ~/.safepix/ with mode 0600.
#
# Ctrl-C stops every process this script started, on every host.
set -euo pipefail
cd "$(dirname "$0")/.."

ROLE=${SAFEPIX_ROLE:-all}
LISTEN=${SAFEPIX_CLUSTER_LISTEN:-}
REMOTE_HOSTS=${SAFEPIX_CLUSTER_HOSTS:-}
REMOTE_ACTORS=${SAFEPIX_CLUSTER_ACTORS_PER_HOST:-}
CONNECT=${SAFEPIX_CONNECT:-}
HOST_INDEX=${SAFEPIX_HOST_INDEX:-}
KEY=${SAFEPIX_CLUSTER_KEY:-}
HOSTS=${SAFEPIX_HOSTS:-}
BIN=${SAFEPIX_BIN:-}
EXEC=${SAFEPIX_REMOTE_EXEC:-ssh}
ARGS=()

while [ $# -gt 0 ]; do
    case "$1" in
        --role) ROLE=$2; shift 2 ;;
        --listen) LISTEN=$2; shift 2 ;;
        --remote-hosts) REMOTE_HOSTS=$2; shift 2 ;;
        --remote-actors) REMOTE_ACTORS=$2; shift 2 ;;
        --connect) CONNECT=$2; shift 2 ;;
        --host-index) HOST_INDEX=$2; shift 2 ;;
        --key-file) KEY=$2; shift 2 ;;
        --hosts) HOSTS=$2; shift 2 ;;
        --bin) BIN=$2; shift 2 ;;
        --) shift; ARGS=("$@"); break ;;
        -h|--help) sed -n '2,38p' "$0"; exit 0 ;;
        *) echo "launch.sh: unknown flag $1 (see --help)" >&2; exit 2 ;;
    esac
done
[ ${#ARGS[@]} -gt 0 ] || ARGS=(train)
case "$ROLE" in all|learner|actors) ;; *) echo "launch.sh: --role must be all, learner or actors" >&2; exit 2 ;; esac

if [ -z "$BIN" ]; then
    BIN=${CARGO_TARGET_DIR:-target}/release/safepix
    [ -x "$BIN" ] || cargo build --release --bin safepix
fi
BIN=$(realpath "$BIN")

need() { [ -n "$2" ] || { echo "launch.sh: $1 is required for --role $ROLE (see --help)" >&2; exit 2; }; }

PIDS=()
cleanup() {
    for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
}
trap 'cleanup; exit 130' INT TERM

if [ -n "$HOSTS" ]; then
    [ -r "$HOSTS" ] || { echo "launch.sh: cannot read hosts file $HOSTS" >&2; exit 2; }
    learner_host=""; learner_addr=""; actor_hosts=(); actor_counts=()
    while read -r kind host arg _; do
        case "$kind" in
            ''|'#'*) continue ;;
            learner) learner_host=$host; learner_addr=$arg ;;
            actors) actor_hosts+=("$host"); actor_counts+=("$arg") ;;
            *) echo "launch.sh: $HOSTS: unknown line kind '$kind'" >&2; exit 2 ;;
        esac
    done < "$HOSTS"
    [ -n "$learner_addr" ] || { echo "launch.sh: $HOSTS names no learner host" >&2; exit 2; }
    [ ${#actor_hosts[@]} -gt 0 ] || { echo "launch.sh: $HOSTS names no actor host" >&2; exit 2; }
    for n in "${actor_counts[@]}"; do
        [ "$n" = "${actor_counts[0]}" ] || { echo "launch.sh: every actor host must run the same number of actors" >&2; exit 2; }
    done
    if [ -z "$KEY" ]; then
        mkdir -p "$HOME/.safepix"
        KEY=$(mktemp "$HOME/.safepix/cluster-XXXXXX.key")
        chmod 600 "$KEY"
        od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$KEY"
        echo >> "$KEY"
    fi
    quote_words() { # WORD...: one string a POSIX shell splits back into these words
        local w out=""
        for w in "$@"; do
            out="$out '$(printf '%s' "$w" | sed "s/'/'\\\\''/g")'"
        done
        printf '%s' "${out# }"
    }
    run_on() { # HOST COMMAND...: here for `local`, else through the remote-exec command
        local host=$1; shift
        if [ "$host" = local ]; then "$@"; else $EXEC "$host" "$(quote_words "$@")"; fi
    }
    # Each host's copy (never the file itself, should HOME be shared),
    # written whole under a temporary name and renamed, to every host before
    # any process starts: a shared HOME sees one complete file at all times.
    remote_key=".safepix/$(basename "$KEY" .key).remote.key"
    copy_key() {
        run_on "$1" sh -c "umask 077; mkdir -p \"\$HOME/.safepix\" && cat > \"\$HOME/$remote_key.\$\$\" && mv -f \"\$HOME/$remote_key.\$\$\" \"\$HOME/$remote_key\"" < "$KEY"
    }
    for h in "$learner_host" "${actor_hosts[@]}"; do
        [ "$h" = local ] || copy_key "$h"
    done
    for i in "${!actor_hosts[@]}"; do
        h=${actor_hosts[$i]}
        if [ "$h" = local ]; then hkey=$KEY; else hkey="\$HOME/$remote_key"; fi
        run_on "$h" sh -c "exec \"$BIN\" agent --connect tcp/$learner_addr --host-index $i --key-file $hkey" &
        PIDS+=("$!")
    done
    if [ "$learner_host" = local ]; then lkey=$KEY; else lkey="\$HOME/$remote_key"; fi
    quoted=$(printf ' %q' "${ARGS[@]}")
    status=0
    run_on "$learner_host" sh -c "SAFEPIX_CLUSTER_LISTEN=tcp/$learner_addr SAFEPIX_CLUSTER_KEY=$lkey SAFEPIX_CLUSTER_HOSTS=${#actor_hosts[@]} SAFEPIX_CLUSTER_ACTORS_PER_HOST=${actor_counts[0]} exec \"$BIN\"$quoted" || status=$?
    # The agents exit when the hub goes; wait for them, bounded.
    for _ in $(seq 100); do
        alive=0; for p in "${PIDS[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
        [ $alive = 0 ] && break; sleep 0.1
    done
    cleanup
    exit "$status"
fi

case "$ROLE" in
    all)
        exec "$BIN" "${ARGS[@]}" ;;
    learner)
        need --listen "$LISTEN"; need --remote-hosts "$REMOTE_HOSTS"; need --remote-actors "$REMOTE_ACTORS"; need --key-file "$KEY"
        SAFEPIX_CLUSTER_LISTEN=$LISTEN SAFEPIX_CLUSTER_HOSTS=$REMOTE_HOSTS \
            SAFEPIX_CLUSTER_ACTORS_PER_HOST=$REMOTE_ACTORS SAFEPIX_CLUSTER_KEY=$KEY \
            exec "$BIN" "${ARGS[@]}" ;;
    actors)
        need --connect "$CONNECT"; need --host-index "$HOST_INDEX"; need --key-file "$KEY"
        exec "$BIN" agent --connect "$CONNECT" --host-index "$HOST_INDEX" --key-file "$KEY" ;;
esac
