//! Validation and episode assembly: the learner code shared by every
//! transport (shared memory in production, a Unix socket in the benchmark).

use std::collections::BTreeMap;

use safepix_shm_schemas::{SchemaError, Transition};

use crate::assembler::{Assembler, AssemblerStats};
use crate::dataset::Episode;

/// Counts of refused messages, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Rejections {
    pub total: u64,
    pub by_reason: BTreeMap<String, u64>,
}

/// Validates every message and assembles episodes.
#[derive(Debug)]
pub struct Ingest {
    run_id: u64,
    assembler: Assembler,
    rejections: Rejections,
    /// Valid messages seen.
    pub frames: u64,
}

impl Ingest {
    pub fn new(run_id: u64) -> Self {
        Self {
            run_id,
            assembler: Assembler::default(),
            rejections: Rejections::default(),
            frames: 0,
        }
    }

    /// Takes one message as read in place; returns an episode it completed.
    pub fn accept(&mut self, t: &Transition) -> Option<Episode> {
        self.accept_checked(t).1
    }

    /// As [`Self::accept`], and whether the message was valid.
    pub fn accept_checked(&mut self, t: &Transition) -> (bool, Option<Episode>) {
        if let Err(e) = t.validate(self.run_id) {
            self.reject(&e, t);
            return (false, None);
        }
        self.frames += 1;
        (true, self.assembler.push(t))
    }

    fn reject(&mut self, e: &SchemaError, t: &Transition) {
        let reason = match e {
            SchemaError::Version { .. } => "schema_version",
            SchemaError::RunId { .. } => "run_id",
            SchemaError::NonFinite { .. } => "non_finite",
            SchemaError::Length { .. } => "length",
            SchemaError::UnknownFlags { .. } => "flags",
            _ => "other",
        };
        if self.rejections.total < 10 {
            crate::progress::say(&format!(
                "learner: refused a transition from actor {} (step {}): {e}",
                t.header.actor_id, t.header.step
            ));
        }
        self.rejections.total += 1;
        *self
            .rejections
            .by_reason
            .entry(reason.to_owned())
            .or_default() += 1;
    }

    pub fn drop_actor(&mut self, actor_id: u32, incarnation: u32) -> usize {
        self.assembler.drop_actor(actor_id, incarnation)
    }

    pub fn stats(&self) -> AssemblerStats {
        self.assembler.stats()
    }

    pub fn rejections(&self) -> &Rejections {
        &self.rejections
    }
}
