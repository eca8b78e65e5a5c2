//! `uav-link`: one run's iceoryx2 topics between two iceoryx2 domains, over zenoh.
//!
//! The link is iceoryx2's own ([`iceoryx2_link::Link`] over the tunnel backend
//! [`iceoryx2_link_tunnel::Tunnel`] and its zenoh carrier); this crate only decides *what* may
//! cross ([`allow`]), *how* zenoh may reach the other side ([`zenoh_config`]), *which settings*
//! the mirrored services get ([`mirror`]), *how long* it runs ([`run`]) and *what it moved*
//! ([`monitor`], [`stats`]). No other uav-rt package depends on zenoh.
//!
//! ```text
//!  domain a (run R)                                           domain b (run R)
//!  plant --imu--> [uav-link --listen tcp/..:P] ==zenoh== [uav-link --connect tcp/..:P] --imu--> attitude
//!  plant <--actuator-- ...                 namespace uav-rt/R                   ... <--actuator-- attitude
//! ```

pub mod allow;
pub mod clock;
pub mod error;
pub mod mirror;
pub mod monitor;
pub mod run;
pub mod run_events;
pub mod settings;
pub mod silence;
pub mod stats;
pub mod zenoh_config;

pub use error::LinkError;
