//! suncal: simulate, render and calibrate two-axis slit-mask digital sun sensors
//! (Sinclair Interplanetary SS-256 / SS-411 class), after C. Li's 2008 MASc thesis.
//!
//! Module map (see ARCHITECTURE.md): [`sensor`] holds the geometry (forward and inverse models),
//! [`mounting`] the lab platform and boresight mountings, [`fieldpoints`] the calibration point
//! sets, [`gpu`] the wgpu device and pipelines, [`cpu`] the CPU twin of every shader, [`io`]
//! files in and out, [`cli`] the command line.

pub mod bench;
pub mod calibrate;
pub mod cli;
pub mod cpu;
pub mod detect;
pub mod estimate;
pub mod fieldpoints;
pub mod gpu;
pub mod io;
pub mod mounting;
pub mod peakfit;
pub mod philox;
pub mod precision;
pub mod render;
pub mod sensor;

pub use sensor::Sensor;
pub mod ekf;
pub mod plot;
pub mod widthfit;
