//! The image-domain normal-equations stage's CPU twin against the dense path (full residual
//! vector, central-difference Jacobian, `J^T J` by nalgebra), and the kernel fit against the
//! dense fit: the same parameters within a small fraction of their standard errors.

use nalgebra::{DMatrix, DVector};
use suncal::calibrate::image::{affine_fit, calibrate_image_with, noise_weights, ImageMethod, ImageObservation};
use suncal::calibrate::params::{parse_params, ParamSpec};
use suncal::calibrate::solve::{fd_jacobian, STATUS_CONVERGED, STATUS_STEP};
use suncal::calibrate::{CalState, Observation, Truth};
use suncal::cpu::image_normal::image_normal_main;
use suncal::engine::Engine;
use suncal::fieldpoints::annulus_points;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::stages::image_normal::{rows_per_frame, ImageNormalFrame, ImageNormalOut, ImageNormalParams, FRAME_USED};
use suncal::Sensor;

fn truth_sensor() -> Sensor {
    let mut s = Sensor::ss411();
    s.rho_x = -5.65e-3;
    s.h = 4.06e-3;
    s.n_glass = 1.49;
    s.gap_long = 35e-6;
    s.gap_trans = 12e-6;
    s
}

/// Noisy frames of `truth` at `n` field points.
fn observed(truth: &Sensor, n: usize) -> Vec<ImageObservation> {
    let pts = annulus_points(n, 5, 65f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).collect();
    let frames = Renderer::new(truth, RenderOptions::default(), 21).render_cpu(0, &suns);
    let px = truth.pixels as usize;
    pts.iter()
        .enumerate()
        .map(|(i, p)| ImageObservation {
            id: i as u64,
            truth: Truth::Sun(p.s0),
            frame: frames.counts[i * px..(i + 1) * px].iter().map(|&c| c as f32).collect(),
        })
        .collect()
}

/// The ideal frames at scaled parameters `x` (the renderer's f32 frames, all frames in a row).
fn ideal(base: &CalState, specs: &[ParamSpec], obs: &[ImageObservation], x: &DVector<f64>) -> Vec<f32> {
    let s = base.with_scaled(specs, x.as_slice());
    let suns: Vec<[f64; 3]> = obs.iter().map(|o| s.true_sun(&o.truth)).collect();
    let opts = RenderOptions { noise: false, optics_only: false, sample_scale: 1 };
    Renderer::new(&s.sensor, opts, 0).render_cpu(0, &suns).ideal
}

/// The dense path's residual vector: per frame the f64 affine fit, weighted residuals.
fn dense_residuals(
    base: &CalState,
    specs: &[ParamSpec],
    obs: &[ImageObservation],
    w: &[f64],
    x: &DVector<f64>,
) -> DVector<f64> {
    let pred = ideal(base, specs, obs, x);
    let px = base.sensor.pixels as usize;
    let mut r = Vec::new();
    for (f, o) in obs.iter().enumerate() {
        let (p, wf) = (&pred[f * px..(f + 1) * px], &w[f * px..(f + 1) * px]);
        let (a, b) = affine_fit(p, &o.frame, wf);
        r.extend((0..px).map(|m| wf[m] * (o.frame[m] as f64 - a * p[m] as f64 - b)));
    }
    DVector::from_vec(r)
}

#[test]
fn twin_matches_the_dense_normal_equations() {
    let truth = truth_sensor();
    let obs = observed(&truth, 40);
    let specs = parse_params("rho_x,h,n_glass,gap_long").unwrap();
    let mut start = truth.clone();
    // A few hundred standard errors off, so the gradient is signal, not noise.
    start.rho_x += 3e-6;
    start.h -= 2e-6;
    let base = CalState::new(start);
    let w = noise_weights(&base, &obs);
    let x = DVector::from_vec(base.to_scaled(&specs));
    let f = |v: &DVector<f64>| dense_residuals(&base, &specs, &obs, &w, v);
    let r = f(&x);
    let j = fd_jacobian(&f, &x);
    let (jtj, jtr) = (j.transpose() * &j, j.transpose() * &r);
    // The twin's rows: derivative frames by central differences of the same renders.
    let (px, np, h) = (truth.pixels as usize, specs.len(), 1e-3);
    let pred = ideal(&base, &specs, &obs, &x);
    let d: Vec<Vec<f32>> = (0..np)
        .map(|k| {
            let (mut a, mut b) = (x.clone(), x.clone());
            a[k] += h;
            b[k] -= h;
            let (pa, pb) = (ideal(&base, &specs, &obs, &a), ideal(&base, &specs, &obs, &b));
            pa.iter().zip(&pb).map(|(u, v)| ((*u as f64 - *v as f64) / (2.0 * h)) as f32).collect()
        })
        .collect();
    let len = rows_per_frame(np) * px;
    let mut rows = vec![0f32; obs.len() * len];
    for (i, o) in obs.iter().enumerate() {
        let row = &mut rows[i * len..(i + 1) * len];
        let at = i * px..(i + 1) * px;
        row[..px].copy_from_slice(&o.frame);
        for m in 0..px {
            row[px + m] = w[i * px + m] as f32;
        }
        row[2 * px..3 * px].copy_from_slice(&pred[at.clone()]);
        for k in 0..np {
            row[(3 + k) * px..(4 + k) * px].copy_from_slice(&d[k][at.clone()]);
        }
    }
    let params = ImageNormalParams::new(px, np);
    let frames = vec![ImageNormalFrame { flags: [FRAME_USED, 0, 0, 0] }; obs.len()];
    let mut out = vec![bytemuck::Zeroable::zeroed(); obs.len()];
    image_normal_main(&params, &frames, &rows, &mut out);
    let (mut tjtj, mut tjtr, mut trtr) = (DMatrix::<f64>::zeros(np, np), DVector::<f64>::zeros(np), 0.0);
    for o in &out as &[ImageNormalOut] {
        for k in 0..np {
            for l in 0..np {
                tjtj[(k, l)] += o.jtj[k][l] as f64;
            }
            tjtr[k] += o.jtr[k] as f64;
        }
        trtr += o.misc[0] as f64;
    }
    eprintln!(
        "dense J^T J {jtj:.4e}\ntwin {tjtj:.4e}\ndense J^T r {jtr:.4e} twin {tjtr:.4e}\nr^T r {} vs {trtr}",
        r.norm_squared()
    );
    // r^T r: the same residuals, f32 sums against f64.
    assert!((trtr - r.norm_squared()).abs() < 1e-4 * r.norm_squared(), "{trtr} vs {}", r.norm_squared());
    // J^T J: Kaufman's projection drops a term of the order of residual / signal (about
    // 1/SNR of a frame, under 1e-2); entries compared on the scale sqrt(J_kk J_ll).
    for k in 0..np {
        for l in 0..np {
            let scale = (jtj[(k, k)] * jtj[(l, l)]).sqrt();
            assert!(
                (tjtj[(k, l)] - jtj[(k, l)]).abs() < 1e-2 * scale,
                "J^T J ({k},{l}): {} vs {}",
                tjtj[(k, l)],
                jtj[(k, l)]
            );
        }
    }
    // J^T r is exact in both (the residual is orthogonal to [p, 1]).
    assert!((&tjtr - &jtr).norm() < 1e-2 * jtr.norm(), "J^T r {tjtr} vs {jtr}");
}

#[test]
fn kernel_fit_matches_the_dense_fit_within_its_standard_errors() {
    let truth = truth_sensor();
    let obs = observed(&truth, 60);
    let check: Vec<Observation> = annulus_points(200, 8, 65f64.to_radians())
        .unwrap()
        .iter()
        .filter_map(|p| {
            let m = truth.forward(p.s0).ok()?.positions();
            Some(Observation { id: p.id as u64, m, truth: Truth::Sun(p.s0) })
        })
        .collect();
    let specs = parse_params("rho_x,rho_y,h,gap_long").unwrap();
    let mut start = truth.clone();
    start.rho_x += 5e-5;
    start.h -= 4e-5;
    start.gap_long = 0.0;
    let start = CalState::new(start);
    let run = |m| calibrate_image_with(&start, &specs, &obs, &check, &Engine::Cpu, m, false).unwrap();
    let (dense, kernel) = (run(ImageMethod::Dense), run(ImageMethod::Kernel));
    let x = |r: &suncal::calibrate::solve::CalibrationResult| r.state.to_scaled(&specs);
    let (xd, xk) = (x(&dense), x(&kernel));
    for k in 0..specs.len() {
        let se = dense.std_errors[k] / specs[k].scale;
        let ratio = kernel.std_errors[k] / dense.std_errors[k];
        eprintln!(
            "{}: dense {:.9e} kernel {:.9e} diff {:.3} se, se ratio {ratio:.4}",
            specs[k].name,
            xd[k] * specs[k].scale,
            xk[k] * specs[k].scale,
            (xk[k] - xd[k]) / se
        );
        // The kernel stops within 0.2 se of the optimum (its step test, at the f32 renderer's
        // resolution), the dense path bounces by about 0.1 se at its cap: 0.3 se.
        assert!((xk[k] - xd[k]).abs() < 0.3 * se, "{}: {} vs {} (se {se})", specs[k].name, xk[k], xd[k]);
        // Both covariances come from central-difference Jacobians at the optimum (the kernel's
        // forward differences, used for the steps only, carry f32 rendering noise that adds to
        // J^T J and shrank the standard errors by up to 10%); Kaufman's dropped term is second
        // order at a fitting model: 2%. Measured 0.05% here, at most 0.5% over five noise seeds
        // (with a 1e-3 central step, f32 rounding of the pixel coordinates made gap_long's
        // ratio 0.95–1.006 across the same seeds: `image_lm::CENTRAL_FD_STEP`).
        assert!((ratio - 1.0).abs() < 0.02, "{}: se ratio {ratio}", specs[k].name);
    }
    assert!(kernel.success && [STATUS_STEP, STATUS_CONVERGED].contains(&kernel.status), "{}", kernel.message);
    assert!(kernel.iterations < 25 && !kernel.stop_reason.is_empty(), "{}", kernel.message);
    assert!(kernel.njev() >= 2 && kernel.nfev() > kernel.njev(), "{:?}", kernel.evaluations);
    let chi2 = |r: &suncal::calibrate::solve::CalibrationResult| r.residuals.chi2_dof.unwrap();
    assert!((chi2(&kernel) - chi2(&dense)).abs() < 1e-3 * chi2(&dense), "{} vs {}", chi2(&kernel), chi2(&dense));
}
