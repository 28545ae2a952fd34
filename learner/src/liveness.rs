//! Finding actors that died, from iceoryx2's node registry.

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use safepix_shm_schemas::topology::parse_actor_node_name;

/// Lists the dead actor nodes of a run, removes their stale resources (which
/// also sends the dead-notifier event), and returns their (actor, incarnation).
pub fn reap_dead_actors<S: Service>(cfg: &Config) -> Vec<(u32, u32)> {
    let mut dead = vec![];
    let _ = Node::<S>::list(cfg, |state| {
        if let NodeState::Dead(view) = state {
            let who = view
                .details()
                .as_ref()
                .and_then(|d| parse_actor_node_name(&d.name().to_string()));
            if view.try_remove_stale_resources().is_ok() {
                dead.extend(who);
            }
        }
        CallbackProgression::Continue
    });
    dead
}
