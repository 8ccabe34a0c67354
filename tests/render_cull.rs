//! The CPU renderer's pixel culling (issue 14): pixels that no strip of the frame can reach are
//! skipped before clipping, and the frames stay bit-identical to the unculled renderer's, over
//! random sensors (gapped, turned, other glass and slits), random and grazing sun vectors, with
//! and without the ghost, with and without diffraction.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use suncal::cpu::render::{render_main, render_main_unculled};
use suncal::render::run::Renderer;
use suncal::render::{pack_suns, RenderOptions};
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;

/// A random sensor of the class: every geometric parameter perturbed, gaps of either sign.
fn random_sensor(rng: &mut ChaCha8Rng) -> Sensor {
    let mut s = Sensor::ss411();
    s.phi = rng.random_range(-0.05..0.05);
    s.psi = rng.random_range(0.6..0.95);
    s.rho_x = rng.random_range(-6.2e-3..-5.2e-3);
    s.rho_y = rng.random_range(-6.2e-3..-5.2e-3);
    s.h = rng.random_range(3.0e-3..5.0e-3);
    s.n_glass = rng.random_range(1.45..1.6);
    s.d_x = rng.random_range(6.5e-4..8.5e-4);
    s.d_y = rng.random_range(2.0e-4..3.0e-4);
    s.gap_long = rng.random_range(-20e-6..80e-6);
    s.gap_trans = rng.random_range(-30e-6..30e-6);
    s.slits.width = rng.random_range(60e-6..180e-6);
    s.source.angular_diameter_deg = rng.random_range(0.0..1.0);
    s
}

/// Sun vectors: uniform over the hemisphere's first 80 deg, then grazing ones (85–89.9 deg) and
/// the boresight.
fn suns(rng: &mut ChaCha8Rng, n: usize) -> Vec<[f64; 3]> {
    let mut v: Vec<[f64; 3]> = (0..n)
        .map(|_| {
            let zeta = rng.random_range(80f64.to_radians().cos()..1.0).acos();
            sun_from_angles(zeta, rng.random_range(0.0..std::f64::consts::TAU))
        })
        .collect();
    for k in 0..8 {
        let zeta = (85.0 + 0.6 * k as f64).to_radians();
        v.push(sun_from_angles(zeta, rng.random_range(0.0..std::f64::consts::TAU)));
    }
    v.push([0.0, 0.0, 1.0]);
    v
}

fn compare(sensor: &Sensor, opts: RenderOptions, suns: &[[f64; 3]]) -> (usize, usize) {
    let r = Renderer::new(sensor, opts, 1);
    let (o, _) = r.params(0, suns.len());
    let packed = pack_suns(suns);
    let n = suns.len() * sensor.pixels as usize;
    let (mut culled, mut full) = (vec![0.0f32; n], vec![0.0f32; n]);
    render_main(&o, &r.disc, &packed, &mut culled);
    render_main_unculled(&o, &r.disc, &packed, &mut full);
    for (i, (a, b)) in culled.iter().zip(&full).enumerate() {
        assert_eq!(a.to_bits(), b.to_bits(), "frame {} pixel {}: culled {a} unculled {b}", i / 256, i % 256);
    }
    let lit = full.iter().filter(|&&x| x > 0.0).count();
    (lit, n)
}

#[test]
fn culled_frames_are_bit_identical_to_unculled_ones() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let (mut lit, mut total) = (0, 0);
    for i in 0..12 {
        let mut sensor = random_sensor(&mut rng);
        if i % 4 == 1 {
            sensor.slits.diffraction = "fresnel".into();
        }
        let suns = suns(&mut rng, 40);
        // Ghost and stray on (the ghost's strips at depth 3h are culled too), then direct light only.
        let optics_only = i % 3 == 2;
        let opts = RenderOptions { noise: false, optics_only, sample_scale: 1 };
        let (l, n) = compare(&sensor, opts, &suns);
        if optics_only {
            lit += l;
            total += n;
        }
    }
    // Direct light alone lights a small part of the array: what culling saves.
    eprintln!("direct light: {lit} of {total} pixels lit ({:.1}%)", 100.0 * lit as f64 / total as f64);
    assert!(lit > 0 && lit * 4 < total);
}

/// The ideal frames alone (`Renderer::render_cpu_ideal`, which the noise model's bound renders)
/// are `render_cpu`'s ideal frames bit for bit, noise on and off, on random sensors and suns
/// (grazing ones included); and the frames are lit, so the comparison is not of backgrounds only.
#[test]
fn ideal_frames_alone_equal_the_full_renders() {
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    for noise in [false, true] {
        let sensor = random_sensor(&mut rng);
        let s0 = suns(&mut rng, 40);
        let r = Renderer::new(&sensor, RenderOptions { noise, ..RenderOptions::default() }, 3);
        let full = r.render_cpu(7, &s0).ideal;
        let alone = r.render_cpu_ideal(7, &s0);
        assert_eq!(full.len(), alone.len());
        assert!(full.iter().zip(&alone).all(|(a, b)| a.to_bits() == b.to_bits()), "noise {noise}");
        // The engine's ideal-only render (the bias correction's, `render --noise off`'s) is this one.
        let engine = r.render_ideal(&suncal::engine::Engine::Cpu, 7, &s0).unwrap();
        assert!(engine.iter().zip(&alone).all(|(a, b)| a.to_bits() == b.to_bits()) && engine.len() == alone.len());
        let (lo, hi) = full.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(hi > lo + 100.0, "noise {noise}: frames unlit ({lo}..{hi} ADU)");
    }
}
