//! Assembles complete episodes from the interleaved transition streams of all
//! actors, and drops what a dead actor left unfinished.

use std::collections::HashMap;

use safepix_shm_schemas::{Transition, flags};

use crate::dataset::{Episode, StreamKey};

/// Messages reserved per new episode, so assembling a typical episode never
/// reallocates (and so never copies frames twice).
const EPISODE_CAPACITY: usize = 128;

/// Counters of what the assembler saw and refused.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AssemblerStats {
    /// Messages accepted into an episode.
    pub accepted: u64,
    /// Complete episodes handed out.
    pub completed: u64,
    /// Unfinished episodes dropped (their actor died or restarted, or their
    /// stream broke).
    pub dropped_episodes: u64,
    /// Messages inside dropped episodes.
    pub dropped_messages: u64,
    /// Messages that continued no open episode (e.g. the tail of a dropped one).
    pub orphans: u64,
}

/// Per-stream episode assembly.
#[derive(Debug, Default)]
pub struct Assembler {
    open: HashMap<StreamKey, Episode>,
    /// Newest incarnation seen per actor slot.
    newest_incarnation: HashMap<u32, u32>,
    stats: AssemblerStats,
}

impl Assembler {
    pub fn stats(&self) -> AssemblerStats {
        self.stats
    }

    /// Episodes currently being assembled.
    pub fn open_episodes(&self) -> usize {
        self.open.len()
    }

    /// Adds one validated message; returns the episode it completed, if any.
    /// Copies the message: this is the pipeline's one copy, into storage.
    pub fn push(&mut self, t: &Transition) -> Option<Episode> {
        let h = &t.header;
        let key = StreamKey {
            actor_id: h.actor_id,
            incarnation: h.incarnation,
            env_index: h.env_index,
        };
        // A newer incarnation of a slot means the older one is gone.
        let newest = self
            .newest_incarnation
            .entry(h.actor_id)
            .or_insert(h.incarnation);
        if h.incarnation > *newest {
            let old = *newest;
            *newest = h.incarnation;
            self.drop_where(|k| k.actor_id == h.actor_id && k.incarnation <= old);
        }
        if t.flags & flags::FIRST != 0 {
            if h.step != 0 {
                self.stats.orphans += 1;
                return None;
            }
            if let Some(broken) = self.open.remove(&key) {
                self.count_dropped(&broken);
            }
            let mut steps = Vec::with_capacity(EPISODE_CAPACITY);
            steps.push(*t);
            self.open.insert(
                key,
                Episode {
                    key,
                    episode: h.episode,
                    steps,
                },
            );
            self.stats.accepted += 1;
        } else {
            match self.open.get_mut(&key) {
                Some(ep) if ep.episode == h.episode && h.step as usize == ep.steps.len() => {
                    ep.steps.push(*t);
                    self.stats.accepted += 1;
                }
                Some(_) => {
                    // A gap or a foreign episode id: the open episode is broken.
                    let broken = self.open.remove(&key).expect("present");
                    self.count_dropped(&broken);
                    self.stats.orphans += 1;
                    return None;
                }
                None => {
                    self.stats.orphans += 1;
                    return None;
                }
            }
        }
        if t.ends_episode() {
            let done = self.open.remove(&key).expect("just pushed");
            self.stats.completed += 1;
            return Some(done);
        }
        None
    }

    /// Drops the unfinished episodes of an actor incarnation that died.
    pub fn drop_actor(&mut self, actor_id: u32, incarnation: u32) -> usize {
        self.drop_where(|k| k.actor_id == actor_id && k.incarnation == incarnation)
    }

    fn drop_where(&mut self, pred: impl Fn(&StreamKey) -> bool) -> usize {
        let keys: Vec<StreamKey> = self.open.keys().filter(|k| pred(k)).copied().collect();
        for k in &keys {
            let ep = self.open.remove(k).expect("listed");
            self.count_dropped(&ep);
        }
        keys.len()
    }

    fn count_dropped(&mut self, ep: &Episode) {
        self.stats.dropped_episodes += 1;
        self.stats.dropped_messages += ep.steps.len() as u64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_shm_schemas::{
        FRAME_BYTES, MAX_ACTION_DIM, MAX_STATE_DIM, SCHEMA_VERSION, TransitionHeader,
    };

    fn msg(actor: u32, inc: u32, episode: u64, step: u32, last: bool) -> Transition {
        Transition {
            header: TransitionHeader {
                schema_version: SCHEMA_VERSION,
                env_kind: 1,
                run_id: 1,
                actor_id: actor,
                incarnation: inc,
                env_index: 0,
                step,
                episode,
                policy_version: 0,
                seq: 0,
            },
            reward: -1.0,
            cost: 0.0,
            flags: if step == 0 { flags::FIRST } else { 0 }
                | if last { flags::TRUNCATED } else { 0 },
            action_len: 2,
            state_len: 2,
            relaxations: 0,
            action: [0.0; MAX_ACTION_DIM],
            state: [0.0; MAX_STATE_DIM],
            frame: [0; FRAME_BYTES],
        }
    }

    fn feed(
        a: &mut Assembler,
        actor: u32,
        inc: u32,
        episode: u64,
        steps: u32,
        finish: bool,
    ) -> Vec<Episode> {
        (0..=steps)
            .filter_map(|s| a.push(&msg(actor, inc, episode, s, finish && s == steps)))
            .collect()
    }

    #[test]
    fn interleaved_streams_complete_independently() {
        let mut a = Assembler::default();
        let mut done = vec![];
        for s in 0..=3u32 {
            done.extend(a.push(&msg(0, 0, 0, s, s == 3)));
            done.extend(a.push(&msg(1, 0, 0, s, s == 3)));
        }
        assert_eq!(done.len(), 2);
        assert!(
            done.iter()
                .all(|e| e.steps.len() == 4 && e.len_steps() == 3)
        );
        assert_eq!(a.open_episodes(), 0);
    }

    #[test]
    fn a_dead_actors_partial_episode_is_dropped_and_its_tail_ignored() {
        let mut a = Assembler::default();
        assert_eq!(feed(&mut a, 0, 0, 0, 5, true).len(), 1);
        assert!(feed(&mut a, 0, 0, 1, 2, false).is_empty());
        assert_eq!(a.drop_actor(0, 0), 1);
        // A late message of the dropped episode continues nothing.
        assert!(a.push(&msg(0, 0, 1, 3, false)).is_none());
        let st = a.stats();
        assert_eq!(
            (
                st.completed,
                st.dropped_episodes,
                st.dropped_messages,
                st.orphans
            ),
            (1, 1, 3, 1)
        );
    }

    #[test]
    fn a_restarted_actor_drops_the_previous_incarnations_partials() {
        let mut a = Assembler::default();
        feed(&mut a, 2, 0, 0, 4, false);
        feed(&mut a, 3, 0, 0, 4, false);
        let done = feed(&mut a, 2, 1, 0, 3, true);
        assert_eq!(done.len(), 1);
        assert_eq!(done[0].key.incarnation, 1);
        assert_eq!(a.stats().dropped_episodes, 1, "only actor 2's old partial");
        assert_eq!(a.open_episodes(), 1, "actor 3 still open");
    }

    #[test]
    fn a_gap_breaks_the_episode() {
        let mut a = Assembler::default();
        a.push(&msg(0, 0, 0, 0, false));
        a.push(&msg(0, 0, 0, 1, false));
        assert!(a.push(&msg(0, 0, 0, 3, true)).is_none());
        assert_eq!(a.stats().dropped_episodes, 1);
        assert_eq!(a.open_episodes(), 0);
    }
}
