//! The run's tap: a lossy copy of what the learner validated (every valid
//! transition) and logged (every metrics line), for tools such as the
//! Python reader (`python/safepix_tap`). Published only while a tool is
//! subscribed; safe overflow on the services, so a tool that stalls loses
//! its oldest samples and one that dies is reaped with the actors' dead
//! nodes: neither ever holds up ingestion or training.
//!
//! While a tool is subscribed, transitions are tapped up to
//! [`MAX_TRANSITIONS_PER_SEC`] (a token bucket): every one of a training
//! run (hundreds to a few thousand a second), a sample of a collection or
//! benchmark that streams hundreds of thousands, so the copy into the tap
//! never costs ingestion more than a sliver of a core.
//!
//! Held by the learner loop's thread (iceoryx2 ports are not shared across
//! threads); lines logged on another thread are not tapped.

use std::cell::RefCell;
use std::time::Instant;

use iceoryx2::prelude::*;
use safepix_shm_schemas::topology::{TapPorts, create_tap};
use safepix_shm_schemas::{SCALARS_TEXT_BYTES, SCALARS_TOPIC_BYTES, Transition};
use serde::Serialize;

/// Most transitions tapped a second (13 kB each: about 65 MB/s of copying).
pub const MAX_TRANSITIONS_PER_SEC: f64 = 5_000.0;
/// The bucket's depth: a burst of this many goes out at once.
const BURST: f64 = 500.0;

/// What the tap published, in the learner's report.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct TapReport {
    /// Transitions and scalars lines sent to tools.
    pub transitions: u64,
    pub scalars: u64,
    /// Samples the tap could not loan or send (counted, never waited on).
    pub failed: u64,
    /// Transitions left out while a tool read, over the tap's rate.
    pub over_rate: u64,
    /// Scalars lines longer than a tap line holds (not tapped).
    pub too_long: u64,
}

/// The tap's two publishers, of whichever service flavour the learner runs on.
trait Ports {
    fn transition_readers(&self) -> usize;
    fn scalar_readers(&self) -> usize;
    /// Copies `t` into a loaned sample and sends it; whether it went.
    fn send_transition(&self, t: &Transition) -> bool;
    /// One scalars line; `None` when no sample could be loaned, else
    /// whether it went.
    fn send_scalars(&self, head: ScalarsHead, topic: &str, text: &str) -> Option<bool>;
    fn update_connections(&self);
}

/// The fields of a scalars sample besides its topic and text.
#[derive(Clone, Copy)]
struct ScalarsHead {
    schema_version: u32,
    run_id: u64,
    seq: u64,
}

impl<S: Service> Ports for TapPorts<S> {
    fn transition_readers(&self) -> usize {
        TapPorts::transition_readers(self)
    }

    fn scalar_readers(&self) -> usize {
        TapPorts::scalar_readers(self)
    }

    fn send_transition(&self, t: &Transition) -> bool {
        self.transitions.loan_uninit().ok().is_some_and(|mut s| {
            // SAFETY: copies one plain-data transition into the loaned,
            // properly aligned payload, which it then fully initializes.
            unsafe {
                std::ptr::copy_nonoverlapping(t, s.payload_mut().as_mut_ptr(), 1);
                s.assume_init().send().is_ok()
            }
        })
    }

    fn send_scalars(&self, head: ScalarsHead, topic: &str, text: &str) -> Option<bool> {
        let mut s = self.scalars.loan_uninit().ok()?;
        let p = s.payload_mut().as_mut_ptr();
        // SAFETY: every field of the loaned payload is written through raw
        // pointers before `assume_init`; byte arrays are valid for any bytes.
        // The caller checked that topic and text fit.
        Some(unsafe {
            std::ptr::addr_of_mut!((*p).schema_version).write(head.schema_version);
            std::ptr::addr_of_mut!((*p).text_len).write(text.len() as u32);
            std::ptr::addr_of_mut!((*p).run_id).write(head.run_id);
            std::ptr::addr_of_mut!((*p).seq).write(head.seq);
            let mut name = [0u8; SCALARS_TOPIC_BYTES];
            name[..topic.len()].copy_from_slice(topic.as_bytes());
            std::ptr::addr_of_mut!((*p).topic).write(name);
            let bytes = std::ptr::addr_of_mut!((*p).text).cast::<u8>();
            std::ptr::copy_nonoverlapping(text.as_ptr(), bytes, text.len());
            bytes
                .add(text.len())
                .write_bytes(0, SCALARS_TEXT_BYTES - text.len());
            s.assume_init().send().is_ok()
        })
    }

    fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections as _;
        self.transitions.update_connections().ok();
        self.scalars.update_connections().ok();
    }
}

struct Tap {
    ports: Box<dyn Ports>,
    run_id: u64,
    schema_version: u32,
    seq: u64,
    /// Token bucket of the transitions' rate.
    tokens: f64,
    refilled: Instant,
    report: TapReport,
}

thread_local! {
    static TAP: RefCell<Option<Tap>> = const { RefCell::new(None) };
}

/// Creates the run's tap services on this thread.
pub fn start<S: Service + 'static>(
    node: &Node<S>,
    run_id: u64,
    schema_version: u32,
) -> anyhow::Result<()> {
    let ports = create_tap(node, run_id, schema_version)?;
    TAP.with_borrow_mut(|t| {
        *t = Some(Tap {
            ports: Box::new(ports),
            run_id,
            schema_version,
            seq: 0,
            tokens: BURST,
            refilled: Instant::now(),
            report: TapReport::default(),
        });
    });
    Ok(())
}

/// A validated transition, to the tools subscribed.
pub fn transition(t: &Transition) {
    TAP.with_borrow_mut(|tap| {
        let Some(tap) = tap else { return };
        if tap.ports.transition_readers() == 0 {
            return;
        }
        let now = Instant::now();
        let elapsed = now.duration_since(tap.refilled).as_secs_f64();
        tap.refilled = now;
        tap.tokens = (tap.tokens + elapsed * MAX_TRANSITIONS_PER_SEC).min(BURST);
        if tap.tokens < 1.0 {
            tap.report.over_rate += 1;
            return;
        }
        tap.tokens -= 1.0;
        if tap.ports.send_transition(t) {
            tap.report.transitions += 1;
        } else {
            tap.report.failed += 1;
        }
    });
}

/// A metrics line on `topic`, to the tools subscribed.
pub fn scalars(topic: &str, line: &serde_json::Value) {
    TAP.with_borrow_mut(|tap| {
        let Some(tap) = tap else { return };
        if tap.ports.scalar_readers() == 0 {
            return;
        }
        let text = line.to_string();
        if text.len() > SCALARS_TEXT_BYTES || topic.len() > SCALARS_TOPIC_BYTES {
            tap.report.too_long += 1;
            return;
        }
        let head = ScalarsHead {
            schema_version: tap.schema_version,
            run_id: tap.run_id,
            seq: tap.seq,
        };
        let Some(sent) = tap.ports.send_scalars(head, topic, &text) else {
            tap.report.failed += 1;
            return;
        };
        tap.seq += 1;
        if sent {
            tap.report.scalars += 1;
        } else {
            tap.report.failed += 1;
        }
    });
}

/// Lets tools that subscribed since the last call receive (the learner's tick).
pub fn update_connections() {
    TAP.with_borrow(|tap| {
        if let Some(tap) = tap {
            tap.ports.update_connections();
        }
    });
}

/// What the tap published so far.
pub fn report() -> TapReport {
    TAP.with_borrow(|tap| tap.as_ref().map(|t| t.report.clone()).unwrap_or_default())
}

/// Closes the tap's ports (before the learner's node goes).
pub fn stop() {
    TAP.with_borrow_mut(|t| *t = None);
}
