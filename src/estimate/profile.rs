//! Profile-matched estimation: each logical peak fitted with the line-spread function of the
//! optics instead of the thesis' Gaussian (eq 2.18). The renderer's peak is the slit's strip
//! (a box), seen through the pixel's active rectangle tilted across it and blurred by the sun
//! disc, dispersion and diffraction; its line-spread function along the array is the box of
//! width `W = w / (gamma |sin alpha|)` convolved with the active length `a`, with the box
//! `c = h_active |cot alpha| / gamma` that the active height sweeps across the tilted strip,
//! and with a Gaussian edge softness `s` for the blur terms (`alpha`: the slit-array angle,
//! `psi` for the y slits and `pi/2 - psi` for the x slits). `a` and `c` are fixed by the sensor
//! file; per family the fit frees the position, both heights of the pair, `W` and `s` (both
//! may be held, [`ProfileConfig`]). The model, its closed-form Jacobian and the iteration are
//! [`crate::cpu::profile`] (CPU twin) and `shaders/profile.wgsl`; decisions: docs/estimate.md.

use super::batch::{self, FitStage};
use super::nlsq::CpuFit;
use super::{EstimateOptions, Estimator, FrameContext, FrameEstimate, Refined, Status, Workspace};
use crate::cpu::profile_lanes::{fit_block_on, LaneScratch};
use crate::detect::Layout;
use crate::engine::Engine;
use crate::gpu::GpuError;
use crate::sensor::Sensor;
use crate::stages::profile::{
    ProfileFrame, ProfileOut, ProfileParams, FLAG_FREE_SOFTNESS, FLAG_FREE_WIDTH, FLAG_WEIGHTED, PROFILE_CONVERGED,
};

/// Solver and model settings of the profile fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileConfig {
    /// Most LM trials. 30 keeps an invocation of the shader inside Mesa's software loop budget
    /// ([`crate::stages::profile::loop_edges`]); fits converge in 4–10.
    pub max_iter: u32,
    /// Converged when every pixel-unit step (positions, widths, softness) is below this \[px\] ...
    pub tol_px: f64,
    /// ... and every height step below this fraction of the height.
    pub tol_rel: f64,
    /// A position that moves further than this from its start has diverged \[px\].
    pub max_shift_px: f64,
    /// Initial Marquardt damping.
    pub lambda0: f64,
    /// Weight residuals by the noise model's inverse variance (as NLSQ).
    pub weighted: bool,
    /// Fit the strip widths `W_x, W_y`; otherwise they stay at the sensor file's (the
    /// default: on rendered frames freeing them changes the noise-free bias by 1e-4 mrad and
    /// the noisy mean error by +2%, and on peaks that are not flat-topped `W` and the softness
    /// trade along a flat valley the fit crawls through; docs/estimate.md).
    pub free_width: bool,
    /// Fit the edge softness; otherwise it stays at [`ProfileConfig::softness_px`].
    pub free_softness: bool,
    /// Starting (or held) edge softness \[px\]: the sun disc's rms at the boresight is ~0.14 px.
    pub softness_px: f64,
    /// Each window reaches this far beyond a strip's edge \[px\].
    pub margin_px: f64,
    /// Which CPU path fits the frames (the GPU runs the kernel whatever this says).
    pub cpu: CpuFit,
}

impl Default for ProfileConfig {
    fn default() -> Self {
        ProfileConfig {
            max_iter: 30,
            tol_px: 1e-5,
            tol_rel: 1e-5,
            max_shift_px: 3.0,
            lambda0: 1e-3,
            weighted: true,
            free_width: false,
            free_softness: true,
            softness_px: 0.2,
            margin_px: 2.0,
            cpu: CpuFit::Lanes,
        }
    }
}

/// The optics' fixed part of the line-spread function of `sensor`, per family \[px\]:
/// `(W, c)` of the x and y slits and the active length `a`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aperture {
    /// Strip widths along the array `[W_x, W_y]` from the slit width.
    pub width: [f64; 2],
    /// Swept active heights `[c_x, c_y]`.
    pub swept: [f64; 2],
    /// Active length `a`.
    pub length: f64,
}

impl Aperture {
    /// From the sensor file: the x slits cross the array at `pi/2 - psi`, the y slits at `psi`
    /// (the `cos psi` / `sin psi` of [`Sensor::crossing`]).
    pub fn of(sensor: &Sensor) -> Aperture {
        let (s, c) = sensor.psi.sin_cos();
        let (s, c) = (s.abs().max(1e-6), c.abs().max(1e-6));
        let g = sensor.pixel_pitch;
        let (w, h) = (sensor.slits.width, sensor.pixel.active_height);
        Aperture {
            width: [w / (g * c), w / (g * s)],
            swept: [h * s / (g * c), h * c / (g * s)],
            length: sensor.pixel.active_length / g,
        }
    }
}

impl Aperture {
    /// The closest an x and a y peak may come before their strips can cross on the array's
    /// active rows: the strips meet at a height `y` across the array where
    /// `|t_x - t_y + y (tan psi + cot psi)| < (W_x + W_y) / 2`, so within `|y| <= h / 2` once
    /// the separation is below half of both footprints and both swept heights; plus three rms
    /// of a 0.25 px softness either side \[px\]. Closer, the light of the crossing is not the
    /// sum of the two profiles (the mask passes it once) and the pair is left out, as NLSQ
    /// does for merged peaks.
    pub fn blend_px(&self) -> f64 {
        0.5 * (self.width[0] + self.width[1] + self.swept[0] + self.swept[1]) + 2.0 * 3.0 * 0.25
    }
}

/// The profile estimator: layout, aperture and the kernel's uniform block.
#[derive(Debug, Clone)]
pub struct Profile {
    pub layout: Layout,
    pub aperture: Aperture,
    pub config: ProfileConfig,
    pub params: ProfileParams,
}

impl Profile {
    /// The estimator for `sensor` with the options' noise model, saturation and settings.
    pub fn new(sensor: &Sensor, opts: &EstimateOptions) -> Profile {
        let layout = Layout::new(sensor);
        let aperture = Aperture::of(sensor);
        let cfg = opts.profile;
        let f = |v: f64| v as f32;
        let noise = &opts.noise;
        let flags =
            [(cfg.weighted, FLAG_WEIGHTED), (cfg.free_width, FLAG_FREE_WIDTH), (cfg.free_softness, FLAG_FREE_SOFTNESS)]
                .iter()
                .filter(|(on, _)| *on)
                .fold(0, |a, (_, b)| a | b);
        let params = ProfileParams {
            aperture: [f(aperture.length), f(aperture.swept[0]), f(aperture.swept[1]), 0.0],
            geom: [f(layout.spacing[0]), f(layout.spacing[1]), f(layout.delta[0]), f(layout.delta[1])],
            noise: [f(1.0 / noise.e_per_adu), f(noise.floor_variance()), f(noise.bias_adu), f(opts.saturation_adu)],
            solver: [f(cfg.tol_px), f(cfg.tol_rel), f(cfg.max_shift_px), f(cfg.lambda0)],
            counts: [layout.pixels as u32, layout.chip as u32, cfg.max_iter, flags],
            edge: [f(sensor.detector.edge_response), f(sensor.detector.edge_shift / sensor.pixel_pitch), 0.0, 0.0],
        };
        Profile { layout, aperture, config: cfg, params }
    }

    /// Half a window [px]: the strip's half footprint plus the margin.
    fn half_window(&self, f: usize) -> usize {
        let a = &self.aperture;
        (0.5 * (a.width[f] + a.length + a.swept[f]) + 4.0 * self.config.softness_px + self.config.margin_px).ceil()
            as usize
    }

    /// Starting point and windows of one prepared frame, built as NLSQ's
    /// ([`super::nlsq::Nlsq::setup`]): integer references at the rounded coarse `u_x1`, `u_y1`,
    /// heights from the pixel nearest each coarse peak, a window around every logical peak
    /// merged into disjoint ranges, a blended pair member left out and tied to its partner.
    pub fn setup(&self, ctx: &FrameContext<'_>) -> ProfileFrame {
        let (frame, mt) = (ctx.frame, &ctx.prep.matched);
        let bg = ctx.background();
        let m = mt.m(&self.layout);
        let refs = [mt.u[0].round(), mt.u[2].round()];
        let mut amp = [0.0f32; 4];
        let mut ranges = [(0usize, 0usize); 4];
        for k in 0..4 {
            let c = m[k].round().clamp(0.0, (frame.len() - 1) as f64) as usize;
            let share = if mt.is_blended(k) { 0.5 } else { 1.0 };
            // Fluxes: the flat top times the strip width.
            let w = self.aperture.width[Layout::family(k)];
            amp[k] = ((frame[c] as f64 - bg) * share * w).max(1.0) as f32;
            let half = self.half_window(Layout::family(k));
            if !mt.is_blended(k) {
                ranges[k] = (c.saturating_sub(half), (c + half + 1).min(frame.len()));
            }
        }
        let (lo, hi) = super::nlsq::merge_ranges(ranges);
        let mut tie = [0, 1, 2, 3];
        if let Some((i, j)) = mt.blended {
            for k in [i, j] {
                tie[k] = (k ^ 1) as u32;
                amp[k] = amp[k ^ 1];
            }
        }
        let s = self.config.softness_px as f32;
        // A family with a saturated pixel in its windows keeps the sensor file's width.
        let hold = |f: usize| -> f32 {
            let sat = self.params.noise[3];
            // The family's own windows (a blended peak has none), as built above.
            let hit = (0..4)
                .filter(|&k| Layout::family(k) == f)
                .any(|k| frame[ranges[k].0..ranges[k].1].iter().any(|&v| v >= sat));
            if hit {
                1.0
            } else {
                0.0
            }
        };
        ProfileFrame {
            amp,
            pos: [(mt.u[0] - refs[0]) as f32, (mt.u[2] - refs[1]) as f32, refs[0] as f32, refs[1] as f32],
            shape: [self.aperture.width[0] as f32, self.aperture.width[1] as f32, s, s],
            lo,
            hi,
            misc: [bg as f32, hold(0), hold(1), 0.0],
            tie,
        }
    }

    /// The fit's logical peaks in chip-1 coordinates, or `diverged` (not converged, or a
    /// height at or below zero).
    pub fn finish(&self, setup: &ProfileFrame, out: &ProfileOut) -> Result<Refined, Status> {
        if out.status() != PROFILE_CONVERGED || out.amp.iter().any(|&a| !(a > 0.0)) {
            return Err(Status::Diverged);
        }
        let ux = setup.pos[2] as f64 + out.pos[0] as f64;
        let uy = setup.pos[3] as f64 + out.pos[1] as f64;
        let s = self.layout.spacing;
        Ok(Refined {
            u: [ux, ux + s[0], uy, uy + s[1]],
            iterations: out.iterations(),
            residual_rms: Some(out.pos[2] as f64),
        })
    }
}

impl Estimator for Profile {
    fn refine(&self, ctx: &FrameContext<'_>, _ws: &mut Workspace) -> Result<Refined, Status> {
        let setup = self.setup(ctx);
        let out = crate::cpu::profile::fit_frame(&self.params, &setup, ctx.frame);
        self.finish(&setup, &out)
    }
}

/// Profile fits of every frame on the CPU through the lanes path ([`super::lanes`];
/// [`fit_block_on`] fits eight frames in lockstep).
pub fn estimate_lanes(
    sensor: &Sensor,
    frames: &[f32],
    dets: Option<&[super::Detected]>,
    opts: &EstimateOptions,
) -> Vec<FrameEstimate> {
    super::lanes::estimate_lanes(&Profile::new(sensor, opts), sensor, frames, dets, opts)
}

impl super::lanes::LaneFit for Profile {
    type Setup = ProfileFrame;
    type Out = ProfileOut;
    type Scratch = LaneScratch;
    fn layout(&self) -> &Layout {
        &self.layout
    }
    fn lane_setup(&self, ctx: &FrameContext<'_>) -> ProfileFrame {
        self.setup(ctx)
    }
    fn fit_lanes(&self, setups: &[ProfileFrame], rows: &[&[f32]], out: &mut [ProfileOut], scratch: &mut LaneScratch) {
        fit_block_on(self.config.cpu.isa(), &self.params, setups, rows, out, scratch)
    }
    fn lane_finish(&self, setup: &ProfileFrame, out: &ProfileOut) -> Result<Refined, Status> {
        self.finish(setup, out)
    }
}

/// The profile stage on an engine, for [`batch::estimate_batched`].
struct OnEngine<'a> {
    profile: &'a Profile,
    engine: &'a Engine,
}

impl FitStage for OnEngine<'_> {
    type Setup = ProfileFrame;
    type Out = ProfileOut;

    fn setup(&self, ctx: &FrameContext<'_>) -> ProfileFrame {
        self.profile.setup(ctx)
    }

    fn fit(&self, setups: &[ProfileFrame], frames: &[f32]) -> Result<Vec<ProfileOut>, GpuError> {
        self.engine.profile(&self.profile.params, setups, frames)
    }

    fn finish(&self, setup: &ProfileFrame, out: &ProfileOut) -> Result<Refined, Status> {
        self.profile.finish(setup, out)
    }
}

/// Profile fits of every frame, a block per engine call (the WGSL kernel on a GPU).
pub fn estimate_batched(
    engine: &Engine,
    sensor: &Sensor,
    frames: &[f32],
    dets: Option<&[super::Detected]>,
    opts: &EstimateOptions,
) -> Result<Vec<FrameEstimate>, GpuError> {
    let profile = Profile::new(sensor, opts);
    batch::estimate_batched(&OnEngine { profile: &profile, engine }, sensor, frames, dets, opts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_fit_fits_the_software_loop_budget() {
        // The default cap with windows over the whole 256-pixel array.
        let edges = crate::stages::profile::loop_edges(ProfileConfig::default().max_iter, 256);
        assert!(edges < crate::stages::render::SOFTWARE_LOOP_BUDGET, "{edges}");
    }

    #[test]
    fn aperture_of_the_default_sensor() {
        // 140 um slits at 45 deg to a 63.5 um pitch: 3.118 px; the 63.5 um active height sweeps 1 px.
        let a = Aperture::of(&Sensor::ss411());
        for f in 0..2 {
            assert!((a.width[f] - 140e-6 / (63.5e-6 * std::f64::consts::FRAC_1_SQRT_2)).abs() < 1e-9, "{a:?}");
            assert!((a.swept[f] - 1.0).abs() < 1e-9, "{a:?}");
        }
        assert!((a.length - 55.5 / 63.5).abs() < 1e-12);
    }
}
