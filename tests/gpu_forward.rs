//! GPU (f32 WGSL) vs CPU twin (f64) parity of the forward model.
//! Skips without an adapter unless `SUNCAL_REQUIRE_GPU=1`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use suncal::cpu::forward::forward as twin;
use suncal::gpu::{gpu_or_skip, Gpu};
use suncal::sensor::geometry::sun_from_angles;
use suncal::stages::forward::{pack_sun, ForwardOut};
use suncal::Sensor;

/// Largest allowed |m_gpu - m_cpu| on an ok peak [px].
const TOL_M: f32 = 1e-4;
/// A decision this close to its threshold may go either way in f32 [px].
const NEAR_PX: f64 = 1e-4;
/// Likewise for the field-of-view and behind-sensor tests [rad].
const NEAR_RAD: f64 = 1e-6;

fn perturbed() -> Sensor {
    let mut s = Sensor::ss411();
    s.phi = 0.01;
    s.psi = 0.8;
    s.n_glass = 1.47;
    s.gap_long = 2e-5;
    s.gap_trans = 1e-5;
    s
}

/// Perturbed, with the array shifted and the field widened so that peaks fall off both ends.
fn shifted() -> Sensor {
    let mut s = perturbed();
    s.rho_x = -4.2e-3;
    s.rho_y = -8.0e-3;
    s.field.fov_half_angle_deg = 80.0;
    s
}

/// Sun vectors of assorted lengths: most across the field of view (uniform in solid angle),
/// some beyond it, some behind, some within 1e-5 rad of the FOV edge, and invalid ones.
fn samples(sensor: &Sensor, n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let fov = sensor.fov_half_angle();
    let mut v = Vec::with_capacity(n + 8);
    for i in 0..n {
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let zeta = match i % 20 {
            0 => rng.random_range(fov..std::f64::consts::FRAC_PI_2),
            1 => rng.random_range(std::f64::consts::FRAC_PI_2..std::f64::consts::PI),
            2 => fov + rng.random_range(-1e-5..1e-5),
            _ => rng.random_range(fov.cos()..1.0f64).acos(),
        };
        let len = 10f64.powf(rng.random_range(-3.0..3.0));
        v.push(sun_from_angles(zeta, az).map(|c| c * len));
    }
    v.extend([
        [0.0, 0.0, 0.0],
        [f64::NAN, 0.0, 1.0],
        [0.0, f64::INFINITY, 1.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
        [1.0, 0.0, 0.0],
        [1e200, 2e200, 3e200],
        [1e-200, -2e-200, 3e-200],
    ]);
    v
}

fn near(x: f64, threshold: f64) -> bool {
    (x - threshold).abs() < NEAR_PX
}

/// Whether any decision of the f64 model for `s0` lies within f32 reach of its threshold.
fn near_boundary(sensor: &Sensor, s0: [f64; 3]) -> bool {
    let norm = (s0[0] * s0[0] + s0[1] * s0[1] + s0[2] * s0[2]).sqrt();
    if norm == 0.0 || !norm.is_finite() {
        return false;
    }
    let s = s0.map(|c| c / norm);
    let zeta = s[0].hypot(s[1]).atan2(s[2]);
    let fov = sensor.fov_half_angle();
    if s[2].abs() < NEAR_RAD || (zeta - fov).abs() < NEAR_RAD {
        return true;
    }
    if s[2] <= 0.0 || zeta > fov {
        return false;
    }
    let edge = sensor.chip_pixels() as f64 - 0.5;
    let end = sensor.pixels as f64 - 0.5;
    let mut m = [0.0; 4];
    for (k, &c) in sensor.strip_lines(s).iter().enumerate() {
        let (m1, m2) = (sensor.crossing(k, c, 1), sensor.crossing(k, c, 2));
        if near(m1, -0.5) || near(m1, edge) || near(m2, edge) || near(m2, end) {
            return true;
        }
        m[k] = if m1 < edge { m1 } else { m2 };
    }
    (0..2).any(|i| (2..4).any(|j| near((m[i] - m[j]).abs(), sensor.field.overlap_px)))
}

#[derive(Default, Debug)]
struct Tally {
    total: usize,
    ok_peaks: usize,
    max_dm: f32,
    boundary: usize,
    statuses: std::collections::BTreeMap<&'static str, usize>,
}

fn compare(gpu: &Gpu, name: &str, sensor: &Sensor, suns: &[[f64; 3]]) -> Tally {
    let packed: Vec<[f32; 4]> = suns.iter().map(|&s| pack_sun(s)).collect();
    let kernel = gpu.forward_kernel().expect("forward pipeline");
    let g = kernel.run(gpu, sensor, &packed).expect("gpu forward");
    let mut c = vec![ForwardOut { status: u32::MAX, ..bytemuck::Zeroable::zeroed() }; packed.len()];
    twin(sensor, &packed, &mut c);
    assert_eq!(g.len(), c.len());
    let mut t = Tally { total: g.len(), ..Default::default() };
    for (i, (g, c)) in g.iter().zip(&c).enumerate() {
        *t.statuses.entry(c.status_name()).or_default() += 1;
        let s0 = packed[i].map(|v| v as f64);
        let s0 = [s0[0], s0[1], s0[2]];
        let same = g.status == c.status && g.chip == c.chip && g.detail == c.detail && g.count == c.count;
        if !same {
            assert!(
                near_boundary(sensor, s0),
                "{name}: sample {i} {s0:?}: gpu {g:?} vs cpu {c:?}, not near a decision boundary"
            );
            t.boundary += 1;
            continue;
        }
        if c.is_ok() {
            for k in 0..4 {
                let dm = (g.m[k] - c.m[k]).abs();
                assert!(dm <= TOL_M, "{name}: sample {i} {s0:?} peak {k}: gpu {} cpu {}", g.m[k], c.m[k]);
                t.max_dm = t.max_dm.max(dm);
                t.ok_peaks += 1;
            }
        }
    }
    eprintln!(
        "{name}: {} vectors, {} ok peaks, max |dm| = {:.3e} px, {} boundary mismatches, statuses {:?}",
        t.total, t.ok_peaks, t.max_dm, t.boundary, t.statuses
    );
    assert!(t.boundary * 1000 < t.total, "{name}: {} boundary mismatches in {}", t.boundary, t.total);
    t
}

#[test]
fn gpu_matches_cpu_twin() {
    let Some(gpu) = gpu_or_skip("gpu_matches_cpu_twin") else {
        return;
    };
    let mut seen = std::collections::BTreeSet::new();
    for (seed, (name, sensor)) in
        [("ss411", Sensor::ss411()), ("perturbed", perturbed()), ("shifted", shifted())].into_iter().enumerate()
    {
        let t = compare(&gpu, name, &sensor, &samples(&sensor, 20_000, seed as u64));
        assert!(t.ok_peaks > 40_000, "{name}: too few ok peaks");
        seen.extend(t.statuses.keys().copied());
    }
    for want in ["ok", "invalid_input", "behind_sensor", "out_of_fov", "off_array", "in_gap"] {
        assert!(seen.contains(want), "no sample produced {want}; seen {seen:?}");
    }
}

#[test]
fn gpu_chunking_is_seamless() {
    let Some(gpu) = gpu_or_skip("gpu_chunking_is_seamless") else {
        return;
    };
    let sensor = perturbed();
    let packed: Vec<[f32; 4]> = samples(&sensor, 2_500, 7).into_iter().map(pack_sun).collect();
    let kernel = gpu.forward_kernel().expect("forward pipeline");
    let whole = kernel.run(&gpu, &sensor, &packed).expect("one chunk");
    let chunked = kernel.run_chunked(&gpu, &sensor, &packed, 1000).expect("three chunks");
    assert_eq!(whole, chunked);
    assert!(kernel.run(&gpu, &sensor, &[]).expect("empty").is_empty());
}
