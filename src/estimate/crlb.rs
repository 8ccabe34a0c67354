//! Cramér–Rao lower bound for the peak positions (after Winick 1986, the pixelated Gaussian
//! spot, here the 1-D four-peak image model of eq 2.17–2.19).
//!
//! Pixel k's count is Poisson electrons of its expected signal plus Gaussian read noise; with
//! Snyder's approximation (read noise as a shifted Poisson of mean `read^2`) the log-likelihood's
//! Fisher information is, for parameters theta = `[a1, a2, a3, a4, u_x1, u_y1]` (eq 2.20, the
//! pair spacings fixed, the background known),
//!
//! `F_ij = sum_k (d mu_k / d theta_i)(d mu_k / d theta_j) / var_k`,
//! `var_k = max(mu_k - bias, 0) / g + (read / g)^2 (+ 1/12 for integer counts)` \[ADU\],
//!
//! and `var(u_f1) >= (F^-1)_ff`. The derivatives are central differences of
//! [`synth::expected_frame`], so the bound shares no code with the NLSQ's analytic Jacobian.
//! A pair's position bound is also the bound for any unbiased estimator of the pair's mean
//! position `(u_f1 + u_f2 - S_f) / 2`, which is all the sun vector depends on (eq 2.5/2.6).

use super::synth::{self, SynthSpec};
use super::width_model::WidthModel;
use super::{estimate_frame, Algorithm, EstimateOptions, NoiseModel, Workspace};
use crate::detect::Layout;
use crate::sensor::Sensor;
use nalgebra::{Matrix6, Vector6};
use rand::SeedableRng;
use rayon::prelude::*;

/// Fisher information of `[a1..a4, u_x1, u_y1]` for the model frame at `u1 = [u_x1, u_y1]`.
pub fn fisher(
    layout: &Layout,
    width: &WidthModel,
    u1: [f64; 2],
    amp: [f64; 4],
    bg: f64,
    noise: &NoiseModel,
) -> Matrix6<f64> {
    let frame = |t: &[f64; 6]| {
        let u = [t[4], t[4] + layout.spacing[0], t[5], t[5] + layout.spacing[1]];
        synth::expected_frame(layout, width, u, [t[0], t[1], t[2], t[3]], bg)
    };
    let theta = [amp[0], amp[1], amp[2], amp[3], u1[0], u1[1]];
    let mu = frame(&theta);
    let grads: Vec<Vec<f64>> = (0..6)
        .map(|i| {
            let h = if i < 4 { 1e-3 * theta[i].abs().max(1.0) } else { 1e-4 };
            let (mut p, mut m) = (theta, theta);
            p[i] += h;
            m[i] -= h;
            let (fp, fm) = (frame(&p), frame(&m));
            fp.iter().zip(&fm).map(|(a, b)| (a - b) / (2.0 * h)).collect()
        })
        .collect();
    let mut f = Matrix6::zeros();
    for k in 0..mu.len() {
        let w = 1.0 / noise.variance(mu[k]);
        let d = Vector6::from_fn(|i, _| grads[i][k]);
        f += d * d.transpose() * w;
    }
    f
}

/// The bound's standard deviations `[sd(u_x1), sd(u_y1)]` \[px\]; `None` if F is singular.
pub fn position_bound(
    layout: &Layout,
    width: &WidthModel,
    u1: [f64; 2],
    amp: [f64; 4],
    bg: f64,
    noise: &NoiseModel,
) -> Option<[f64; 2]> {
    let inv = fisher(layout, width, u1, amp, bg, noise).try_inverse()?;
    (inv[(4, 4)] > 0.0 && inv[(5, 5)] > 0.0).then(|| [inv[(4, 4)].sqrt(), inv[(5, 5)].sqrt()])
}

/// One estimator's accuracy against the bound.
#[derive(Debug, Clone, PartialEq)]
pub struct EfficiencyRow {
    /// What was run (the algorithm and its settings).
    pub label: String,
    /// Frames with status ok (of all drawn).
    pub frames: usize,
    pub drawn: usize,
    /// RMS error of the pair positions `[x, y]` \[px\].
    pub rms_px: [f64; 2],
    /// Mean error (bias) of the pair positions over all frames \[px\].
    pub bias_px: [f64; 2],
    /// RMS of the per-frame bound over the same frames \[px\].
    pub bound_px: [f64; 2],
    /// `sqrt(sum err^2 / sum bound^2)` over both families: 1 is efficient.
    pub efficiency: f64,
    /// The same with each point's own mean error removed (spread over the repeats only): the
    /// noise part, free of the estimator's position-dependent bias.
    pub noise_efficiency: f64,
}

impl EfficiencyRow {
    /// One table line.
    pub fn line(&self) -> String {
        format!(
            "{:<28} ok {:>5}/{:<5} rms [{:.5}, {:.5}] px  bound [{:.5}, {:.5}] px  rms/bound {:>6.3}  noise/bound {:>6.3}",
            self.label,
            self.frames,
            self.drawn,
            self.rms_px[0],
            self.rms_px[1],
            self.bound_px[0],
            self.bound_px[1],
            self.efficiency,
            self.noise_efficiency
        )
    }
}

/// The pair position `(u_f1 + u_f2 - S_f) / 2` of family `f`.
pub fn pair_position(u: &[f64; 4], layout: &Layout, f: usize) -> f64 {
    0.5 * (u[2 * f] + u[2 * f + 1] - layout.spacing[f])
}

/// Sums of one estimator's errors at one point (or over all), per family.
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    n: usize,
    e: [f64; 2],
    e2: [f64; 2],
    b2: [f64; 2],
    /// Within-point sum of squares and the bound-weighted degrees of freedom.
    within: f64,
    dof_b2: f64,
}

impl Sums {
    fn add_frame(&mut self, u: &[f64; 4], truth_u: &[f64; 4], bound: &[f64; 2], layout: &Layout) {
        self.n += 1;
        for f in 0..2 {
            let err = pair_position(u, layout, f) - truth_u[2 * f];
            self.e[f] += err;
            self.e2[f] += err * err;
            self.b2[f] += bound[f] * bound[f];
        }
    }

    /// Close one point: its within-point scatter.
    fn close_point(&mut self) {
        if self.n > 1 {
            let n = self.n as f64;
            self.within = (0..2).map(|f| self.e2[f] - self.e[f] * self.e[f] / n).sum();
            self.dof_b2 = (0..2).map(|f| self.b2[f] / n * (n - 1.0)).sum();
        }
    }

    fn add(&mut self, o: &Sums) {
        self.n += o.n;
        for f in 0..2 {
            self.e[f] += o.e[f];
            self.e2[f] += o.e2[f];
            self.b2[f] += o.b2[f];
        }
        self.within += o.within;
        self.dof_b2 += o.dof_b2;
    }

    fn row(&self, label: &str, drawn: usize) -> EfficiencyRow {
        let nf = self.n.max(1) as f64;
        EfficiencyRow {
            label: label.to_string(),
            frames: self.n,
            drawn,
            rms_px: [(self.e2[0] / nf).sqrt(), (self.e2[1] / nf).sqrt()],
            bias_px: [self.e[0] / nf, self.e[1] / nf],
            bound_px: [(self.b2[0] / nf).sqrt(), (self.b2[1] / nf).sqrt()],
            efficiency: ((self.e2[0] + self.e2[1]) / (self.b2[0] + self.b2[1])).sqrt(),
            noise_efficiency: (self.within / self.dof_b2).sqrt(),
        }
    }
}

/// Chip-1 coordinates of an ok estimate.
fn ok_u(r: &super::FrameEstimate, layout: &Layout) -> Option<[f64; 4]> {
    let m = r.m.filter(|_| r.status == super::Status::Ok)?;
    Some(std::array::from_fn(|k| layout.u_of_m(Layout::family(k), m[k])))
}

/// A labelled estimator configuration for the studies.
pub type Config = (String, EstimateOptions);

/// The default configuration of each algorithm, labelled by its name.
pub fn configs(sensor: &Sensor, algorithms: &[Algorithm]) -> Vec<Config> {
    algorithms.iter().map(|&a| (a.name().to_string(), EstimateOptions::new(sensor, a))).collect()
}

/// Model-matched frames (the estimators' own Gaussian model at `spec`'s width, with `noise`)
/// at every sun vector of `suns` with four distinct physical peaks, `repeats` draws each; every
/// configuration (its width and noise model replaced by `spec`'s and `noise`) estimates them on
/// the CPU, and its pair-position errors are compared with the bound. Frames with a merged x/y
/// peak are skipped (their bound depends on how an estimator constrains the merged amplitudes).
pub fn model_matched_study(
    sensor: &Sensor,
    spec: &SynthSpec,
    noise: &NoiseModel,
    suns: &[[f64; 3]],
    repeats: usize,
    seed: u64,
    configs: &[Config],
) -> Vec<EfficiencyRow> {
    let layout = Layout::new(sensor);
    let opts: Vec<EstimateOptions> =
        configs.iter().map(|(_, o)| EstimateOptions { width: spec.width, noise: *noise, ..o.clone() }).collect();
    let ests: Vec<_> = opts.iter().map(|o| super::estimator(sensor, o)).collect();
    let per_point: Vec<Option<Vec<Sums>>> = suns
        .par_iter()
        .enumerate()
        .map(|(i, &s0)| {
            let t = synth::truth(sensor, spec, s0).ok()?;
            if sensor.forward(s0).ok()?.physical_count() != 4 {
                return None;
            }
            let bound = position_bound(&layout, &spec.width, [t.u[0], t.u[2]], t.amp, spec.background_adu, noise)?;
            let expected = synth::expected_frame(&layout, &spec.width, t.u, t.amp, spec.background_adu);
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let mut ws = Workspace::default();
            let mut acc = vec![Sums::default(); opts.len()];
            for _ in 0..repeats {
                let frame = synth::draw(&expected, noise, &mut rng);
                for (a, (o, e)) in opts.iter().zip(&ests).enumerate() {
                    let r = estimate_frame(sensor, &layout, e.as_ref(), o, &frame, &mut ws);
                    if let Some(u) = ok_u(&r, &layout) {
                        acc[a].add_frame(&u, &t.u, &bound, &layout);
                    }
                }
            }
            acc.iter_mut().for_each(Sums::close_point);
            Some(acc)
        })
        .collect();
    summarise(configs, &per_point, repeats)
}

fn summarise(configs: &[Config], per_point: &[Option<Vec<Sums>>], repeats: usize) -> Vec<EfficiencyRow> {
    let mut total = vec![Sums::default(); configs.len()];
    let drawn = per_point.iter().flatten().count() * repeats;
    for p in per_point.iter().flatten() {
        for (t, s) in total.iter_mut().zip(p) {
            t.add(s);
        }
    }
    configs.iter().zip(&total).map(|((label, _), s)| s.row(label, drawn)).collect()
}

/// The bound for the renderer's own peak shape: the Fisher information of the noise-free
/// rendered frame with respect to two small rotations of the sun (about the mounting x and y
/// axes) and a brightness scale, by central differences of renders; mapped to the pair
/// positions through the forward model; the brightness marginalised. `[sd(u_x1), sd(u_y1)]` \[px\].
pub fn rendered_bound(renderer: &crate::render::run::Renderer, noise: &NoiseModel, s0: [f64; 3]) -> Option<[f64; 2]> {
    rendered_bounds(renderer, noise, &[s0])[0]
}

/// [`rendered_bound`] of every direction in `s0s`, their frames rendered in one batch (each
/// frame is the same whatever the batch).
pub fn rendered_bounds(
    renderer: &crate::render::run::Renderer,
    noise: &NoiseModel,
    s0s: &[[f64; 3]],
) -> Vec<Option<[f64; 2]>> {
    let suns: Vec<[f64; 3]> = s0s.iter().flat_map(|&s0| bound_suns(s0)).collect();
    let frames = renderer.render_cpu_ideal(0, &suns);
    let per = BOUND_SUNS * renderer.sensor.pixels as usize;
    let layout = Layout::new(&renderer.sensor);
    (0..s0s.len())
        .into_par_iter()
        .map(|i| {
            let suns = &suns[i * BOUND_SUNS..(i + 1) * BOUND_SUNS];
            bound_from_frames(&renderer.sensor, &layout, noise, suns, &frames[i * per..(i + 1) * per])
        })
        .collect()
}

/// Renders per [`rendered_bound`]: the sun and a turn either way about two axes.
const BOUND_SUNS: usize = 5;

/// Step of the turns of [`bound_suns`] [rad].
const BOUND_EPS: f64 = 1e-4;

/// `s0`, then `s0` turned by `±`[`BOUND_EPS`] about the mounting x axis, then about y.
fn bound_suns(s0: [f64; 3]) -> [[f64; 3]; BOUND_SUNS] {
    let turn = |axis: usize, a: f64| -> [f64; 3] {
        let (s, c) = a.sin_cos();
        match axis {
            0 => [s0[0], c * s0[1] - s * s0[2], s * s0[1] + c * s0[2]],
            _ => [c * s0[0] + s * s0[2], s0[1], -s * s0[0] + c * s0[2]],
        }
    };
    let eps = BOUND_EPS;
    [s0, turn(0, eps), turn(0, -eps), turn(1, eps), turn(1, -eps)]
}

/// The bound of [`rendered_bound`] from the ideal frames of [`bound_suns`].
fn bound_from_frames(
    sensor: &Sensor,
    layout: &Layout,
    noise: &NoiseModel,
    suns: &[[f64; 3]],
    frames: &[f32],
) -> Option<[f64; 2]> {
    let eps = BOUND_EPS;
    let px = sensor.pixels as usize;
    let f = |i: usize| &frames[i * px..(i + 1) * px];
    let bg = crate::detect::background(f(0), &mut Vec::new()).level;
    let mut fisher = nalgebra::Matrix3::<f64>::zeros();
    for k in 0..px {
        let mu = f(0)[k] as f64;
        let d = nalgebra::Vector3::new(
            (f(1)[k] as f64 - f(2)[k] as f64) / (2.0 * eps),
            (f(3)[k] as f64 - f(4)[k] as f64) / (2.0 * eps),
            mu - bg,
        );
        fisher += d * d.transpose() / noise.variance(mu);
    }
    let cov = fisher.try_inverse()?;
    // Jacobian of the pair positions with respect to the two rotations, from the forward model.
    let pair = |s: [f64; 3]| -> Option<[f64; 2]> {
        let m = sensor.forward(s).ok()?.positions();
        let u: [f64; 4] = std::array::from_fn(|k| layout.u_of_m(Layout::family(k), m[k]));
        Some([pair_position(&u, layout, 0), pair_position(&u, layout, 1)])
    };
    let mut j = nalgebra::Matrix2::<f64>::zeros();
    for a in 0..2 {
        let (p, m) = (pair(suns[1 + 2 * a])?, pair(suns[2 + 2 * a])?);
        for r in 0..2 {
            j[(r, a)] = (p[r] - m[r]) / (2.0 * eps);
        }
    }
    let c2 = cov.fixed_view::<2, 2>(0, 0).into_owned();
    let cu = j * c2 * j.transpose();
    (cu[(0, 0)] > 0.0 && cu[(1, 1)] > 0.0).then(|| [cu[(0, 0)].sqrt(), cu[(1, 1)].sqrt()])
}

/// The rendered-frame study against two bounds.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedStudy {
    /// Against the renderer's own peak shape ([`rendered_bound`]).
    pub physical: Vec<EfficiencyRow>,
    /// Against the Gaussian model's bound at the rendered peak heights and each configuration's
    /// width (what the estimators assume).
    pub gaussian: Vec<EfficiencyRow>,
}

/// Physically rendered frames (model mismatch): `repeats` noisy renders of every sun vector
/// with four distinct physical peaks, estimated by every configuration; pair-position errors
/// against the forward model's positions, compared with both bounds of [`RenderedStudy`].
pub fn rendered_study(
    sensor: &Sensor,
    suns: &[[f64; 3]],
    repeats: usize,
    seed: u64,
    configs: &[Config],
) -> RenderedStudy {
    use crate::render::run::Renderer;
    use crate::render::RenderOptions;
    let layout = Layout::new(sensor);
    let px = sensor.pixels as usize;
    let suns: Vec<[f64; 3]> =
        suns.iter().copied().filter(|&s| sensor.forward(s).is_ok_and(|p| p.physical_count() == 4)).collect();
    let quiet = Renderer::new(sensor, RenderOptions { noise: false, ..RenderOptions::default() }, seed);
    let ideal = quiet.render_cpu_ideal(0, &suns);
    let repeated: Vec<[f64; 3]> = suns.iter().flat_map(|&s| std::iter::repeat_n(s, repeats)).collect();
    let noisy = Renderer::new(sensor, RenderOptions::default(), seed).render_cpu(0, &repeated).counts;
    let noisy: Vec<f32> = noisy.iter().map(|&c| c as f32).collect();
    let results: Vec<Vec<super::FrameEstimate>> = configs
        .iter()
        .map(|(_, o)| {
            super::estimate_frames(sensor, &noisy, o, &crate::engine::Engine::Cpu).expect("the CPU engine cannot fail")
        })
        .collect();
    let noise = NoiseModel::from_sensor(sensor);
    let per_point: Vec<Option<(Vec<Sums>, Vec<Sums>)>> = (0..suns.len())
        .into_par_iter()
        .map(|i| {
            let m = sensor.forward(suns[i]).ok()?.positions();
            let u: [f64; 4] = std::array::from_fn(|k| layout.u_of_m(Layout::family(k), m[k]));
            let frame = &ideal[i * px..(i + 1) * px];
            let bg = crate::detect::background(frame, &mut Vec::new()).level;
            let amp: [f64; 4] = std::array::from_fn(|k| {
                let c = m[k].round() as usize;
                (c.saturating_sub(1)..=(c + 1).min(px - 1)).map(|j| frame[j] as f64).fold(0.0, f64::max) - bg
            });
            let physical = rendered_bound(&quiet, &noise, suns[i])?;
            let mut acc = (vec![Sums::default(); configs.len()], vec![Sums::default(); configs.len()]);
            for (a, (_, o)) in configs.iter().enumerate() {
                let gaussian = position_bound(&layout, &o.width, [u[0], u[2]], amp, bg, &noise)?;
                for r in &results[a][i * repeats..(i + 1) * repeats] {
                    if let Some(ue) = ok_u(r, &layout) {
                        acc.0[a].add_frame(&ue, &u, &physical, &layout);
                        acc.1[a].add_frame(&ue, &u, &gaussian, &layout);
                    }
                }
            }
            acc.0.iter_mut().chain(acc.1.iter_mut()).for_each(Sums::close_point);
            Some(acc)
        })
        .collect();
    let phys: Vec<Option<Vec<Sums>>> = per_point.iter().map(|p| p.as_ref().map(|p| p.0.clone())).collect();
    let gauss: Vec<Option<Vec<Sums>>> = per_point.iter().map(|p| p.as_ref().map(|p| p.1.clone())).collect();
    RenderedStudy { physical: summarise(configs, &phys, repeats), gaussian: summarise(configs, &gauss, repeats) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One batch of many directions gives each direction's own bound, bit for bit.
    #[test]
    fn batched_bounds_equal_single_ones() {
        let sensor = Sensor::ss411();
        let opts = crate::render::RenderOptions { noise: false, ..Default::default() };
        let renderer = crate::render::run::Renderer::new(&sensor, opts, 0);
        let noise = NoiseModel::from_sensor(&sensor);
        let s0s: Vec<[f64; 3]> = (0..7)
            .map(|i| crate::sensor::geometry::sun_from_angles((8.0 * i as f64).to_radians(), 0.9 * i as f64))
            .collect();
        let batch = rendered_bounds(&renderer, &noise, &s0s);
        assert!(batch.iter().filter(|b| b.is_some()).count() >= 6, "{batch:?}");
        for (s0, b) in s0s.iter().zip(&batch) {
            let one = rendered_bound(&renderer, &noise, *s0);
            assert_eq!(one.map(|v| v.map(f64::to_bits)), b.map(|v| v.map(f64::to_bits)), "{s0:?}");
        }
    }

    /// White noise, equal isolated peaks: `var(u) = sigma_w sigma_n^2 / (a^2 sqrt(pi))` per
    /// pair (two peaks of `a^2 sqrt(pi) / (2 sigma_w sigma_n^2)` information each), the
    /// position uncorrelated with the amplitudes by symmetry. Sampling adds terms of relative
    /// size ~exp(-pi^2 sigma^2) (Poisson summation): 2e-6 at sigma = 1.15.
    #[test]
    fn white_noise_bound_matches_the_closed_form() {
        let layout = Layout::new(&Sensor::ss411());
        let noise =
            NoiseModel { e_per_adu: 15.0, read_noise_e: 150.0, bias_adu: 0.0, shot_noise: false, quantised: false };
        let sn2 = noise.floor_variance();
        for sigma in [1.15, 1.5, 2.0] {
            let w = WidthModel::constant(sigma);
            let a = 2000.0;
            let b = position_bound(&layout, &w, [60.3, 170.6], [a; 4], 70.0, &noise).unwrap();
            let want = (sigma * sn2 / (a * a * std::f64::consts::PI.sqrt())).sqrt();
            // The y pair (11.1 px apart) is isolated only while sigma is small.
            let n = if sigma < 1.6 { 2 } else { 1 };
            for v in &b[..n] {
                assert!((v / want - 1.0).abs() < 1e-4, "sigma {sigma}: {v} vs {want}");
            }
        }
    }

    #[test]
    fn shot_noise_raises_the_bound() {
        let layout = Layout::new(&Sensor::ss411());
        let w = WidthModel::default();
        let quiet =
            NoiseModel { e_per_adu: 15.0, read_noise_e: 30.0, bias_adu: 40.0, shot_noise: false, quantised: true };
        let shot = NoiseModel { shot_noise: true, ..quiet };
        let b0 = position_bound(&layout, &w, [60.3, 170.6], [2700.0; 4], 70.0, &quiet).unwrap();
        let b1 = position_bound(&layout, &w, [60.3, 170.6], [2700.0; 4], 70.0, &shot).unwrap();
        assert!(b1[0] > 3.0 * b0[0], "{b0:?} {b1:?}");
    }
}
