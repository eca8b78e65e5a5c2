//! The allow-list: the only services a link carries, in both directions.

use uav_msgs::{
    ActuatorTopic, CameraTopic, ClockOffsetTopic, ClockProbeTopic, EventTopic, ImuTopic, Qos,
    SetpointTopic, Topic, TruthTopic,
};

/// The topics that cross a link (name and QoS, from their [`Topic`] descriptors), each as its
/// publish-subscribe service and its event service of the same name; every other service of the
/// run (request-response `param_*`, blackboards, anything a user or a test creates) stays in
/// its domain. The last is the links' own clock exchange ([`crate::clock`]).
pub const TOPICS: [(&str, Qos); 7] = [
    (ImuTopic::NAME, ImuTopic::QOS),
    (CameraTopic::NAME, CameraTopic::QOS),
    (SetpointTopic::NAME, SetpointTopic::QOS),
    (ActuatorTopic::NAME, ActuatorTopic::QOS),
    (TruthTopic::NAME, TruthTopic::QOS),
    (EventTopic::NAME, EventTopic::QOS),
    (ClockProbeTopic::NAME, ClockProbeTopic::QOS),
];

/// Services of ours that stay in their domain by design: refused without a word (the far
/// side's clock offset is an estimate of this side's link, for this side's processes).
pub const LOCAL_ONLY: [&str; 1] = [ClockOffsetTopic::NAME];

/// The place of `name` in [`TOPICS`], `None` for a service the link refuses.
pub fn topic_index(name: &str) -> Option<usize> {
    TOPICS.iter().position(|(n, _)| *n == name)
}

/// Whether the link carries the publish-subscribe and event services called `name`.
pub fn is_allowed(name: &str) -> bool {
    topic_index(name).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_allow_list_is_exactly_the_six_topics_of_uav_msgs_and_the_clock_exchange() {
        let names: Vec<&str> = TOPICS.iter().map(|(n, _)| *n).collect();
        assert_eq!(
            names,
            [
                "imu", "camera", "setpoint", "actuator", "truth", "events", "clock"
            ]
        );
        for name in names {
            assert!(is_allowed(name), "{name}");
        }
    }

    #[test]
    fn every_other_service_of_a_run_is_refused() {
        for name in [
            "param_plant",
            "param_position",
            "state_plant",
            "params-attitude",
            "imu_extra",
            "Imu",
            "",
            "link/wake/1",
            "clock_offset",
        ] {
            assert!(!is_allowed(name), "{name}");
        }
    }
}
