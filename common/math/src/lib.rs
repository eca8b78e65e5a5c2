//! The paper in code: Bertrand, Hamel, Piet-Lahanier, "Stability Analysis of
//! an UAV Controller using Singular Perturbation Theory".
//!
//! Conventions, once for the whole crate: the inertial frame has e3 pointing
//! **down** (gravity is `+g e3`); `R` maps body to inertial coordinates, so
//! `R e3` is the thrust axis and the vehicle pushes along `-R e3` with
//! magnitude `T`. The plant works with the physical body rate `omega`
//! (rad/s); the attitude law works in the paper's scaled variables
//! `Omega = eps * omega` and applies `tau = Gamma / eps^2`.
//!
//! This crate is pure: no I/O, no clock, no environment. Time always comes in
//! as an argument.

pub mod actuators;
pub mod analysis;
pub mod attitude;
pub mod desired_attitude;
pub mod desired_rate;
pub mod eigen;
pub mod envelope;
pub mod ground;
pub mod jitter;
pub mod lanes;
pub mod linear;
pub mod lyapunov;
pub mod mission;
pub mod noise;
pub mod params;
pub mod plant;
pub mod position;
pub mod sampled;
pub mod sensors;
pub mod sim;
pub mod so3;
pub mod wind;
pub mod world;

pub use nalgebra::{Matrix3, Vector3};
