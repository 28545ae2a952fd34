//! Safe SLAC's sequence replay (`safe-slac.md`, "Schedule"): a bounded ring
//! of windows of `window` consecutive observations of one episode, sampled
//! uniformly.
//!
//! Frames are stored once, as u8, in a ring of frame slots; a window is the
//! global indices of its frames (so a window never copies a frame and never
//! spans two episodes: it is built from the last `window` frames of one
//! actor stream's current episode). Streams of several actors interleave
//! freely. When the ring wraps, the oldest frames are overwritten and every
//! window that still names one of them is dropped — no window ever reads a
//! frame of another episode or a recycled slot. Memory is fixed at
//! construction: [`Replay::memory_bytes`].
//!
//! Messages are observation-aligned, as on the wire: message k carries oₖ
//! and the action, reward and cost that led to it. A window of messages
//! k−w+1 … k therefore holds w frames and the w − 1 transitions between them.

use std::collections::{HashMap, VecDeque};

use safepix_envs::rng::Rng;
use safepix_shm_schemas::FRAME_BYTES;

/// The size of a replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayConfig {
    /// Windows kept (the spec's 2e5).
    pub windows: usize,
    /// Frames per window (the spec's 11).
    pub window: usize,
    pub action_dim: usize,
    /// Actor streams expected at once: the frame ring holds `windows` +
    /// `streams × window` frames, so every kept window's frames are alive.
    pub streams: usize,
}

impl ReplayConfig {
    pub fn spec(action_dim: usize, streams: usize) -> Self {
        Self {
            windows: 200_000,
            window: 11,
            action_dim,
            streams,
        }
    }

    /// Frame slots of the ring.
    pub fn slots(&self) -> usize {
        self.windows + self.streams.max(1) * self.window
    }

    /// Bytes a replay of this size holds: frames, transitions, window indices.
    pub fn memory_bytes(&self) -> usize {
        let slots = self.slots();
        slots * FRAME_BYTES
            + 4 * slots * (self.action_dim + 2)
            + self.windows * (self.window * 8 + std::mem::size_of::<Vec<u64>>())
    }
}

/// Pushes between two sweeps for windows that name a recycled frame.
const PRUNE_EVERY: u64 = 1024;

/// A sampled batch, row-major: frames `[b, window, 64, 64, 3]` u8 as
/// rendered, actions `[b, window − 1, action_dim]`, rewards and costs
/// `[b, window − 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub frames: Vec<u8>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub costs: Vec<f32>,
    pub batch: usize,
}

/// The replay.
#[derive(Debug)]
pub struct Replay {
    cfg: ReplayConfig,
    slots: usize,
    frames: Vec<u8>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    costs: Vec<f32>,
    /// Global index of the next frame; frames `next − slots … next − 1` are alive.
    next: u64,
    /// Per stream: global indices of the current episode's newest frames.
    streams: HashMap<u64, VecDeque<u64>>,
    /// Windows as the global index of each of their frames, oldest first.
    windows: VecDeque<Vec<u64>>,
    pub dropped_windows: u64,
}

impl Replay {
    pub fn new(cfg: ReplayConfig) -> Self {
        assert!(
            cfg.window >= 2 && cfg.windows >= 1,
            "a replay of windows of ≥ 2 frames"
        );
        let slots = cfg.slots();
        Self {
            slots,
            frames: vec![0; slots * FRAME_BYTES],
            actions: vec![0.0; slots * cfg.action_dim],
            rewards: vec![0.0; slots],
            costs: vec![0.0; slots],
            next: 0,
            streams: HashMap::new(),
            windows: VecDeque::with_capacity(cfg.windows),
            dropped_windows: 0,
            cfg,
        }
    }

    /// Bytes held at most (frames, transitions, window indices).
    pub fn memory_bytes(&self) -> usize {
        self.cfg.memory_bytes()
    }

    /// Windows kept (a few may name a recycled frame until the next sweep;
    /// sampling skips those).
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    fn oldest_alive(&self) -> u64 {
        self.next.saturating_sub(self.slots as u64)
    }

    /// Appends message k of `stream`'s episode: its frame and the
    /// transition that led to it (ignored when `first`, the reset frame).
    pub fn push(
        &mut self,
        stream: u64,
        first: bool,
        frame: &[u8],
        action: &[f32],
        reward: f32,
        cost: f32,
    ) {
        assert_eq!(frame.len(), FRAME_BYTES, "one 64×64 RGB8 frame");
        assert_eq!(action.len(), self.cfg.action_dim, "the action's length");
        let g = self.next;
        self.next += 1;
        let slot = (g % self.slots as u64) as usize;
        self.frames[slot * FRAME_BYTES..(slot + 1) * FRAME_BYTES].copy_from_slice(frame);
        let a = self.cfg.action_dim;
        self.actions[slot * a..(slot + 1) * a].copy_from_slice(action);
        self.rewards[slot] = reward;
        self.costs[slot] = cost;

        let recent = self.streams.entry(stream).or_default();
        if first {
            recent.clear();
        }
        recent.push_back(g);
        if recent.len() > self.cfg.window {
            recent.pop_front();
        }
        if recent.len() == self.cfg.window {
            let w: Vec<u64> = recent.iter().copied().collect();
            if self.windows.len() == self.cfg.windows {
                self.windows.pop_front();
            }
            self.windows.push_back(w);
        }
        if self.next.is_multiple_of(PRUNE_EVERY) {
            self.prune();
        }
    }

    /// Drops the windows that name a recycled frame slot.
    fn prune(&mut self) {
        let oldest = self.oldest_alive();
        let before = self.windows.len();
        self.windows.retain(|w| w[0] >= oldest);
        self.dropped_windows += (before - self.windows.len()) as u64;
    }

    /// Forgets a stream's unfinished episode (a dead actor): its kept
    /// windows stay, no new window continues it.
    pub fn end_stream(&mut self, stream: u64) {
        self.streams.remove(&stream);
    }

    /// `batch` windows drawn uniformly with replacement.
    pub fn sample(&self, rng: &mut Rng, batch: usize) -> Option<Batch> {
        if self.windows.is_empty() {
            return None;
        }
        let (w, a) = (self.cfg.window, self.cfg.action_dim);
        let mut out = Batch {
            frames: Vec::with_capacity(batch * w * FRAME_BYTES),
            actions: Vec::with_capacity(batch * (w - 1) * a),
            rewards: Vec::with_capacity(batch * (w - 1)),
            costs: Vec::with_capacity(batch * (w - 1)),
            batch,
        };
        let oldest = self.oldest_alive();
        if self.windows.iter().all(|w| w[0] < oldest) {
            return None;
        }
        for _ in 0..batch {
            // Uniform over the live windows (rejecting the few stale ones).
            let window = loop {
                let i = (rng.next_u64() % self.windows.len() as u64) as usize;
                if self.windows[i][0] >= oldest {
                    break &self.windows[i];
                }
            };
            for (k, &g) in window.iter().enumerate() {
                let slot = (g % self.slots as u64) as usize;
                out.frames
                    .extend_from_slice(&self.frames[slot * FRAME_BYTES..(slot + 1) * FRAME_BYTES]);
                if k > 0 {
                    out.actions
                        .extend_from_slice(&self.actions[slot * a..(slot + 1) * a]);
                    out.rewards.push(self.rewards[slot]);
                    out.costs.push(self.costs[slot]);
                }
            }
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame that names its stream, episode and step in its first bytes.
    fn frame(stream: u64, episode: u64, step: u64) -> Vec<u8> {
        let mut f = vec![0u8; FRAME_BYTES];
        f[0] = stream as u8;
        f[1] = episode as u8;
        f[2] = step as u8;
        f
    }

    fn tiny(windows: usize, window: usize) -> Replay {
        Replay::new(ReplayConfig {
            windows,
            window,
            action_dim: 1,
            streams: 3,
        })
    }

    /// Three interleaved streams with episodes of different lengths.
    fn fill(r: &mut Replay, steps: u64) {
        let lengths = [7u64, 12, 5];
        let mut state = [(0u64, 0u64); 3]; // (episode, step)
        for t in 0..steps {
            let s = (t * 7 % 3) as usize;
            let (ep, k) = state[s];
            let f = frame(s as u64, ep, k);
            r.push(s as u64, k == 0, &f, &[k as f32], k as f32, (k % 2) as f32);
            state[s] = if k + 1 == lengths[s] {
                (ep + 1, 0)
            } else {
                (ep, k + 1)
            };
        }
    }

    #[test]
    fn windows_never_cross_episodes_or_streams() {
        let mut r = tiny(50, 4);
        fill(&mut r, 2000);
        assert!(!r.is_empty());
        let b = r.sample(&mut Rng::new(1), 200).unwrap();
        for i in 0..200 {
            let w = &b.frames[i * 4 * FRAME_BYTES..(i + 1) * 4 * FRAME_BYTES];
            let heads: Vec<&[u8]> = (0..4)
                .map(|k| &w[k * FRAME_BYTES..k * FRAME_BYTES + 3])
                .collect();
            for k in 1..4 {
                assert_eq!(heads[k][0], heads[0][0], "one stream");
                assert_eq!(heads[k][1], heads[0][1], "one episode");
                assert_eq!(heads[k][2], heads[k - 1][2] + 1, "consecutive steps");
                // The transition into frame k is the one its message carried.
                assert_eq!(b.actions[i * 3 + k - 1], f32::from(heads[k][2]));
                assert_eq!(b.rewards[i * 3 + k - 1], f32::from(heads[k][2]));
            }
        }
        // Stream 2's episodes (5 steps) give 2 windows each of 4 frames.
    }

    #[test]
    fn memory_is_bounded_and_old_windows_go() {
        let mut r = tiny(20, 4);
        let bytes = r.memory_bytes();
        fill(&mut r, 5000);
        assert!(r.len() <= 20);
        assert_eq!(r.memory_bytes(), bytes, "fixed at construction");
        assert_eq!(
            r.frames.len(),
            r.cfg.slots() * FRAME_BYTES,
            "frames stored once"
        );
        r.prune();
        // Every kept window is alive, and the newest ends at the newest frame.
        let oldest = r.oldest_alive();
        assert!(r.windows.iter().all(|w| w[0] >= oldest));
        assert_eq!(r.windows.back().unwrap()[3], r.next - 1);
    }

    #[test]
    fn an_ended_stream_does_not_continue_its_episode() {
        let mut r = tiny(10, 3);
        for k in 0..2 {
            r.push(9, k == 0, &frame(9, 0, k), &[0.0], 0.0, 0.0);
        }
        r.end_stream(9);
        // The restarted actor's next message (not a reset) must not join them.
        r.push(9, false, &frame(9, 0, 2), &[0.0], 0.0, 0.0);
        assert_eq!(r.len(), 0);
        assert!(r.sample(&mut Rng::new(0), 1).is_none());
    }

    #[test]
    fn a_slow_stream_loses_windows_to_the_ring_not_to_another_episode() {
        // Stream 0 pushes once while stream 1 pushes a whole ring: stream 0's
        // window would name recycled frames, and is never sampled.
        let mut r = tiny(8, 3);
        for k in 0..2 {
            r.push(0, k == 0, &frame(0, 0, k), &[0.0], 0.0, 0.0);
        }
        for k in 0..100 {
            r.push(1, k == 0, &frame(1, 0, k), &[k as f32], 0.0, 0.0);
        }
        r.push(0, false, &frame(0, 0, 2), &[2.0], 0.0, 0.0);
        let b = r.sample(&mut Rng::new(3), 50).unwrap();
        for i in 0..50 {
            assert_eq!(
                b.frames[i * 3 * FRAME_BYTES],
                1,
                "only stream 1's live windows"
            );
        }
    }

    #[test]
    fn the_spec_replay_is_about_two_and_a_half_gigabytes() {
        let bytes = ReplayConfig::spec(2, 8).memory_bytes();
        eprintln!("replay of 2e5 windows of 11 frames: {bytes} bytes");
        // One frame per window, not eleven: 11 × 12 288 × 2e5 would be 27 GB.
        assert!(bytes > 200_000 * FRAME_BYTES && bytes < 2 * 200_000 * FRAME_BYTES);
    }
}
