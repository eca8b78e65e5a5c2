//! The settings of the services the link mirrors.
//!
//! The tunnel creates a mirror (the local copy of a service the other side offers) with the
//! *defaults* of the iceoryx2 config it is given, not with the origin's settings
//! (`iceoryx2_link_tunnel::resolver`: `ServiceDescription::with_default_settings`). Our own opens
//! ask for explicit QoS ([`uav_msgs::CONTROL_QOS`], [`uav_msgs::LOG_QOS`],
//! [`uav_msgs::EVENT_QOS`]) and iceoryx2 refuses an open that asks for more than the service has
//! (`DoesNotSupportRequestedMinBufferSize`, ...). So the tunnel gets a copy of the run's config
//! whose defaults cover every topic of the allow-list: the largest of our buffer and history
//! sizes, and the largest of our port and node counts plus the link's own
//! ([`LINK_PORTS`]), so that on a mirror our processes have at least the room they have on a
//! service they created. Safe overflow is on, as on every topic of ours.
//!
//! The price is memory: a publisher preallocates `max_subscribers x (buffer + borrowed)`
//! samples, so every publisher on a mirror (the link's, and ours on that side) holds the
//! deepest queue of any topic (the truth's, [`uav_msgs::LOG_BUFFER`]) for every subscriber slot.

use iceoryx2::config::Config;

use crate::allow::TOPICS;

/// What the link holds on each service it bridges: one publisher and one subscriber (an event
/// service: one notifier and one listener), on one node.
pub const LINK_PORTS: usize = 1;

/// Samples a subscriber of ours may borrow at once: `uav_runtime::ipc`'s opens ask for 2
/// (`subscriber_max_borrowed_samples(2)` in `open_pubsub`; no constant of its own to name).
pub const OUR_BORROWED_SAMPLES: usize = 2;

/// The run's config with its publish-subscribe and event defaults raised to cover every topic
/// of [`TOPICS`] (see the module doc); everything else (prefix, root) is the run's.
pub fn mirror_config(run: &Config) -> Config {
    let most = |f: fn(&uav_msgs::Qos) -> usize| TOPICS.iter().map(|(_, q)| f(q)).max().unwrap_or(0);
    let mut cfg = run.clone();
    let ps = &mut cfg.defaults.publish_subscribe;
    ps.publisher_history_size = ps.publisher_history_size.max(most(|q| q.history_size));
    ps.subscriber_max_buffer_size = ps
        .subscriber_max_buffer_size
        .max(most(|q| q.subscriber_max_buffer_size));
    ps.subscriber_max_borrowed_samples =
        ps.subscriber_max_borrowed_samples.max(OUR_BORROWED_SAMPLES);
    ps.max_publishers = ps
        .max_publishers
        .max(most(|q| q.max_publishers) + LINK_PORTS);
    ps.max_subscribers = ps
        .max_subscribers
        .max(most(|q| q.max_subscribers) + LINK_PORTS);
    ps.max_nodes = ps.max_nodes.max(most(|q| q.max_nodes) + LINK_PORTS);
    ps.enable_safe_overflow = true;
    let ev = &mut cfg.defaults.event;
    // An event twin is sized after its topic: notifiers = publishers, listeners = subscribers
    // (`uav_runtime::ipc::open_event`).
    ev.max_notifiers = ev
        .max_notifiers
        .max(most(|q| q.max_publishers) + LINK_PORTS);
    ev.max_listeners = ev
        .max_listeners
        .max(most(|q| q.max_subscribers) + LINK_PORTS);
    ev.max_nodes = ev.max_nodes.max(most(|q| q.max_nodes) + LINK_PORTS);
    cfg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mirror_offers_every_topic_its_qos_plus_the_links_own_ports() {
        let run = Config::default();
        let m = mirror_config(&run);
        let ps = &m.defaults.publish_subscribe;
        let ev = &m.defaults.event;
        for (name, q) in TOPICS {
            assert!(ps.publisher_history_size >= q.history_size, "{name}");
            assert!(
                ps.subscriber_max_buffer_size >= q.subscriber_max_buffer_size,
                "{name}"
            );
            assert!(
                ps.subscriber_max_buffer_size >= q.consumer_buffer_size,
                "{name}"
            );
            assert!(ps.max_publishers >= q.max_publishers + LINK_PORTS, "{name}");
            assert!(
                ps.max_subscribers >= q.max_subscribers + LINK_PORTS,
                "{name}"
            );
            assert!(ps.max_nodes >= q.max_nodes + LINK_PORTS, "{name}");
            assert_eq!(ps.enable_safe_overflow, q.enable_safe_overflow, "{name}");
            assert!(ev.max_notifiers >= q.max_publishers + LINK_PORTS, "{name}");
            assert!(ev.max_listeners >= q.max_subscribers + LINK_PORTS, "{name}");
            assert!(ev.max_nodes >= q.max_nodes + LINK_PORTS, "{name}");
        }
        assert!(ps.subscriber_max_borrowed_samples >= OUR_BORROWED_SAMPLES);
        // the largest of each, by value (an independent reading of uav_msgs' three QoS)
        assert_eq!(ps.subscriber_max_buffer_size, uav_msgs::LOG_BUFFER);
        assert_eq!(ps.publisher_history_size, 1);
        assert_eq!(ps.max_publishers, uav_msgs::EVENT_QOS.max_publishers + 1);
        assert_eq!(ps.max_subscribers, 10);
        assert_eq!(ps.max_nodes, 25);
    }

    #[test]
    fn a_mirror_config_keeps_the_runs_prefix_root_and_never_lowers_a_default() {
        let mut run = Config::default();
        run.defaults.publish_subscribe.max_subscribers = 40;
        run.defaults.event.max_listeners = 50;
        use iceoryx2::prelude::SemanticString;
        run.global.prefix = iceoryx2::prelude::FileName::new(b"uav.1.r.").unwrap();
        let m = mirror_config(&run);
        assert_eq!(m.global.prefix, run.global.prefix);
        assert_eq!(m.global.root_path(), run.global.root_path());
        assert_eq!(m.defaults.publish_subscribe.max_subscribers, 40);
        assert_eq!(m.defaults.event.max_listeners, 50);
    }
}
