#!/usr/bin/env bash
# Starts the processes of one safepix run on this host: the learner, N actors,
# or both. On a local cluster, run the learner role on one host and the actor
# role on the others with the same run id.
#
# NOTE: iceoryx2 is single-host shared memory. Until the cross-host transport
# (Zenoh gateway behind the transport trait, see ../shared/spec/pipeline.md)
# lands, actors must run on the learner's host; `--role actors` on another
# host waits for a learner that never appears there and times out.
#
# Flags override environment variables, which override defaults:
#   --role all|learner|actors   SAFEPIX_ROLE      (all)
#   --run-id HEX                SAFEPIX_RUN_ID    (random)
#   --actors N                  SAFEPIX_ACTORS    (2)
#   --first-actor I             SAFEPIX_FIRST_ACTOR (0)  ids of this host's actors start here
#   --local-actors N            SAFEPIX_LOCAL_ACTORS ($ACTORS)  actors started on this host
#   --env NAME                  SAFEPIX_ENV       (navigation)
#   --policy NAME               SAFEPIX_POLICY    (teacher)
#   --episodes N                SAFEPIX_EPISODES  (50)
#   --out FILE                  SAFEPIX_OUT       (navigation-teacher.mcap)
#   --seed S                    SAFEPIX_SEED      (0)
#   --bin PATH                  SAFEPIX_BIN       (target/release/safepix, built if missing)
#
# Ctrl-C stops every process this script started. Unlike `safepix collect`,
# this script does not restart dead actors; use `safepix collect` on one host.
set -euo pipefail
cd "$(dirname "$0")/.."

ROLE=${SAFEPIX_ROLE:-all}
RUN_ID=${SAFEPIX_RUN_ID:-$(od -An -N8 -tx8 /dev/urandom | tr -d ' ')}
ACTORS=${SAFEPIX_ACTORS:-2}
FIRST_ACTOR=${SAFEPIX_FIRST_ACTOR:-0}
LOCAL_ACTORS=${SAFEPIX_LOCAL_ACTORS:-}
ENV_NAME=${SAFEPIX_ENV:-navigation}
POLICY=${SAFEPIX_POLICY:-teacher}
EPISODES=${SAFEPIX_EPISODES:-50}
OUT=${SAFEPIX_OUT:-navigation-teacher.mcap}
SEED=${SAFEPIX_SEED:-0}
BIN=${SAFEPIX_BIN:-}

while [ $# -gt 0 ]; do
    case "$1" in
        --role) ROLE=$2; shift 2 ;;
        --run-id) RUN_ID=$2; shift 2 ;;
        --actors) ACTORS=$2; shift 2 ;;
        --first-actor) FIRST_ACTOR=$2; shift 2 ;;
        --local-actors) LOCAL_ACTORS=$2; shift 2 ;;
        --env) ENV_NAME=$2; shift 2 ;;
        --policy) POLICY=$2; shift 2 ;;
        --episodes) EPISODES=$2; shift 2 ;;
        --out) OUT=$2; shift 2 ;;
        --seed) SEED=$2; shift 2 ;;
        --bin) BIN=$2; shift 2 ;;
        -h|--help) sed -n '2,28p' "$0"; exit 0 ;;
        *) echo "launch.sh: unknown flag $1 (see --help)" >&2; exit 2 ;;
    esac
done
LOCAL_ACTORS=${LOCAL_ACTORS:-$ACTORS}
case "$ROLE" in all|learner|actors) ;; *) echo "launch.sh: --role must be all, learner or actors" >&2; exit 2 ;; esac

if [ -z "$BIN" ]; then
    BIN=${CARGO_TARGET_DIR:-target}/release/safepix
    [ -x "$BIN" ] || cargo build --release --bin safepix
fi

COMMON=(--run-id "$RUN_ID" --actors "$ACTORS" --env "$ENV_NAME" --policy "$POLICY" --seed "$SEED")
PIDS=()
cleanup() {
    for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
}
trap 'cleanup; exit 130' INT TERM

echo "launch.sh: run $RUN_ID role $ROLE"
if [ "$ROLE" != actors ]; then
    "$BIN" learner "${COMMON[@]}" --mode collect --episodes "$EPISODES" --out "$OUT" &
    LEARNER=$!
    PIDS+=("$LEARNER")
fi
if [ "$ROLE" != learner ]; then
    for ((i = FIRST_ACTOR; i < FIRST_ACTOR + LOCAL_ACTORS; i++)); do
        "$BIN" actor "${COMMON[@]}" --actor-id "$i" &
        PIDS+=("$!")
    done
fi
if [ "$ROLE" != actors ]; then
    status=0
    wait "$LEARNER" || status=$?
    cleanup
    "$BIN" cleanup --run-id "$RUN_ID" >/dev/null || true
    exit "$status"
fi
wait
