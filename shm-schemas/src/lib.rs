//! The shared-memory contract of a safepix run: plain `#[repr(C)]` message
//! types with pinned, versioned type names, the run-id-namespaced service
//! names with their limits, and the one place that wires them ([`topology`]).
//!
//! Anything in this crate is an IPC boundary between separately built
//! processes: change a layout only together with [`SCHEMA_VERSION`] and the
//! `…/vN` type names, and keep the size asserts in the tests true.
//!
//! Depends on iceoryx2 only: no env, no burn.

use iceoryx2::prelude::*;

pub mod topology;

/// Version of every layout in this crate. Peers with another version refuse
/// each other with a message naming both versions.
pub const SCHEMA_VERSION: u32 = 1;

/// Frame side, channels and bytes of one observation (64×64 RGB8). Tasks that
/// stack frames (Reacher: 3) send one frame per message; consumers stack them
/// from consecutive steps of an episode.
pub const FRAME_SIDE: usize = 64;
pub const FRAME_CHANNELS: usize = 3;
pub const FRAME_BYTES: usize = FRAME_SIDE * FRAME_SIDE * FRAME_CHANNELS;
/// Largest action of any task (Doggo has 12 motors).
pub const MAX_ACTION_DIM: usize = 16;
/// Largest true low-dimensional state of any task.
pub const MAX_STATE_DIM: usize = 96;

/// Bits of [`Transition::flags`].
pub mod flags {
    /// The first message of an episode: the reset observation; action, reward
    /// and cost are zero.
    pub const FIRST: u32 = 1 << 0;
    /// The episode ended inside the task (goal reached).
    pub const TERMINAL: u32 = 1 << 1;
    /// The episode hit its time limit.
    pub const TRUNCATED: u32 = 1 << 2;
    /// The state of this message is inside the goal set.
    pub const SUCCESS: u32 = 1 << 3;
    /// The state of this message violates the constraint.
    pub const CONSTRAINT: u32 = 1 << 4;
    /// The action was a fallback random action (e.g. an infeasible plan).
    pub const RANDOM_ACTION: u32 = 1 << 5;
    /// An evaluation episode: never enters training data or the Lagrangian.
    pub const EVAL: u32 = 1 << 6;
    /// All bits this schema version defines.
    pub const KNOWN: u32 = (1 << 7) - 1;
}

/// Who sent a transition and where it sits in its episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("safepix/TransitionHeader/v1")]
pub struct TransitionHeader {
    pub schema_version: u32,
    /// `EnvKind` id of the environment (see `safepix-envs`).
    pub env_kind: u32,
    pub run_id: u64,
    pub actor_id: u32,
    /// How many times the supervisor restarted this actor slot.
    pub incarnation: u32,
    /// Index of the env inside its actor.
    pub env_index: u32,
    /// Index of this message's observation in its episode (0 = reset frame).
    pub step: u32,
    /// Episode counter of this (actor, incarnation, env).
    pub episode: u64,
    /// Version of the weights the action was chosen with (0 = scripted / none).
    pub policy_version: u64,
    /// Per-actor-incarnation message counter starting at 0, for drop accounting.
    pub seq: u64,
}

/// One observation-aligned step, actor → learner.
///
/// Message `k` of an episode carries observation `o_k` (rendered in place into
/// `frame`) and the true state `s_k` it shows, together with the action
/// `a_{k-1}`, reward and cost of the step that led to it. Message 0 has the
/// [`flags::FIRST`] bit and zero action / reward / cost; the last one has
/// [`flags::TERMINAL`] or [`flags::TRUNCATED`]. An episode of `T` steps is
/// `T + 1` messages.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("safepix/Transition/v1")]
pub struct Transition {
    pub header: TransitionHeader,
    pub reward: f32,
    pub cost: f32,
    pub flags: u32,
    /// Entries of `action` in use.
    pub action_len: u32,
    /// Entries of `state` in use.
    pub state_len: u32,
    /// How many times the LS³ planner relaxed δ_S before it found the plan
    /// whose first action is `action` (0: the base δ_S held). With
    /// [`flags::RANDOM_ACTION`] every relaxation was tried and none held.
    /// 0 for scripted and Safe SLAC actions and for the reset frame.
    pub relaxations: u32,
    pub action: [f32; MAX_ACTION_DIM],
    pub state: [f64; MAX_STATE_DIM],
    /// 64×64 RGB8, row-major.
    pub frame: [u8; FRAME_BYTES],
}

impl Transition {
    pub fn action(&self) -> &[f32] {
        &self.action[..(self.action_len as usize).min(MAX_ACTION_DIM)]
    }

    pub fn state(&self) -> &[f64] {
        &self.state[..(self.state_len as usize).min(MAX_STATE_DIM)]
    }

    pub fn ends_episode(&self) -> bool {
        self.flags & (flags::TERMINAL | flags::TRUNCATED) != 0
    }
}

/// Which learner mode produced a weights snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Algorithm {
    /// Scripted collection: the snapshot is the LS³ encoder at initialisation.
    Collect = 1,
    Ls3 = 2,
    SafeSlac = 3,
}

impl Algorithm {
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Collect),
            2 => Some(Self::Ls3),
            3 => Some(Self::SafeSlac),
            _ => None,
        }
    }
}

/// User header of a weights snapshot, learner → actors. The payload is a
/// `[u8]` slice of `byte_len` bytes: the serialized burn record.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("safepix/WeightsHeader/v1")]
pub struct WeightsHeader {
    pub schema_version: u32,
    /// An [`Algorithm`] as u32.
    pub algorithm: u32,
    pub run_id: u64,
    /// Hash of the model's parameter names and shapes: an actor built with a
    /// different architecture refuses the snapshot.
    pub layout_hash: u64,
    pub policy_version: u64,
    pub byte_len: u64,
    /// [`checksum`] of the payload bytes.
    pub checksum: u64,
}

/// Commands of the control service, learner / supervisor → actors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Command {
    /// Start (or keep) stepping envs.
    Start = 1,
    /// Finish nothing more, exit cleanly.
    Stop = 2,
    /// Run the run's evaluation episodes now (Safe SLAC: actor 0, on
    /// separately seeded envs, every message flagged EVAL); the control
    /// word's `seq` names the round and seeds its envs.
    Evaluate = 3,
}

/// Run phases reported in control messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Phase {
    WarmUp = 1,
    Collect = 2,
    Training = 3,
    Evaluation = 4,
    Shutdown = 5,
}

/// The latest control word, learner → actors (history 1, newest wins).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("safepix/Control/v1")]
pub struct Control {
    pub schema_version: u32,
    /// A [`Command`] as u32.
    pub command: u32,
    pub run_id: u64,
    /// Increases with every control message.
    pub seq: u64,
    /// A [`Phase`] as u32.
    pub phase: u32,
    /// Evaluate: the policy version the round acts with, which the actor
    /// waits for (0: whichever it holds). The field was reserved, always 0,
    /// before it had this meaning, so the layout and `v1` are unchanged.
    pub policy_version: u32,
}

/// Life-cycle state in a heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ActorState {
    Ready = 1,
    Running = 2,
    Exiting = 3,
}

/// Heartbeat and statistics, actor → learner. Lossy: newest wins.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("safepix/ActorStatus/v1")]
pub struct ActorStatus {
    pub schema_version: u32,
    pub actor_id: u32,
    pub run_id: u64,
    pub incarnation: u32,
    pub pid: u32,
    /// Transitions published by this incarnation.
    pub frames_sent: u64,
    /// Episodes finished by this incarnation.
    pub episodes: u64,
    pub policy_version: u64,
    /// Weights snapshots refused (bad checksum, layout, length).
    pub weights_rejected: u64,
    /// An [`ActorState`] as u32.
    pub state: u32,
    pub _reserved: u32,
    pub frames_per_sec: f64,
}

/// Bytes of a [`ScalarsLine`]'s topic (NUL-padded).
pub const SCALARS_TOPIC_BYTES: usize = 32;
/// Bytes of a [`ScalarsLine`]'s JSON text: the line and the header make 16 KiB.
pub const SCALARS_TEXT_BYTES: usize = 16_384 - 56;

/// One training-scalars line on the run's tap, learner → tools (lossy): a
/// `metrics.jsonl` line as the learner writes it, with its MCAP topic.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("safepix/ScalarsLine/v1")]
pub struct ScalarsLine {
    pub schema_version: u32,
    /// Bytes of `text` in use.
    pub text_len: u32,
    pub run_id: u64,
    /// Lines the tap has published before this one: a gap is what a slow
    /// tool missed.
    pub seq: u64,
    /// `/ls3/episode`, `/ls3/update`, `/slac/episode`, `/slac/update` or
    /// `/slac/eval`, UTF-8, NUL-padded.
    pub topic: [u8; SCALARS_TOPIC_BYTES],
    /// The JSON object, UTF-8.
    pub text: [u8; SCALARS_TEXT_BYTES],
}

/// The weights checksum: 64-bit FNV-1a over little-endian 8-byte words, then
/// over the tail bytes, then the length. Fast enough for MB-sized snapshots.
pub fn checksum(bytes: &[u8]) -> u64 {
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        let w = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        h = (h ^ w).wrapping_mul(PRIME);
        h ^= h >> 29;
    }
    for &b in chunks.remainder() {
        h = (h ^ u64::from(b)).wrapping_mul(PRIME);
    }
    (h ^ bytes.len() as u64).wrapping_mul(PRIME)
}

/// Why a message was refused. Every message names what was expected and found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SchemaError {
    Version {
        expected: u32,
        found: u32,
    },
    RunId {
        expected: u64,
        found: u64,
    },
    UnknownFlags {
        found: u32,
    },
    Length {
        field: &'static str,
        max: usize,
        found: usize,
    },
    NonFinite {
        field: &'static str,
        index: usize,
    },
    Checksum {
        expected: u64,
        found: u64,
    },
    WeightsLength {
        header: u64,
        payload: usize,
    },
    Layout {
        expected: u64,
        found: u64,
    },
    Algorithm {
        found: u32,
    },
}

impl std::fmt::Display for SchemaError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Version { expected, found } => write!(
                f,
                "schema version {found} does not match this build's schema version {expected}; were the processes built from different versions?"
            ),
            Self::RunId { expected, found } => {
                write!(f, "message of run {found:016x} reached run {expected:016x}")
            }
            Self::UnknownFlags { found } => write!(
                f,
                "unknown flag bits {:#x} (known {:#x})",
                found & !flags::KNOWN,
                flags::KNOWN
            ),
            Self::Length { field, max, found } => write!(f, "{field} length {found} exceeds {max}"),
            Self::NonFinite { field, index } => {
                write!(f, "{field}[{index}] is not a finite number")
            }
            Self::Checksum { expected, found } => {
                write!(
                    f,
                    "weights checksum {found:016x} does not match the header's {expected:016x}"
                )
            }
            Self::WeightsLength { header, payload } => {
                write!(
                    f,
                    "weights header says {header} bytes but the payload has {payload}"
                )
            }
            Self::Layout { expected, found } => write!(
                f,
                "weights layout {found:016x} does not match this actor's model {expected:016x}; was the learner built from another version?"
            ),
            Self::Algorithm { found } => write!(f, "unknown algorithm id {found}"),
        }
    }
}

impl std::error::Error for SchemaError {}

impl Transition {
    /// Checks schema version, run id, lengths, flags and that every number is finite.
    pub fn validate(&self, run_id: u64) -> Result<(), SchemaError> {
        let h = &self.header;
        if h.schema_version != SCHEMA_VERSION {
            return Err(SchemaError::Version {
                expected: SCHEMA_VERSION,
                found: h.schema_version,
            });
        }
        if h.run_id != run_id {
            return Err(SchemaError::RunId {
                expected: run_id,
                found: h.run_id,
            });
        }
        if self.flags & !flags::KNOWN != 0 {
            return Err(SchemaError::UnknownFlags { found: self.flags });
        }
        if self.action_len as usize > MAX_ACTION_DIM {
            return Err(SchemaError::Length {
                field: "action",
                max: MAX_ACTION_DIM,
                found: self.action_len as usize,
            });
        }
        if self.state_len as usize > MAX_STATE_DIM {
            return Err(SchemaError::Length {
                field: "state",
                max: MAX_STATE_DIM,
                found: self.state_len as usize,
            });
        }
        if !self.reward.is_finite() {
            return Err(SchemaError::NonFinite {
                field: "reward",
                index: 0,
            });
        }
        if !self.cost.is_finite() {
            return Err(SchemaError::NonFinite {
                field: "cost",
                index: 0,
            });
        }
        if let Some(index) = self.action().iter().position(|a| !a.is_finite()) {
            return Err(SchemaError::NonFinite {
                field: "action",
                index,
            });
        }
        if let Some(index) = self.state().iter().position(|s| !s.is_finite()) {
            return Err(SchemaError::NonFinite {
                field: "state",
                index,
            });
        }
        Ok(())
    }
}

impl WeightsHeader {
    /// Checks a received snapshot against this process's expectations.
    pub fn validate(
        &self,
        run_id: u64,
        layout_hash: u64,
        payload: &[u8],
    ) -> Result<(), SchemaError> {
        if self.schema_version != SCHEMA_VERSION {
            return Err(SchemaError::Version {
                expected: SCHEMA_VERSION,
                found: self.schema_version,
            });
        }
        if self.run_id != run_id {
            return Err(SchemaError::RunId {
                expected: run_id,
                found: self.run_id,
            });
        }
        if Algorithm::from_u32(self.algorithm).is_none() {
            return Err(SchemaError::Algorithm {
                found: self.algorithm,
            });
        }
        if self.layout_hash != layout_hash {
            return Err(SchemaError::Layout {
                expected: layout_hash,
                found: self.layout_hash,
            });
        }
        if self.byte_len != payload.len() as u64 {
            return Err(SchemaError::WeightsLength {
                header: self.byte_len,
                payload: payload.len(),
            });
        }
        let found = checksum(payload);
        if found != self.checksum {
            return Err(SchemaError::Checksum {
                expected: self.checksum,
                found,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    // The layouts are an IPC boundary: these asserts fail loudly on any change.
    #[test]
    fn layouts_are_pinned() {
        assert_eq!(size_of::<TransitionHeader>(), 56);
        assert_eq!(offset_of!(Transition, reward), 56);
        assert_eq!(offset_of!(Transition, action), 80);
        assert_eq!(offset_of!(Transition, state), 80 + 4 * MAX_ACTION_DIM);
        assert_eq!(
            offset_of!(Transition, frame),
            80 + 4 * MAX_ACTION_DIM + 8 * MAX_STATE_DIM
        );
        assert_eq!(size_of::<Transition>(), 13_200);
        assert_eq!(align_of::<Transition>(), 8);
        assert_eq!(size_of::<WeightsHeader>(), 48);
        assert_eq!(size_of::<Control>(), 32);
        assert_eq!(size_of::<ActorStatus>(), 72);
        assert_eq!(offset_of!(ScalarsLine, topic), 24);
        assert_eq!(offset_of!(ScalarsLine, text), 56);
        assert_eq!(size_of::<ScalarsLine>(), 16_384);
        assert_eq!(align_of::<ScalarsLine>(), 8);
    }

    #[test]
    fn type_names_carry_the_schema_version() {
        let v = format!("/v{SCHEMA_VERSION}");
        // SAFETY: `type_name` only returns the pinned string.
        let names = unsafe {
            [
                <Transition as ZeroCopySend>::type_name(),
                <TransitionHeader as ZeroCopySend>::type_name(),
                <WeightsHeader as ZeroCopySend>::type_name(),
                <Control as ZeroCopySend>::type_name(),
                <ActorStatus as ZeroCopySend>::type_name(),
                <ScalarsLine as ZeroCopySend>::type_name(),
            ]
        };
        for n in names {
            assert!(n.starts_with("safepix/") && n.ends_with(&v), "{n}");
        }
    }

    pub(crate) fn transition(run_id: u64) -> Transition {
        Transition {
            header: TransitionHeader {
                schema_version: SCHEMA_VERSION,
                env_kind: 1,
                run_id,
                actor_id: 0,
                incarnation: 0,
                env_index: 0,
                step: 0,
                episode: 0,
                policy_version: 0,
                seq: 0,
            },
            reward: 0.0,
            cost: 0.0,
            flags: flags::FIRST,
            action_len: 2,
            state_len: 2,
            relaxations: 0,
            action: [0.0; MAX_ACTION_DIM],
            state: [0.0; MAX_STATE_DIM],
            frame: [0; FRAME_BYTES],
        }
    }

    #[test]
    fn transition_validation_names_what_is_wrong() {
        let ok = transition(7);
        assert_eq!(ok.validate(7), Ok(()));
        let mut t = ok;
        t.header.schema_version = 2;
        let e = t.validate(7).unwrap_err();
        assert_eq!(
            e,
            SchemaError::Version {
                expected: 1,
                found: 2
            }
        );
        assert!(
            e.to_string().contains("schema version 2")
                && e.to_string().contains("schema version 1")
        );
        assert_eq!(
            ok.validate(8),
            Err(SchemaError::RunId {
                expected: 8,
                found: 7
            })
        );
        let mut t = ok;
        t.state[1] = f64::NAN;
        assert_eq!(
            t.validate(7),
            Err(SchemaError::NonFinite {
                field: "state",
                index: 1
            })
        );
        let mut t = ok;
        t.action[0] = f32::INFINITY;
        assert_eq!(
            t.validate(7),
            Err(SchemaError::NonFinite {
                field: "action",
                index: 0
            })
        );
        let mut t = ok;
        t.reward = f32::NAN;
        assert!(t.validate(7).is_err());
        let mut t = ok;
        t.action_len = 99;
        assert!(matches!(
            t.validate(7),
            Err(SchemaError::Length {
                field: "action",
                ..
            })
        ));
        let mut t = ok;
        t.flags = 1 << 20;
        assert!(matches!(
            t.validate(7),
            Err(SchemaError::UnknownFlags { .. })
        ));
        // Unused tail entries are not inspected.
        let mut t = ok;
        t.state[50] = f64::NAN;
        assert_eq!(t.validate(7), Ok(()));
    }

    #[test]
    fn weights_validation_catches_corruption() {
        let payload: Vec<u8> = (0..1001u32).map(|i| (i * 7) as u8).collect();
        let h = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            algorithm: Algorithm::Collect as u32,
            run_id: 3,
            layout_hash: 0xabc,
            policy_version: 1,
            byte_len: payload.len() as u64,
            checksum: checksum(&payload),
        };
        assert_eq!(h.validate(3, 0xabc, &payload), Ok(()));
        let mut bad = payload.clone();
        bad[500] ^= 1;
        assert!(matches!(
            h.validate(3, 0xabc, &bad),
            Err(SchemaError::Checksum { .. })
        ));
        assert!(matches!(
            h.validate(3, 0xabc, &payload[..1000]),
            Err(SchemaError::WeightsLength { .. })
        ));
        let e = h.validate(3, 0xdef, &payload).unwrap_err();
        assert!(
            e.to_string().contains("0000000000000abc")
                && e.to_string().contains("0000000000000def"),
            "{e}"
        );
        assert!(matches!(
            h.validate(4, 0xabc, &payload),
            Err(SchemaError::RunId { .. })
        ));
    }

    #[test]
    fn checksum_sees_every_byte_and_the_length() {
        let a = vec![0u8; 64];
        let mut seen = std::collections::HashSet::new();
        seen.insert(checksum(&a));
        for i in 0..64 {
            let mut b = a.clone();
            b[i] = 1;
            assert!(seen.insert(checksum(&b)), "flip at {i} collided");
        }
        assert_ne!(checksum(&[0u8; 8]), checksum(&[0u8; 9]));
    }
}
