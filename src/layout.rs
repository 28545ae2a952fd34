//! `safepix layout`: the shared-memory contract as JSON — every message
//! type's pinned name, size, alignment and field offsets, the flag bits, the
//! service names and the iceoryx2 configuration of a run. Foreign readers
//! (the Python tap reader, `python/safepix_tap`) check their mirrors
//! against it, so a layout change without its mirror fails their tests.

use std::mem::{align_of, offset_of, size_of};

use iceoryx2::prelude::ZeroCopySend;
use safepix_shm_schemas::topology::{self, ServiceNames, TAP_BUFFER, TAP_TOOLS};
use safepix_shm_schemas::{
    FRAME_BYTES, FRAME_SIDE, MAX_ACTION_DIM, MAX_STATE_DIM, SCALARS_TEXT_BYTES,
    SCALARS_TOPIC_BYTES, SCHEMA_VERSION, ScalarsLine, Transition, TransitionHeader, flags,
};
use serde_json::json;

/// `{type_name, size, align, fields: {name: offset}}` of a message type.
macro_rules! layout {
    ($t:ty, $($field:ident),+ $(,)?) => {
        json!({
            // SAFETY: `type_name` only returns the pinned string.
            "type_name": unsafe { <$t as ZeroCopySend>::type_name() },
            "size": size_of::<$t>(),
            "align": align_of::<$t>(),
            "fields": { $(stringify!($field): offset_of!($t, $field)),+ },
        })
    };
}

/// The contract of this build; `run_id` fills in the run's names.
pub fn layout(run_id: u64) -> serde_json::Value {
    let names = ServiceNames::new(run_id);
    json!({
        "schema_version": SCHEMA_VERSION,
        "constants": {
            "FRAME_SIDE": FRAME_SIDE,
            "FRAME_BYTES": FRAME_BYTES,
            "MAX_ACTION_DIM": MAX_ACTION_DIM,
            "MAX_STATE_DIM": MAX_STATE_DIM,
            "SCALARS_TOPIC_BYTES": SCALARS_TOPIC_BYTES,
            "SCALARS_TEXT_BYTES": SCALARS_TEXT_BYTES,
            "TAP_TOOLS": TAP_TOOLS,
            "TAP_BUFFER": TAP_BUFFER,
        },
        "flags": {
            "FIRST": flags::FIRST,
            "TERMINAL": flags::TERMINAL,
            "TRUNCATED": flags::TRUNCATED,
            "SUCCESS": flags::SUCCESS,
            "CONSTRAINT": flags::CONSTRAINT,
            "RANDOM_ACTION": flags::RANDOM_ACTION,
            "EVAL": flags::EVAL,
        },
        "types": {
            "TransitionHeader": layout!(TransitionHeader, schema_version, env_kind, run_id,
                actor_id, incarnation, env_index, step, episode, policy_version, seq),
            "Transition": layout!(Transition, header, reward, cost, flags, action_len,
                state_len, relaxations, action, state, frame),
            "ScalarsLine": layout!(ScalarsLine, schema_version, text_len, run_id, seq,
                topic, text),
        },
        "run": {
            "run_id": format!("{run_id:016x}"),
            "iceoryx2_prefix": topology::shm_prefix(run_id),
            "iceoryx2_root": topology::root_dir(run_id),
            "tap_transitions": names.tap_transitions,
            "tap_scalars": names.tap_scalars,
            "attributes": {
                topology::ATTR_SCHEMA: SCHEMA_VERSION.to_string(),
                topology::ATTR_RUN: format!("{run_id:016x}"),
            },
        },
    })
}
