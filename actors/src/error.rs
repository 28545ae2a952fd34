//! What an actor could not do, one variant per kind of failure; every
//! message names what was expected and what was found. The binary maps
//! [`ActorError::Schema`] to exit code 3.

use std::path::PathBuf;

use safepix_envs::EnvError;
use safepix_models::{ConfigError, ModelError};
use safepix_shm_schemas::topology::TopologyError;

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The learner's services advertise another schema version.
    #[error("{0}")]
    Schema(TopologyError),
    /// The run's services could not be opened (for another reason).
    #[error("actor {actor} cannot join run {run:016x}")]
    Join {
        actor: u32,
        run: u64,
        #[source]
        source: TopologyError,
    },
    /// The run's iceoryx2 configuration.
    #[error(transparent)]
    Topology(#[from] TopologyError),
    /// iceoryx2 refused an operation (a node, a WaitSet, a loan, a receive).
    #[error("{op}: {detail}")]
    Ipc { op: &'static str, detail: String },
    /// The run's `slac.json` or `ls3.json`.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The Safe SLAC schedule of a run directory.
    #[error("the Safe SLAC schedule of {}", dir.display())]
    Schedule {
        dir: PathBuf,
        #[source]
        source: ConfigError,
    },
    /// A burn device that would not open.
    #[error("{what}")]
    Device {
        what: &'static str,
        #[source]
        source: ModelError,
    },
    /// The env or its scripted policy.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A file or socket this actor reads or connects to.
    #[error("{op} {}", path.display())]
    Io {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A setting, a file's content or a moment this actor cannot act on.
    #[error("{0}")]
    Refused(String),
}

impl ActorError {
    /// iceoryx2's error of `op` (its Debug form: its Display says less).
    pub(crate) fn ipc<E: std::fmt::Debug>(op: &'static str) -> impl FnOnce(E) -> Self {
        move |e| Self::Ipc {
            op,
            detail: format!("{e:?}"),
        }
    }
}

/// Returns [`ActorError::Refused`] with the formatted message unless
/// `cond` holds.
macro_rules! ensure {
    ($cond:expr, $($message:tt)+) => {
        if !$cond {
            return Err($crate::ActorError::Refused(format!($($message)+)));
        }
    };
}
pub(crate) use ensure;
