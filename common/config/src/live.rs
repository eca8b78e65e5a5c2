//! The keys that may change in flight (`uav-stack param set`): the gains of the two laws and
//! the time-scale parameter `eps`, each owned by the process whose law uses it. Everything else
//! (rates, cores, modes, timeouts, the scenario) is fixed for a run's life: the schedule, the
//! pinning and the failsafes were set up from it, and the stability analysis of the run is of
//! those values.

use crate::{Config, ConfigError};

/// A key that may change in flight and the process that applies it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LiveKey {
    /// Dotted key, as in the TOML (`attitude.l`).
    pub key: &'static str,
    /// The process whose law uses it (`position` or `attitude`).
    pub owner: &'static str,
}

/// Every live key, in the order `param list` shows them.
pub const LIVE_KEYS: [LiveKey; 7] = [
    LiveKey {
        key: "position.kx",
        owner: "position",
    },
    LiveKey {
        key: "position.kv",
        owner: "position",
    },
    LiveKey {
        key: "position.k1",
        owner: "position",
    },
    LiveKey {
        key: "attitude.l",
        owner: "attitude",
    },
    LiveKey {
        key: "attitude.l1",
        owner: "attitude",
    },
    LiveKey {
        key: "attitude.l2",
        owner: "attitude",
    },
    LiveKey {
        key: "attitude.eps",
        owner: "attitude",
    },
];

/// The live key `key`, if it is one.
pub fn live_key(key: &str) -> Option<LiveKey> {
    LIVE_KEYS.into_iter().find(|k| k.key == key)
}

fn field<'a>(config: &'a mut Config, key: &str) -> Option<&'a mut f64> {
    Some(match key {
        "position.kx" => &mut config.position.kx,
        "position.kv" => &mut config.position.kv,
        "position.k1" => &mut config.position.k1,
        "attitude.l" => &mut config.attitude.l,
        "attitude.l1" => &mut config.attitude.l1,
        "attitude.l2" => &mut config.attitude.l2,
        "attitude.eps" => &mut config.attitude.eps,
        _ => return None,
    })
}

/// The value of live key `key` in `config`.
pub fn get(config: &Config, key: &str) -> Option<f64> {
    Some(match key {
        "position.kx" => config.position.kx,
        "position.kv" => config.position.kv,
        "position.k1" => config.position.k1,
        "attitude.l" => config.attitude.l,
        "attitude.l1" => config.attitude.l1,
        "attitude.l2" => config.attitude.l2,
        "attitude.eps" => config.attitude.eps,
        _ => return None,
    })
}

/// Sets live key `key` to `value` if the configuration's own rules accept the result (every
/// rule, as `Config::validate` checks a file); on a violation `config` is left as it was and
/// the error names the key and the rule.
pub fn set(config: &mut Config, key: &str, value: f64) -> Result<(), ConfigError> {
    let Some(slot) = field(config, key) else {
        return Err(not_live(key));
    };
    let old = std::mem::replace(slot, value);
    let checked = config.validate();
    if checked.is_err() {
        *field(config, key).expect("the key was found") = old;
    }
    checked
}

/// The value of any key of `config` (live or not) as TOML writes it; `None` for no key.
pub fn value_text(config: &Config, key: &str) -> Option<String> {
    let mut at = toml::Value::try_from(config).expect("a config serializes");
    for part in key.split('.') {
        at = at.get(part)?.clone();
    }
    (!at.is_table()).then(|| at.to_string())
}

/// Whether `key` is a key of the configuration (live or not).
pub fn is_config_key(key: &str) -> bool {
    let schema = toml::Value::try_from(Config::default()).expect("defaults serialise");
    let mut at = &schema;
    for part in key.split('.') {
        match at.get(part) {
            Some(v) => at = v,
            None => return false,
        }
    }
    !at.is_table()
}

/// Why `key` cannot be set in flight: not a key at all, or fixed for the run's life.
pub fn not_live(key: &str) -> ConfigError {
    let live: Vec<&str> = LIVE_KEYS.iter().map(|k| k.key).collect();
    let live = live.join(", ");
    if !is_config_key(key) {
        return ConfigError::new(key, "", format!("no such key (the live keys are {live})"));
    }
    let section = key.split('.').next().unwrap_or_default();
    let what = if key.ends_with("_hz") || section == "plant" {
        "rates and the plant are fixed for the run's life (the schedule and the physics were set up from them)"
    } else if section == "cores" || section == "realtime" || section == "lockstep" {
        "cores, scheduling and modes are fixed for the run's life (each process was pinned and scheduled from them at start-up)"
    } else {
        "only the gains and eps change in flight"
    };
    ConfigError::new(
        key,
        "",
        format!("cannot change in flight: {what}; the live keys are {live}"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_key_is_set_within_the_rules_and_refused_outside_them() {
        let mut c = Config::default();
        set(&mut c, "attitude.l", 12.0).unwrap();
        assert_eq!(get(&c, "attitude.l"), Some(12.0));
        assert_eq!(c.attitude_gains().l, 12.0);
        let e = set(&mut c, "attitude.eps", -1.0).unwrap_err();
        assert_eq!(e.key, "attitude.eps");
        assert!(e.rule.contains("> 0"), "{e}");
        assert_eq!(
            c.attitude.eps,
            Config::default().attitude.eps,
            "left as it was"
        );
        for k in LIVE_KEYS {
            assert!(is_config_key(k.key), "{}", k.key);
            assert!(get(&c, k.key).is_some());
        }
    }

    #[test]
    fn a_fixed_key_and_an_unknown_one_are_refused_with_the_reason() {
        let mut c = Config::default();
        let e = set(&mut c, "plant.physics_hz", 1000.0).unwrap_err();
        assert_eq!(e.key, "plant.physics_hz");
        assert!(e.rule.contains("cannot change in flight"), "{e}");
        assert!(e.rule.contains("attitude.l"), "names the live keys: {e}");
        assert!(not_live("cores.plant").rule.contains("pinned"));
        let e = set(&mut c, "attitude.nope", 1.0).unwrap_err();
        assert!(e.rule.contains("no such key"), "{e}");
        assert!(!is_config_key("attitude"), "a section is not a key");
        assert_eq!(value_text(&c, "plant.physics_hz").as_deref(), Some("4000"));
        assert_eq!(value_text(&c, "plant"), None);
    }
}
