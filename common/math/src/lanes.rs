//! The lanes of [`crate::noise::Noise`] each quantity draws from, in one
//! place so that no two quantities share draws. A Gaussian triple takes
//! three Gaussian lanes; Gaussian lane `L` uses uniform lanes `2L, 2L + 1`.

/// Turbulence increments (Gaussian triple).
pub const GUST: u64 = 0;
/// The turbulence at the start of the flight (Gaussian triple).
pub const GUST_START: u64 = 3;
/// Gyro white noise (Gaussian triple).
pub const GYRO: u64 = 6;
/// Attitude measurement noise (Gaussian triple).
pub const ATTITUDE: u64 = 9;
/// Camera position noise (Gaussian triple).
pub const CAMERA: u64 = 12;
/// Camera dropouts (a uniform lane above every Gaussian one).
pub const DROPOUT: u64 = 64;
