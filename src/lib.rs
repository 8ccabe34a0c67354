//! suncal: simulate, render and calibrate two-axis slit-mask digital sun sensors
//! (Sinclair Interplanetary SS-256 / SS-411 class), after C. Li's 2008 MASc thesis.
//!
//! Layers, top to bottom; a module imports only from layers below its own (ARCHITECTURE.md,
//! checked by `tests/layers.rs`):
//! 1. [`cli`]: the command line, the only place that prints or draws progress.
//! 2. Workflows: [`calibrate`], [`precision`], [`widthfit`], [`ekf`], [`bench`](mod@bench).
//! 3. Batch domain: [`estimate`] (with [`detect`], [`peakfit`]) and [`render`].
//! 4. [`engine`]: `--backend` resolved once, each stage run on the GPU or its CPU twin.
//! 5. [`gpu`] (device and one kernel helper) and [`cpu`] (the twins).
//! 6. [`stages`]: one contract per shader (Pod blocks, status codes, workgroup sizes).
//! 7. [`dataset`] (directories, manifest, npy, truth) and the sensor: [`sensor`], [`mounting`],
//!    [`fieldpoints`].
//! 8. Base: [`io`], [`lanes`], [`plot`], [`philox`], [`progress`].
//!
//! Studies ([`sweep`]) sit between the command line and the workflows: a sweep point renders,
//! estimates and calibrates.
#![warn(clippy::print_stdout, clippy::print_stderr)]

pub mod io;
pub mod lanes;
pub mod philox;
pub mod plot;
pub mod progress;

pub mod fieldpoints;
pub mod mounting;
pub mod sensor;

pub mod dataset;

pub mod stages;

pub mod cpu;
pub mod gpu;

pub mod engine;

pub mod detect;
pub mod estimate;
pub mod peakfit;
pub mod render;

pub mod bench;
pub mod calibrate;
pub mod ekf;
pub mod precision;
pub mod widthfit;

pub mod sweep;

pub mod cli;

pub use sensor::Sensor;
