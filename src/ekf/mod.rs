//! Rate sensing with an extended Kalman filter (thesis chapter 5): a rigid-body simulator, the
//! EKF with sun-vector and relative observations, the generic and SS-411 sensor models, the
//! four-case Monte Carlo study with NEES/NIS consistency, and the `suncal ekf` command.
//!
//! - [`dynamics`]: Euler's equations, `ds/dt = -w × s`, RK4, the exact axisymmetric solution.
//! - [`observe`]: h(x) and H for the sun-vector and relative observations, noise covariances.
//! - [`filter`]: propagation (eq 5.8/5.9), Joseph update, unit-sphere handling, NEES.
//! - [`sensors`]: generic and SS-411 observation models, field-of-view bias maps.
//! - [`study`]: truth simulation, Monte Carlo, the four cases, consistency statistics, sweeps.
//! - [`frames`]: the filter fed by sun vectors estimated from frames rendered along the
//!   trajectory, beside the geometry-fed filter on the same truths.
//! - [`crate::cli::ekf`]: `suncal ekf` (arguments, CSV/JSON/PNG outputs).
//!
//! The choices the thesis leaves open, and how the results compare with it, are in `docs/ekf.md`.

pub mod dynamics;
pub mod filter;
pub mod frames;
pub mod observe;
pub mod sensors;
pub mod study;

use thiserror::Error;

/// Why a filter run failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum EkfError {
    /// A covariance the update must factor lost positive definiteness.
    #[error("{0} is not positive definite")]
    NotPositiveDefinite(&'static str),
    /// The state became NaN or infinite.
    #[error("the filter diverged (non-finite state)")]
    Diverged,
    /// The sun never gave a measurement, so the filter cannot start.
    #[error("the sun never gives a measurement (outside the sensor's field of view throughout)")]
    NoMeasurement,
}

/// Why a sensor model or its bias map could not be built, read or written.
#[derive(Debug, Error)]
pub enum SensorModelError {
    /// Bad input: an option's value, or a bias map's columns, rows or samples (the message names
    /// the option, file and row).
    #[error("{0}")]
    Invalid(String),
    /// A bias-map CSV could not be read.
    #[error("bias map {0}")]
    BiasMapRead(crate::io::IoError),
    /// A column of a bias-map CSV could not be used, or the map could not be written.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    /// A sensor file could not be loaded.
    #[error(transparent)]
    Config(#[from] crate::sensor::config::ConfigError),
}
