//! The zenoh session of a link: a peer that reaches exactly the endpoints it is given.
//!
//! Every key is set explicitly, so that zenoh's defaults (which scout the network and connect
//! to whatever answers) never apply:
//!
//! | key | value | why |
//! |---|---|---|
//! | `mode` | `"peer"` | a link talks to the other link directly, no router in between |
//! | `scouting/multicast/enabled` | `false` | no UDP multicast scouting (224.0.0.224:7446) |
//! | `scouting/multicast/listen` | `false` | nor answering other sessions' scouts |
//! | `scouting/multicast/autoconnect` | `[]` | nor connecting to what scouting finds |
//! | `scouting/gossip/enabled` | `false` | a peer does not learn other peers' locators from its peers |
//! | `scouting/gossip/autoconnect` | `[]` | nor connects to them |
//! | `listen/endpoints` | the `--listen` ones, `[]` if none | a peer's default listens on `tcp/[::]:0`, every interface |
//! | `listen/timeout_ms`, `listen/exit_on_failure` | `0`, `true` | a listen endpoint that cannot be bound fails the start |
//! | `connect/endpoints` | the `--connect` ones, `[]` if none | the only addresses ever contacted |
//! | `connect/timeout_ms`, `connect/exit_on_failure` | `-1`, `false` | a peer that is not up yet is retried forever, in the background |
//! | `connect/retry` | 250 ms, doubling, at most 1 s | how often; a lost connection is retried the same way |
//! | `namespace` | `uav-rt/<run id>` | every key of the session (liveliness, queries, data) is under it, so two runs on one zenoh network never meet (zenoh keys carry no iceoryx2 domain) |
//! | `adminspace/enabled` | `false` | nothing of the session is queryable from outside |

use std::str::FromStr;

use zenoh::config::EndPoint;

use crate::LinkError;

/// First wait before retrying a `--connect` endpoint (doubling up to [`CONNECT_RETRY_MAX_MS`]).
pub const CONNECT_RETRY_INIT_MS: u64 = 250;
/// Longest wait between two attempts to reach a `--connect` endpoint.
pub const CONNECT_RETRY_MAX_MS: u64 = 1000;

/// The zenoh namespace of run `run_id`: every key the link's session uses is under it.
pub fn namespace(run_id: &str) -> String {
    format!("uav-rt/{run_id}")
}

/// Checks one endpoint of `--<flag>` (`listen` or `connect`).
pub fn parse_endpoint(flag: &'static str, text: &str) -> Result<EndPoint, LinkError> {
    EndPoint::from_str(text).map_err(|e| LinkError::Endpoint {
        flag,
        value: text.to_string(),
        detail: e.to_string(),
    })
}

fn json_list(endpoints: &[EndPoint]) -> String {
    let texts: Vec<String> = endpoints.iter().map(|e| e.to_string()).collect();
    serde_json::Value::from(texts).to_string()
}

/// The session's configuration (see the module doc for every key).
pub fn zenoh_config(
    run_id: &str,
    listen: &[EndPoint],
    connect: &[EndPoint],
) -> Result<zenoh::Config, LinkError> {
    let retry = format!(
        "{{period_init_ms: {CONNECT_RETRY_INIT_MS}, period_max_ms: {CONNECT_RETRY_MAX_MS}, \
         period_increase_factor: 2}}"
    );
    let settings: [(&str, String); 15] = [
        ("mode", "\"peer\"".into()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/multicast/listen", "false".into()),
        ("scouting/multicast/autoconnect", "[]".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("scouting/gossip/autoconnect", "[]".into()),
        ("listen/endpoints", json_list(listen)),
        ("listen/timeout_ms", "0".into()),
        ("listen/exit_on_failure", "true".into()),
        ("connect/endpoints", json_list(connect)),
        ("connect/timeout_ms", "-1".into()),
        ("connect/exit_on_failure", "false".into()),
        ("connect/retry", retry),
        (
            "namespace",
            serde_json::Value::from(namespace(run_id)).to_string(),
        ),
        ("adminspace/enabled", "false".into()),
    ];
    let mut cfg = zenoh::Config::default();
    for (key, value) in &settings {
        cfg.insert_json5(key, value)
            .map_err(|e| LinkError::ZenohConfig(format!("{key} = {value}: {e}")))?;
    }
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(cfg: &zenoh::Config, key: &str) -> serde_json::Value {
        serde_json::from_str(&cfg.get_json(key).unwrap()).unwrap()
    }

    #[test]
    fn the_session_scouts_nothing_and_reaches_only_its_endpoints() {
        let listen = [parse_endpoint("listen", "tcp/127.0.0.1:7001").unwrap()];
        let connect = [
            parse_endpoint("connect", "tcp/127.0.0.1:7002").unwrap(),
            parse_endpoint("connect", "tcp/127.0.0.1:7003").unwrap(),
        ];
        let cfg = zenoh_config("r1", &listen, &connect).unwrap();
        assert_eq!(get(&cfg, "mode"), "peer");
        assert_eq!(get(&cfg, "scouting/multicast/enabled"), false);
        assert_eq!(get(&cfg, "scouting/multicast/listen"), false);
        assert_eq!(
            get(&cfg, "scouting/multicast/autoconnect"),
            serde_json::json!([])
        );
        assert_eq!(get(&cfg, "scouting/gossip/enabled"), false);
        assert_eq!(
            get(&cfg, "scouting/gossip/autoconnect"),
            serde_json::json!([])
        );
        assert_eq!(
            get(&cfg, "listen/endpoints"),
            serde_json::json!(["tcp/127.0.0.1:7001"])
        );
        assert_eq!(
            get(&cfg, "connect/endpoints"),
            serde_json::json!(["tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"])
        );
        assert_eq!(get(&cfg, "connect/timeout_ms"), -1);
        assert_eq!(get(&cfg, "connect/exit_on_failure"), false);
        assert_eq!(get(&cfg, "namespace"), "uav-rt/r1");
    }

    #[test]
    fn a_side_without_listen_endpoints_listens_nowhere() {
        let connect = [parse_endpoint("connect", "tcp/127.0.0.1:7002").unwrap()];
        let cfg = zenoh_config("r1", &[], &connect).unwrap();
        assert_eq!(get(&cfg, "listen/endpoints"), serde_json::json!([]));
    }

    #[test]
    fn a_bad_endpoint_is_named_with_its_flag() {
        let e = parse_endpoint("connect", "127.0.0.1:7447").unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("--connect `127.0.0.1:7447`: "), "{msg}");
    }
}
