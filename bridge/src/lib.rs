//! Actors on other hosts: a run's transitions up, its weights and control
//! down, over Zenoh (tcp, explicit endpoints, no scouting, the run's key).
//!
//! ```text
//!  actor host I                                      learner host
//!  actors ─shm─► agent ("safepix-learner" here)      hub (in `safepix train`/`collect`)
//!                 │  up: Hello, Transition{seq},        │ ─shm─► safepix/<run>/transitions ─► learner
//!                 │      Gone{actor, inc}, Done         │        (a proxy node per remote actor
//!                 └──────── tcp (Zenoh) ───────────────►│         incarnation: the learner's own
//!                 ◄─── down: Weights, Control ──────────┘         dead-actor handling covers it)
//! ```
//!
//! The learner and the actors do not know about Zenoh: on an actor host the
//! agent stands in for the learner (it creates the run's services under the
//! learner's node name), on the learner host the hub publishes into the
//! run's transitions service as one more publisher. Every transition crossing
//! carries a per-host sequence number: a loss or a duplicate is counted,
//! never silent. See docs/CLUSTER.md.

use std::path::Path;

use anyhow::Context;
use safepix_shm_schemas::{Control, SCHEMA_VERSION, Transition, WeightsHeader};

pub mod agent;
pub mod hub;

/// Zenoh user name every peer of a cluster authenticates as; the password is
/// the run's key.
const USER: &str = "safepix";

/// Zenoh's lease (ms): how long a silent peer keeps its session.
pub const LEASE_MS: u64 = 30_000;

/// Key expression of the hub's announcements of the runs it serves.
pub const KEY_ANNOUNCE: &str = "safepix/announce";
/// Liveliness token of a hub: agents exit when it goes.
pub const KEY_HUB: &str = "safepix/hub";

/// Key of a run's messages from actor host `host` up to the hub.
pub fn key_up(run_id: u64, host: u32) -> String {
    format!("safepix/{run_id:016x}/up/{host}")
}
/// Key of a run's messages from the hub down to every actor host.
pub fn key_down(run_id: u64) -> String {
    format!("safepix/{run_id:016x}/down")
}
/// Liveliness token of an actor host serving a run.
pub fn key_host(run_id: u64, host: u32) -> String {
    format!("safepix/{run_id:016x}/host/{host}")
}
/// Liveliness token of the hub's side of a run (the learner is up).
pub fn key_learner(run_id: u64) -> String {
    format!("safepix/{run_id:016x}/learner")
}

/// What the hub announces of a run, every half second while it lasts: what
/// an agent needs to stand in for the learner and start its actors.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RunAnnounce {
    pub schema_version: u32,
    pub run_id: u64,
    /// Actor slots of the run, local and remote (sizes the services).
    pub actors: usize,
    pub envs_per_actor: usize,
    /// Id of the first remote actor slot; host I owns
    /// `first_remote_actor + I * actors_per_host ..` (`actors_per_host` ids).
    pub first_remote_actor: usize,
    pub actors_per_host: usize,
    pub hosts: usize,
    /// `safepix` arguments of an actor of this run, before `--actor-id` and
    /// `--incarnation`.
    pub actor_args: Vec<String>,
    /// The run directory named in `actor_args`, when actors read files of
    /// it, and those files (path relative to it → contents): an agent writes
    /// them into its own copy and points its actors there.
    pub run_dir: Option<String>,
    pub files: std::collections::BTreeMap<String, String>,
    /// Hellos the hub has taken from each host in this run: a host that
    /// rejoins (its agent restarted) numbers its actors' incarnations from
    /// `epoch × 1000`, so they never repeat one the learner has seen, while a
    /// first join keeps the seeds of a single-host run (incarnation 0).
    pub host_epochs: Vec<u32>,
    /// Send transitions LZ4-compressed (`SAFEPIX_CLUSTER_COMPRESS=lz4`).
    #[serde(default)]
    pub compress: bool,
}

impl RunAnnounce {
    /// The actor ids of host `host`, or why it may not serve this run.
    pub fn slots_of(&self, host: u32) -> Result<std::ops::Range<usize>, String> {
        let host = host as usize;
        if host >= self.hosts {
            return Err(format!(
                "run {:016x} has {} remote host(s) (indices 0..{}); this is host {host}",
                self.run_id, self.hosts, self.hosts
            ));
        }
        let first = self.first_remote_actor + host * self.actors_per_host;
        Ok(first..first + self.actors_per_host)
    }

    /// The first incarnation host `host`'s actors take when it joins now.
    pub fn first_incarnation(&self, host: u32) -> u32 {
        self.host_epochs.get(host as usize).copied().unwrap_or(0) * 1000
    }
}

/// Plain `#[repr(C)]` types without padding whose every bit pattern is
/// valid: copied to and from the wire byte for byte (both ends speak the
/// same [`SCHEMA_VERSION`], checked by the hello and the announcement).
///
/// # Safety
/// Implement only for types with no padding bytes and no invalid bit patterns.
unsafe trait Plain: Copy {}
// SAFETY: integers, floats and arrays of them; the sizes below prove there
// is no padding (the sum of the fields' sizes).
unsafe impl Plain for Transition {}
// SAFETY: as above.
unsafe impl Plain for Control {}
// SAFETY: as above.
unsafe impl Plain for WeightsHeader {}
const _: () = {
    use safepix_shm_schemas::{FRAME_BYTES, MAX_ACTION_DIM, MAX_STATE_DIM};
    assert!(
        size_of::<Transition>()
            == 56 + 6 * 4 + 4 * MAX_ACTION_DIM + 8 * MAX_STATE_DIM + FRAME_BYTES
    );
    assert!(size_of::<Control>() == 32);
    assert!(size_of::<WeightsHeader>() == 48);
};

fn bytes_of<T: Plain>(t: &T) -> &[u8] {
    // SAFETY: `Plain` types have no padding, so every byte is initialised.
    unsafe { std::slice::from_raw_parts((t as *const T).cast::<u8>(), size_of::<T>()) }
}

fn read_plain<T: Plain>(b: &[u8]) -> Option<T> {
    (b.len() == size_of::<T>()).then(|| {
        // SAFETY: the length matches and every bit pattern of `T` is valid.
        unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) }
    })
}

/// Messages from an actor host up to the hub, in order on one publisher.
#[derive(Debug, Clone)]
pub enum Up {
    /// First message of a host in a run: its schema version and a nonce
    /// (a restarted agent sends a new one; its sequence numbers restart).
    Hello { schema_version: u32, nonce: u64 },
    Transition {
        seq: u64,
        transition: Box<Transition>,
    },
    /// An actor incarnation's process ended, after its last transition:
    /// `killed` when it died (its unfinished episodes are dropped).
    Gone {
        actor: u32,
        incarnation: u32,
        killed: bool,
    },
    /// The host's actors have all ended: their frame accounting.
    Done(HostFrames),
}

/// The frame accounting of one actor host's actors in one run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct HostFrames {
    pub actor_reports: u64,
    pub actors_unreported: u64,
    pub sent: u64,
    pub send_failures: u64,
    /// Transitions the agent took from its actors and published up.
    pub forwarded: u64,
    pub restarts: u64,
}

impl HostFrames {
    /// Adds another run's (or host's) accounting to this one.
    pub fn add(&mut self, o: &HostFrames) {
        self.actor_reports += o.actor_reports;
        self.actors_unreported += o.actors_unreported;
        self.sent += o.sent;
        self.send_failures += o.send_failures;
        self.forwarded += o.forwarded;
        self.restarts += o.restarts;
    }
}

impl Up {
    /// This process's hello, encoded: its schema version and a fresh nonce.
    pub fn hello() -> Vec<u8> {
        Up::Hello {
            schema_version: wire_schema_version(),
            nonce: nonce(),
        }
        .encode()
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(16 + size_of::<Transition>());
        match self {
            Up::Hello {
                schema_version,
                nonce,
            } => {
                out.push(1);
                out.extend(schema_version.to_le_bytes());
                out.extend(nonce.to_le_bytes());
            }
            Up::Transition { seq, transition } => {
                out.push(2);
                out.extend(seq.to_le_bytes());
                out.extend(bytes_of(transition.as_ref()));
            }
            Up::Gone {
                actor,
                incarnation,
                killed,
            } => {
                out.push(3);
                out.extend(actor.to_le_bytes());
                out.extend(incarnation.to_le_bytes());
                out.push(u8::from(*killed));
            }
            Up::Done(frames) => {
                out.push(4);
                out.extend(serde_json::to_vec(frames).expect("plain struct"));
            }
        }
        out
    }

    /// A transition's message straight from the sample it was read in: the
    /// raw bytes (tag 2), or LZ4-compressed (tag 5) when the run asks for it.
    pub fn encode_transition(seq: u64, t: &Transition, lz4: bool) -> Vec<u8> {
        let raw = bytes_of(t);
        if !lz4 {
            let mut out = Vec::with_capacity(9 + raw.len());
            out.push(2);
            out.extend(seq.to_le_bytes());
            out.extend(raw);
            return out;
        }
        let max = lz4_flex::block::get_maximum_output_size(raw.len());
        let mut out = vec![0u8; 9 + max];
        out[0] = 5;
        out[1..9].copy_from_slice(&seq.to_le_bytes());
        let n =
            lz4_flex::block::compress_into(raw, &mut out[9..]).expect("sized for the worst case");
        out.truncate(9 + n);
        out
    }

    pub fn decode(b: &[u8]) -> Result<Up, WireError> {
        let (&tag, rest) = b.split_first().ok_or(WireError::Empty)?;
        let u32_at = |i: usize| -> Result<u32, WireError> {
            rest.get(i..i + 4)
                .map(|s| u32::from_le_bytes(s.try_into().expect("4 bytes")))
                .ok_or(WireError::Short { tag })
        };
        let u64_at = |i: usize| -> Result<u64, WireError> {
            rest.get(i..i + 8)
                .map(|s| u64::from_le_bytes(s.try_into().expect("8 bytes")))
                .ok_or(WireError::Short { tag })
        };
        match tag {
            1 => Ok(Up::Hello {
                schema_version: u32_at(0)?,
                nonce: u64_at(4)?,
            }),
            2 => Ok(Up::Transition {
                seq: u64_at(0)?,
                transition: Box::new(
                    read_plain(&rest[8.min(rest.len())..]).ok_or(WireError::Short { tag })?,
                ),
            }),
            5 => {
                let seq = u64_at(0)?;
                // SAFETY: `Transition` is plain data; all zeros is a valid value.
                let mut t: Box<Transition> = Box::new(unsafe { std::mem::zeroed() });
                // SAFETY: `Plain`: every byte pattern is a valid `Transition`.
                let bytes = unsafe {
                    std::slice::from_raw_parts_mut(
                        (t.as_mut() as *mut Transition).cast::<u8>(),
                        size_of::<Transition>(),
                    )
                };
                match lz4_flex::block::decompress_into(&rest[8.min(rest.len())..], bytes) {
                    Ok(n) if n == size_of::<Transition>() => {
                        Ok(Up::Transition { seq, transition: t })
                    }
                    _ => Err(WireError::Short { tag }),
                }
            }
            3 => Ok(Up::Gone {
                actor: u32_at(0)?,
                incarnation: u32_at(4)?,
                killed: *rest.get(8).ok_or(WireError::Short { tag })? != 0,
            }),
            4 => serde_json::from_slice(rest)
                .map(Up::Done)
                .map_err(|_| WireError::Short { tag }),
            _ => Err(WireError::Tag(tag)),
        }
    }
}

/// Messages from the hub down to every actor host of a run.
#[derive(Debug, Clone, PartialEq)]
pub enum Down {
    Weights {
        header: WeightsHeader,
        blob: Vec<u8>,
    },
    Control(Control),
}

impl Down {
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Down::Weights { header, blob } => {
                let mut out = Vec::with_capacity(1 + size_of::<WeightsHeader>() + blob.len());
                out.push(10);
                out.extend(bytes_of(header));
                out.extend(blob);
                out
            }
            Down::Control(c) => {
                let mut out = vec![11];
                out.extend(bytes_of(c));
                out
            }
        }
    }

    pub fn decode(b: &[u8]) -> Result<Down, WireError> {
        let (&tag, rest) = b.split_first().ok_or(WireError::Empty)?;
        match tag {
            10 => {
                let h = size_of::<WeightsHeader>();
                let header = read_plain(rest.get(..h).ok_or(WireError::Short { tag })?)
                    .ok_or(WireError::Short { tag })?;
                Ok(Down::Weights {
                    header,
                    blob: rest[h..].to_vec(),
                })
            }
            11 => Ok(Down::Control(
                read_plain(rest).ok_or(WireError::Short { tag })?,
            )),
            _ => Err(WireError::Tag(tag)),
        }
    }
}

/// A message that is not one of ours (counted, never reinterpreted).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WireError {
    Empty,
    Tag(u8),
    Short { tag: u8 },
}

impl std::fmt::Display for WireError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WireError::Empty => write!(f, "an empty message"),
            WireError::Tag(t) => write!(f, "a message of unknown kind {t}"),
            WireError::Short { tag } => write!(f, "a message of kind {tag} of the wrong length"),
        }
    }
}

impl std::error::Error for WireError {}

/// Reads a cluster key file: one line of at least 32 hex digits, mode 0600
/// (a key others can read is refused).
pub fn read_key(path: &Path) -> anyhow::Result<String> {
    use std::os::unix::fs::PermissionsExt;
    let meta = std::fs::metadata(path).with_context(|| format!("read {}", path.display()))?;
    anyhow::ensure!(
        meta.permissions().mode() & 0o077 == 0,
        "the cluster key {} is readable by others (mode {:o}); chmod 600 it",
        path.display(),
        meta.permissions().mode() & 0o777
    );
    let key = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    let key = key.trim();
    anyhow::ensure!(
        key.len() >= 32 && key.bytes().all(|b| b.is_ascii_hexdigit()),
        "the cluster key {} is not at least 32 hex digits",
        path.display()
    );
    Ok(key.to_owned())
}

/// Writes a fresh random key to `path` with mode 0600.
pub fn write_new_key(path: &Path) -> anyhow::Result<()> {
    use std::io::{Read, Write};
    use std::os::unix::fs::OpenOptionsExt;
    let mut raw = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut raw))
        .context("read /dev/urandom")?;
    let hex: String = raw.iter().map(|b| format!("{b:02x}")).collect();
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("create {}", path.display()))?;
    writeln!(f, "{hex}").with_context(|| format!("write {}", path.display()))?;
    f.sync_all().context("sync the key")?;
    Ok(())
}

/// The Zenoh configuration of a cluster peer: tcp to or from the given
/// endpoints only, no multicast or gossip scouting, and user/password
/// authentication with the run's key on both sides (each side also checks
/// the other against a one-entry dictionary, written 0600 under `dir`).
fn zenoh_config(
    mode: &str,
    listen: &[String],
    connect: &[String],
    key: &str,
    dir: &Path,
) -> anyhow::Result<zenoh::Config> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let dict = dir.join(DICTIONARY);
    let _ = std::fs::remove_file(&dict);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&dict)
        .with_context(|| format!("create {}", dict.display()))?;
    writeln!(f, "{USER}:{key}")?;
    drop(f);
    let mut c = zenoh::Config::default();
    let mut set = |k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    let list = |v: &[String]| serde_json::to_string(v).expect("strings");
    set("mode", format!("\"{mode}\""))?;
    set("listen/endpoints", list(listen))?;
    set("connect/endpoints", list(connect))?;
    set("scouting/multicast/enabled", "false".into())?;
    set("scouting/gossip/enabled", "false".into())?;
    // A link cut shorter than the lease keeps the session (tcp retransmits,
    // nothing is lost or repeated); a peer whose process dies closes its
    // connection and is seen at once.
    set("transport/link/tx/lease", LEASE_MS.to_string())?;
    // A blocked publisher (the link cut, tcp's window full) waits as long
    // as the lease instead of closing the session after Zenoh's 5 s.
    set(
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        (LEASE_MS * 1000).to_string(),
    )?;
    set("transport/auth/usrpwd/user", format!("\"{USER}\""))?;
    set("transport/auth/usrpwd/password", format!("\"{key}\""))?;
    set(
        "transport/auth/usrpwd/dictionary_file",
        serde_json::to_string(&dict.display().to_string())?,
    )?;
    Ok(c)
}

/// The key dictionary's file name in a peer's private directory. Zenoh
/// reads it when the session opens; the peer removes it right after, so no
/// copy of the key outlives the open.
const DICTIONARY: &str = "safepix-cluster-users";

/// Removes the key dictionary [`zenoh_config`] wrote into `dir`.
fn forget_dictionary(dir: &Path) {
    let _ = std::fs::remove_file(dir.join(DICTIONARY));
}

/// A fresh 64-bit nonce.
fn nonce() -> u64 {
    let mut raw = [0u8; 8];
    let _ = std::fs::File::open("/dev/urandom")
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut raw));
    u64::from_le_bytes(raw) ^ u64::from(std::process::id())
}

/// The schema check of a peer's hello or announcement.
pub fn check_schema(theirs: u32, who: &str) -> Result<(), String> {
    let ours = wire_schema_version();
    if theirs == ours {
        Ok(())
    } else {
        Err(format!(
            "{who} speaks schema version {theirs} but this process speaks schema version {ours}; were they built from different versions?"
        ))
    }
}

/// The schema version this process speaks on the cluster link:
/// [`SCHEMA_VERSION`], unless `SAFEPIX_TEST_WIRE_SCHEMA` says otherwise
/// (only the test that proves a peer of another version is refused on both
/// sides sets it; it changes nothing in shared memory).
pub fn wire_schema_version() -> u32 {
    std::env::var("SAFEPIX_TEST_WIRE_SCHEMA")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(SCHEMA_VERSION)
}

/// Run 1 with 2 local actors and 2 remote hosts of 2 actors each (ids 2..6),
/// host I having said hello `host_epochs[I]` times: the tests' announcement.
#[cfg(test)]
impl RunAnnounce {
    pub(crate) fn for_tests(host_epochs: Vec<u32>) -> Self {
        RunAnnounce {
            schema_version: SCHEMA_VERSION,
            run_id: 1,
            actors: 6,
            envs_per_actor: 1,
            first_remote_actor: 2,
            actors_per_host: 2,
            hosts: 2,
            actor_args: vec![],
            run_dir: None,
            files: Default::default(),
            host_epochs,
            compress: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_shm_schemas::flags;

    fn transition() -> Transition {
        // SAFETY: `Transition` is plain data; all zeros is a valid value.
        let mut t: Transition = unsafe { std::mem::zeroed() };
        t.header.schema_version = SCHEMA_VERSION;
        t.header.run_id = 7;
        t.header.actor_id = 3;
        t.header.seq = 11;
        t.reward = 0.5;
        t.flags = flags::FIRST;
        t.frame[100] = 42;
        t
    }

    #[test]
    fn up_messages_round_trip() {
        let t = transition();
        for m in [
            Up::Hello {
                schema_version: 1,
                nonce: 99,
            },
            Up::Transition {
                seq: 5,
                transition: Box::new(t),
            },
            Up::Gone {
                actor: 4,
                incarnation: 2,
                killed: true,
            },
            Up::Done(HostFrames {
                sent: 10,
                ..HostFrames::default()
            }),
        ] {
            let wire = m.encode();
            assert_eq!(Up::decode(&wire).unwrap().encode(), wire, "{m:?}");
        }
    }

    #[test]
    fn compressed_transitions_round_trip_and_a_corrupt_one_is_refused() {
        let t = transition();
        let raw = Up::encode_transition(9, &t, false);
        let lz4 = Up::encode_transition(9, &t, true);
        assert!(lz4.len() * 4 < raw.len(), "{} vs {}", lz4.len(), raw.len());
        for wire in [&raw, &lz4] {
            let Up::Transition { seq, transition } = Up::decode(wire).unwrap() else {
                panic!("not a transition");
            };
            assert_eq!(seq, 9);
            assert_eq!(bytes_of(transition.as_ref()), bytes_of(&t));
        }
        let mut bad = lz4.clone();
        bad.truncate(bad.len() - 3);
        assert_eq!(Up::decode(&bad).unwrap_err(), WireError::Short { tag: 5 });
    }

    #[test]
    fn down_messages_round_trip() {
        let c = Control {
            schema_version: 1,
            command: 1,
            run_id: 7,
            seq: 3,
            phase: 2,
            policy_version: 5,
        };
        assert_eq!(
            Down::decode(&Down::Control(c).encode()).unwrap(),
            Down::Control(c)
        );
        let blob: Vec<u8> = (0..300u32).map(|i| i as u8).collect();
        let header = WeightsHeader {
            schema_version: 1,
            algorithm: 1,
            run_id: 7,
            layout_hash: 9,
            policy_version: 4,
            byte_len: blob.len() as u64,
            checksum: safepix_shm_schemas::checksum(&blob),
        };
        let m = Down::Weights { header, blob };
        assert_eq!(Down::decode(&m.encode()).unwrap(), m);
    }

    #[test]
    fn foreign_and_truncated_messages_are_refused_not_read() {
        assert_eq!(Up::decode(&[]).unwrap_err(), WireError::Empty);
        assert_eq!(Up::decode(&[77, 1, 2]).unwrap_err(), WireError::Tag(77));
        let mut t = Up::Transition {
            seq: 1,
            transition: Box::new(transition()),
        }
        .encode();
        t.truncate(t.len() - 1);
        assert_eq!(Up::decode(&t).unwrap_err(), WireError::Short { tag: 2 });
        assert_eq!(Down::decode(&[11, 0, 0]), Err(WireError::Short { tag: 11 }));
    }

    #[test]
    fn a_host_outside_the_run_is_refused_and_slots_do_not_overlap() {
        let a = RunAnnounce::for_tests(vec![0, 0]);
        assert_eq!(a.slots_of(0).unwrap(), 2..4);
        assert_eq!(a.slots_of(1).unwrap(), 4..6);
        assert!(a.slots_of(2).unwrap_err().contains("this is host 2"));
    }

    #[test]
    fn keys_must_be_private_and_long() {
        let dir = std::env::temp_dir().join(format!("spx-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("key");
        let _ = std::fs::remove_file(&p);
        write_new_key(&p).unwrap();
        assert_eq!(read_key(&p).unwrap().len(), 64);
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).unwrap();
        assert!(read_key(&p).unwrap_err().to_string().contains("chmod 600"));
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        std::fs::write(&p, "abc\n").unwrap();
        assert!(read_key(&p).unwrap_err().to_string().contains("32 hex"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_peer_of_another_schema_is_named() {
        let e = check_schema(SCHEMA_VERSION + 1, "host 1").unwrap_err();
        assert!(
            e.contains("schema version 2") && e.contains("schema version 1"),
            "{e}"
        );
    }
}
