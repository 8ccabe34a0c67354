//! Frames → sun vectors (thesis §2.2–2.3): detection and matching ([`crate::detect`]), then a
//! super-resolution estimator refines the four logical peak positions and the inverse model
//! turns them into a sun vector. Three estimators share one interface ([`Estimator`]):
//! [`centroid`] (eq 2.15–2.16), [`nlsq`] (eq 2.17–2.27, batched on the GPU with a CPU twin) and
//! [`linear_phase`] (eq 2.28–2.34), and beyond the thesis [`profile`], the fit of the optics'
//! own line-spread function (batched on the GPU with a CPU twin). Every frame gets a [`Status`]; a frame that cannot be
//! trusted says why instead of returning a wrong answer. Decisions: `docs/estimate.md`.

pub mod batch;
pub mod centroid;
pub mod crlb;
pub mod efficiency;
pub mod lanes;
pub mod linear_phase;
pub mod nlsq;
pub mod profile;
pub mod report;
pub mod synth;
pub mod width_model;

use crate::detect::{count_check, find_peaks, match_peaks, DetectConfig, Detection, Failure, Layout, Match};
use crate::engine::Engine;
use crate::gpu::GpuError;
use crate::sensor::geometry::InverseModel;
use crate::sensor::{GeometryError, Sensor};
use rayon::prelude::*;
use width_model::WidthModel;

/// What became of one frame. The CSV word is [`Status::as_str`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Status {
    /// Four logical peaks refined and a sun vector inside the field of view.
    Ok,
    /// A pixel value is NaN or infinite.
    BadFrame,
    /// Nothing rises above the detection threshold (no sun in view).
    NoPeaks,
    /// One or two physical peaks, or three that are not an x/y overlap (a peak is off the
    /// array, in the gap, or too faint).
    TooFewPeaks,
    /// No assignment of physical to logical peaks fits the slit spacings.
    NoMatch,
    /// Two assignments fit the spacings and disagree.
    AmbiguousMatch,
    /// A pixel of a matched peak is at the ADC's full scale: positions and sun vector are
    /// reported (the NLSQ fit leaves saturated pixels out) but flagged.
    Saturated,
    /// The estimator failed: NLSQ hit its iteration cap, moved a peak further than its window
    /// allows, or lost a peak (amplitude <= 0); a centroid window had no signal; the
    /// linear-phase spectrum had no usable frequencies.
    Diverged,
    /// A refined logical peak lies in the gap between the chips.
    InGap,
    /// A refined logical peak lies past either end of the array.
    OffArray,
    /// The refined peaks imply a sun outside the field of view (or no refracted ray at all).
    OutOfFov,
}

impl Status {
    /// Every status, in CSV order.
    pub const ALL: [Status; 11] = [
        Status::Ok,
        Status::BadFrame,
        Status::NoPeaks,
        Status::TooFewPeaks,
        Status::NoMatch,
        Status::AmbiguousMatch,
        Status::Saturated,
        Status::Diverged,
        Status::InGap,
        Status::OffArray,
        Status::OutOfFov,
    ];

    /// The status word of CSV outputs.
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::BadFrame => "bad_frame",
            Status::NoPeaks => "no_peaks",
            Status::TooFewPeaks => "too_few_peaks",
            Status::NoMatch => "no_match",
            Status::AmbiguousMatch => "ambiguous_match",
            Status::Saturated => "saturated",
            Status::Diverged => "diverged",
            Status::InGap => "in_gap",
            Status::OffArray => "off_array",
            Status::OutOfFov => "out_of_fov",
        }
    }
}

impl From<Failure> for Status {
    fn from(f: Failure) -> Status {
        match f {
            Failure::BadFrame => Status::BadFrame,
            Failure::NoPeaks => Status::NoPeaks,
            Failure::TooFewPeaks => Status::TooFewPeaks,
            Failure::NoMatch => Status::NoMatch,
            Failure::AmbiguousMatch => Status::AmbiguousMatch,
        }
    }
}

/// Which super-resolution estimator refines the peaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Algorithm {
    /// First-order centroid in a window around each peak (eq 2.15–2.16).
    Centroid,
    /// Non-linear least squares of the four-Gaussian image model (eq 2.17–2.27).
    Nlsq,
    /// Linear phase of the DFT against model reference images (eq 2.28–2.34).
    LinearPhase,
    /// Weighted LM fit of the optics' line-spread function (strip ⊛ pixel aperture ⊛ blur) to
    /// every peak: [`profile`].
    Profile,
}

impl Algorithm {
    /// Every algorithm.
    pub const ALL: [Algorithm; 4] = [Algorithm::Centroid, Algorithm::Nlsq, Algorithm::LinearPhase, Algorithm::Profile];

    /// The command-line spelling.
    pub fn name(&self) -> &'static str {
        match self {
            Algorithm::Centroid => "centroid",
            Algorithm::Nlsq => "nlsq",
            Algorithm::LinearPhase => "linear-phase",
            Algorithm::Profile => "profile",
        }
    }

    /// Whether the estimator has a WGSL stage (the others always run on the CPU).
    pub fn has_gpu_kernel(&self) -> bool {
        matches!(self, Algorithm::Nlsq | Algorithm::Profile)
    }
}

pub use crate::sensor::NoiseModel;

/// The columns of a per-frame estimate table (the CSV of `suncal estimate`, the dict of the
/// Python bindings), in order.
pub const COLUMNS: [&str; 13] = [
    "id",
    "status",
    "peaks",
    "m_x1",
    "m_x2",
    "m_y1",
    "m_y2",
    "s0x",
    "s0y",
    "s0z",
    "err_rad",
    "iterations",
    "residual_rms",
];

/// Everything the per-frame pipeline is configured by.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateOptions {
    pub algorithm: Algorithm,
    /// Peak widths: a constant (default 1.15 px) or the eq 3.4 quartics of a width-model file.
    pub width: WidthModel,
    pub detect: DetectConfig,
    pub nlsq: nlsq::NlsqConfig,
    pub centroid: centroid::CentroidConfig,
    pub linear_phase: linear_phase::LinearPhaseConfig,
    pub profile: profile::ProfileConfig,
    /// Noise model (NLSQ weights); by default the sensor's detector section.
    pub noise: NoiseModel,
    /// Pixels at or above this value are saturated \[ADU\]; by default the ADC's full scale.
    pub saturation_adu: f64,
    /// An x and a y peak closer than `max(detect.blend_px, blend_sigmas × sigma)` are blended
    /// (sigma: the wider of the two peaks' widths); 0 leaves only `blend_px`.
    pub blend_sigmas: f64,
    /// A peak within `3 sigma + 1 px` of the chip boundary is left to its pair partner when the
    /// family's gap offset `|delta|` exceeds this \[px\], and one that close to an array end
    /// always when finite: the centroid cannot see the light that falls into the gap or off the
    /// array (NLSQ and linear-phase model it: infinite).
    pub gap_tolerance_px: f64,
}

impl EstimateOptions {
    /// Defaults for `sensor` with `algorithm`. The blend distance depends on the estimator:
    /// centroid and linear-phase windows reach ±3–5 px (±4.35 sigma), so a peak of the other
    /// family closer than that leaks in; NLSQ models its neighbour and only fails once the
    /// strips overlap (3 px). The profile model adds the strips' light, but the mask passes
    /// the light where an x and a y strip cross once (the union): it leaves a pair out as soon
    /// as the two strips can meet inside one pixel ([`profile::Aperture::blend_px`]).
    pub fn new(sensor: &Sensor, algorithm: Algorithm) -> EstimateOptions {
        let (blend_px, blend_sigmas, gap_tolerance_px) = match algorithm {
            Algorithm::Nlsq => (3.0, 0.0, f64::INFINITY),
            Algorithm::Profile => (profile::Aperture::of(sensor).blend_px(), 0.0, f64::INFINITY),
            Algorithm::LinearPhase => (5.0, 4.35, f64::INFINITY),
            Algorithm::Centroid => (5.0, 4.35, 0.25),
        };
        EstimateOptions {
            algorithm,
            width: WidthModel::default(),
            detect: DetectConfig { blend_px, ..DetectConfig::default() },
            nlsq: nlsq::NlsqConfig::default(),
            centroid: centroid::CentroidConfig::default(),
            linear_phase: linear_phase::LinearPhaseConfig::default(),
            profile: profile::ProfileConfig::default(),
            noise: NoiseModel::from_sensor(sensor),
            saturation_adu: ((1u64 << sensor.detector.adc_bits) - 1) as f64,
            blend_sigmas,
            gap_tolerance_px,
        }
    }
}

/// A frame after detection and matching: what the estimators read of its detection (the
/// background and the count; the peaks themselves live on in `matched`), not the whole
/// [`Detection`], whose 16 peak slots every move of a `Prepared` would copy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prepared {
    /// The frame's background (median and MAD noise) \[ADU\].
    pub background: crate::detect::Background,
    /// Physical peaks detection found.
    pub peaks: usize,
    pub matched: Match,
    /// A pixel within 2 px of a matched peak is at or above the saturation level.
    pub saturated: bool,
    /// Logical peaks a window estimator must not use: blended, or cut by a chip gap or an
    /// array end (`gap_tolerance_px`); their positions follow from their pair partners.
    pub excluded: [bool; 4],
    /// Why a peak was cut (`in_gap` or `off_array`), if it was.
    pub cut: [Option<Status>; 4],
}

impl Prepared {
    /// The status of a family left without a usable member.
    pub fn unusable(&self) -> Status {
        self.cut.iter().flatten().next().copied().unwrap_or(Status::Diverged)
    }
}

/// What an estimator sees of one frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameContext<'a> {
    /// The frame's pixels \[ADU\].
    pub frame: &'a [f32],
    /// Detection, matching and the saturation flag.
    pub prep: &'a Prepared,
}

impl FrameContext<'_> {
    /// The frame's background level \[ADU\].
    pub fn background(&self) -> f64 {
        self.prep.background.level
    }
}

/// An estimator's refined logical peaks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refined {
    /// Chip-1 coordinates `[u_x1, u_x2, u_y1, u_y2]` (see [`crate::detect`]).
    pub u: [f64; 4],
    /// Iterations (NLSQ: LM trials; linear-phase: rounds; centroid: 0).
    pub iterations: u32,
    /// NLSQ: rms of data − model over the fitted pixels \[ADU\]; linear-phase: rms of the phase
    /// line fit \[rad\]; centroid: none.
    pub residual_rms: Option<f64>,
}

/// Per-thread scratch space, so that no estimator allocates per frame.
#[derive(Default)]
pub struct Workspace {
    /// Median scratch of detection.
    pub scratch: Vec<f32>,
    /// FFT buffers of the linear-phase estimator.
    pub fft: linear_phase::FftScratch,
}

/// One super-resolution estimator: coarse matched peaks in, refined positions out.
pub trait Estimator: Sync {
    /// Refine the four logical peaks of one prepared frame.
    fn refine(&self, ctx: &FrameContext<'_>, ws: &mut Workspace) -> Result<Refined, Status>;
}

/// One frame's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameEstimate {
    pub status: Status,
    /// Physical peaks detected.
    pub peaks: usize,
    /// Refined pixel coordinates `[m_x1, m_x2, m_y1, m_y2]` when the estimator produced them.
    pub m: Option<[f64; 4]>,
    /// Unit sun vector in the mounting frame.
    pub s0: Option<[f64; 3]>,
    pub iterations: u32,
    pub residual_rms: Option<f64>,
}

impl FrameEstimate {
    /// A frame that failed before refinement.
    pub fn failed(status: Status, peaks: usize) -> FrameEstimate {
        FrameEstimate { status, peaks, m: None, s0: None, iterations: 0, residual_rms: None }
    }
}

/// A frame's detection as the estimators take it: its physical peaks, or why detection or the
/// count check failed and how many maxima it saw.
pub type Detected = Result<Detection, (Failure, usize)>;

/// Detection and the count check of one frame: what depends on the frame and the threshold rule
/// alone, not on the sensor's geometry.
fn detected(frame: &[f32], cfg: &DetectConfig, scratch: &mut Vec<f32>) -> Detected {
    let det = find_peaks(frame, cfg, scratch).map_err(|f| (f, 0))?;
    count_check(&det).map_err(|f| (f, det.count))?;
    Ok(det)
}

/// Every frame's [`Detected`], kept so that a calibration that estimates the same frames again
/// with a fitted sensor (its re-fit, its stages, `after`) matches them without detecting again:
/// detection reads the frame and the threshold rule (`k_sigma`, `rel_height`) only.
#[derive(Debug, Clone)]
pub struct Detections {
    rule: (f64, f64),
    frames: Vec<Detected>,
}

impl Detections {
    /// The detections of `frames` (`px` pixels a row) under `cfg`'s threshold rule, on the pool.
    pub fn of(frames: &[f32], px: usize, cfg: &DetectConfig) -> Detections {
        let frames = frames.par_chunks(px.max(1)).map_init(Vec::new, |scratch, f| detected(f, cfg, scratch)).collect();
        Detections { rule: (cfg.k_sigma, cfg.rel_height), frames }
    }

    /// The detections, if they are those `opts` would make of `n` frames.
    fn for_run(&self, opts: &EstimateOptions, n: usize) -> Option<&[Detected]> {
        let same = self.rule == (opts.detect.k_sigma, opts.detect.rel_height) && self.frames.len() == n;
        same.then_some(&self.frames[..])
    }
}

/// Detection, matching and the saturation check of one frame; a failure carries the number of
/// physical peaks found.
pub fn prepare(
    frame: &[f32],
    layout: &Layout,
    opts: &EstimateOptions,
    scratch: &mut Vec<f32>,
) -> Result<Prepared, (Failure, usize)> {
    prepare_detected(frame, &detected(frame, &opts.detect, scratch), layout, opts)
}

/// [`prepare`], from the frame's detection when there is one.
pub(crate) fn prepare_with(
    frame: &[f32],
    det: Option<&Detected>,
    layout: &Layout,
    opts: &EstimateOptions,
    scratch: &mut Vec<f32>,
) -> Result<Prepared, (Failure, usize)> {
    match det {
        Some(d) => prepare_detected(frame, d, layout, opts),
        None => prepare(frame, layout, opts, scratch),
    }
}

/// [`prepare`] after detection: matching, blends, saturation and cut peaks.
fn prepare_detected(
    frame: &[f32],
    det: &Detected,
    layout: &Layout,
    opts: &EstimateOptions,
) -> Result<Prepared, (Failure, usize)> {
    prepare_detected_on(crate::cpu::simd::Isa::current(), frame, det, layout, opts)
}

crate::cpu::simd::dispatch! {
    /// [`prepare_detected`] compiled for `isa`: on AVX2 its roundings are instructions, not
    /// libm calls; nothing is fused, so the preparations are the same on both.
    fn prepare_detected_on(
        frame: &[f32],
        det: &Detected,
        layout: &Layout,
        opts: &EstimateOptions,
    ) -> Result<Prepared, (Failure, usize)> {
        prepare_detected_frame(frame, det, layout, opts)
    }
}

/// [`prepare_detected`]'s body, inlined into each instruction set's [`prepare_detected_on`].
#[inline(always)]
fn prepare_detected_frame(
    frame: &[f32],
    det: &Detected,
    layout: &Layout,
    opts: &EstimateOptions,
) -> Result<Prepared, (Failure, usize)> {
    let det = det.as_ref().map_err(|&e| e)?;
    let mut matched = match_peaks(layout, det, &opts.detect).map_err(|f| (f, det.count))?;
    if matched.blended.is_none() && opts.blend_sigmas > 0.0 {
        let sigma = |k: usize| opts.width.family(Layout::family(k)).sigma(matched.u[2 * Layout::family(k)]);
        let near = |i: usize, j: usize| {
            (matched.u[i] - matched.u[j]).abs() < opts.detect.blend_px.max(opts.blend_sigmas * sigma(i).max(sigma(j)))
        };
        matched.blended = (0..2).flat_map(|i| (2..4).map(move |j| (i, j))).find(|&(i, j)| near(i, j));
    }
    let m = matched.m(layout);
    let saturated = m.iter().any(|&m| {
        let c = m.round() as isize;
        (c - 2..=c + 2).any(|k| k >= 0 && (k as usize) < frame.len() && frame[k as usize] as f64 >= opts.saturation_adu)
    });
    let cut: [Option<Status>; 4] = std::array::from_fn(|k| {
        let f = Layout::family(k);
        let reach = 3.0 * opts.width.family(f).sigma(matched.u[2 * f]) + 1.0;
        let end = layout.pixels as f64 - 0.5;
        if !opts.gap_tolerance_px.is_finite() {
            None
        } else if layout.delta[f].abs() > opts.gap_tolerance_px && (m[k] - layout.edge()).abs() < reach {
            Some(Status::InGap)
        } else if m[k] - reach < -0.5 || m[k] + reach > end {
            Some(Status::OffArray)
        } else {
            None
        }
    });
    let excluded = std::array::from_fn(|k| matched.is_blended(k) || cut[k].is_some());
    Ok(Prepared { background: det.background, peaks: det.count, matched, saturated, excluded, cut })
}

/// Refined chip-1 coordinates → pixel coordinates → sun vector, with the frame's status.
/// `inverse` is the sensor's [`Sensor::inverse_model`], made once for many frames (its
/// trigonometry was a per-frame cost).
pub fn finalize(inverse: &InverseModel, layout: &Layout, prep: &Prepared, r: Refined) -> FrameEstimate {
    let peaks = prep.peaks;
    let mut est = FrameEstimate {
        status: Status::Ok,
        peaks,
        m: None,
        s0: None,
        iterations: r.iterations,
        residual_rms: r.residual_rms,
    };
    let mut m = [0.0; 4];
    for k in 0..4 {
        match layout.m_of_u(Layout::family(k), r.u[k]) {
            Some(v) => m[k] = v,
            None => {
                est.status = Status::InGap;
                return est;
            }
        }
    }
    est.m = Some(m);
    match inverse.apply(m) {
        // `ok` never carries a NaN: a non-finite answer is a failed fit.
        Ok(s) if s.iter().any(|c| !c.is_finite()) => {
            est.status = Status::Diverged;
            return est;
        }
        Ok(s) => est.s0 = Some(s),
        Err(e) => {
            est.status = match e {
                GeometryError::OffArray { .. } => Status::OffArray,
                GeometryError::InGap { .. } => Status::InGap,
                GeometryError::OutOfFov { .. } | GeometryError::NoRefraction | GeometryError::BehindSensor => {
                    Status::OutOfFov
                }
                GeometryError::NotFinite | GeometryError::ZeroVector => Status::Diverged,
            };
            return est;
        }
    }
    if prep.saturated {
        est.status = Status::Saturated;
    }
    est
}

/// The configured estimator of `opts.algorithm`.
pub fn estimator(sensor: &Sensor, opts: &EstimateOptions) -> Box<dyn Estimator> {
    let layout = Layout::new(sensor);
    match opts.algorithm {
        Algorithm::Centroid => Box::new(centroid::Centroid::new(layout, opts.width, opts.centroid)),
        Algorithm::Nlsq => Box::new(nlsq::Nlsq::new(layout, opts)),
        Algorithm::LinearPhase => Box::new(linear_phase::LinearPhase::new(layout, opts.width, opts.linear_phase)),
        Algorithm::Profile => Box::new(profile::Profile::new(sensor, opts)),
    }
}

/// Estimate one frame on the CPU.
pub fn estimate_frame(
    sensor: &Sensor,
    layout: &Layout,
    est: &dyn Estimator,
    opts: &EstimateOptions,
    frame: &[f32],
    ws: &mut Workspace,
) -> FrameEstimate {
    estimate_frame_with(&sensor.inverse_model(), layout, est, opts, frame, None, ws)
}

/// [`estimate_frame`] from the frame's detection when there is one.
fn estimate_frame_with(
    inverse: &InverseModel,
    layout: &Layout,
    est: &dyn Estimator,
    opts: &EstimateOptions,
    frame: &[f32],
    det: Option<&Detected>,
    ws: &mut Workspace,
) -> FrameEstimate {
    let prep = match prepare_with(frame, det, layout, opts, &mut ws.scratch) {
        Ok(p) => p,
        Err((f, n)) => return FrameEstimate::failed(f.into(), n),
    };
    match est.refine(&FrameContext { frame, prep: &prep }, ws) {
        Ok(r) => finalize(inverse, layout, &prep, r),
        Err(s) => FrameEstimate::failed(s, prep.peaks),
    }
}

/// Estimate every frame of `frames` (row-major `[frame][pixel]`, `sensor.pixels` per row).
/// NLSQ and profile run on `engine` (the WGSL kernel in blocks, or the CPU twin); centroid and
/// linear-phase always run on the CPU. Frames are processed in parallel over rayon.
pub fn estimate_frames(
    sensor: &Sensor,
    frames: &[f32],
    opts: &EstimateOptions,
    engine: &Engine,
) -> Result<Vec<FrameEstimate>, GpuError> {
    estimate_frames_detected(sensor, frames, None, opts, engine)
}

/// [`estimate_frames`] from the frames' [`Detections`] where they are those `opts` would make
/// (the same results, without detecting again); detected afresh otherwise.
pub fn estimate_frames_detected(
    sensor: &Sensor,
    frames: &[f32],
    detections: Option<&Detections>,
    opts: &EstimateOptions,
    engine: &Engine,
) -> Result<Vec<FrameEstimate>, GpuError> {
    let px = sensor.pixels as usize;
    assert_eq!(frames.len() % px.max(1), 0, "frames must hold whole rows of sensor.pixels");
    let dets = detections.and_then(|d| d.for_run(opts, frames.len() / px.max(1)));
    if opts.algorithm == Algorithm::Nlsq && engine.gpu().is_some() {
        return nlsq::estimate_batched(engine, sensor, frames, dets, opts);
    }
    if opts.algorithm == Algorithm::Profile && engine.gpu().is_some() {
        return profile::estimate_batched(engine, sensor, frames, dets, opts);
    }
    if opts.algorithm == Algorithm::Nlsq && opts.nlsq.cpu.is_lanes() {
        return Ok(nlsq::estimate_lanes(sensor, frames, dets, opts));
    }
    if opts.algorithm == Algorithm::Profile && opts.profile.cpu.is_lanes() {
        return Ok(profile::estimate_lanes(sensor, frames, dets, opts));
    }
    let layout = Layout::new(sensor);
    let inverse = sensor.inverse_model();
    let est = estimator(sensor, opts);
    let frame = |ws: &mut Workspace, (i, f): (usize, &[f32])| {
        estimate_frame_with(&inverse, &layout, est.as_ref(), opts, f, dets.map(|d| &d[i]), ws)
    };
    Ok(frames.par_chunks(px).enumerate().map_init(Workspace::default, frame).collect())
}

/// Estimate every frame of a loaded dataset with `algorithm` and `width` (integer frames get
/// the quantisation term of the noise model).
pub fn estimate_dataset(
    ds: &crate::dataset::Dataset,
    algorithm: Algorithm,
    width: WidthModel,
    engine: &Engine,
) -> Result<Vec<FrameEstimate>, GpuError> {
    estimate_frames(&ds.sensor, &ds.frames, &dataset_options(ds, algorithm, width), engine)
}

/// The options [`estimate_dataset`] uses: the sensor's defaults for `algorithm`, the width
/// model, and the quantisation term of the noise model for integer frames. Change a field
/// (e.g. `nlsq.weighted = false` for the unweighted eq 2.27) and call [`estimate_frames`].
pub fn dataset_options(ds: &crate::dataset::Dataset, algorithm: Algorithm, width: WidthModel) -> EstimateOptions {
    let mut opts = EstimateOptions::new(&ds.sensor, algorithm);
    opts.width = width;
    opts.noise.quantised = ds.dtype == crate::dataset::npy::Dtype::U16;
    opts
}
