//! The renderer's physics against the geometric model, its own convergence, and the configured
//! noise statistics; frames independent of batching.

use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;

fn optics_only() -> RenderOptions {
    RenderOptions { noise: false, optics_only: true, sample_scale: 1 }
}

/// A sensor "not seen before": perturbed geometry with both gaps.
fn gapped() -> Sensor {
    let mut s = Sensor::ss411();
    s.phi = 0.012;
    s.psi = 0.80;
    s.rho_x = -5.62e-3;
    s.rho_y = -5.81e-3;
    s.h = 4.1e-3;
    s.n_glass = 1.47;
    s.gap_long = 40e-6;
    s.gap_trans = -15e-6;
    s
}

/// Centroid of the ideal frame in a ±4 px window, for every isolated peak away from the chip
/// edge; returns (geometric m, centroid) pairs.
fn centroids(sensor: &Sensor, r: &Renderer, s0: [f64; 3]) -> Vec<(f64, f64)> {
    let Ok(peaks) = sensor.forward(s0) else { return vec![] };
    let f = r.render_cpu(0, &[s0]).ideal;
    let m = peaks.positions();
    let edge = sensor.chip_pixels() as f64 - 0.5;
    let mut out = vec![];
    for (k, &mk) in m.iter().enumerate() {
        let isolated = m.iter().enumerate().all(|(j, &o)| j == k || (o - mk).abs() > 9.0);
        let c = mk.round() as i64;
        if !isolated || (mk - edge).abs() < 5.0 || c < 5 || c > sensor.pixels as i64 - 6 {
            continue;
        }
        let (lo, hi) = ((c - 4) as usize, (c + 4) as usize);
        let sw: f64 = f[lo..=hi].iter().map(|&v| v as f64).sum();
        let cen = (lo..=hi).map(|i| i as f64 * f[i] as f64).sum::<f64>() / sw;
        out.push((mk, cen));
    }
    out
}

#[test]
fn noise_free_centroids_follow_the_geometric_model() {
    for sensor in [Sensor::ss411(), gapped()] {
        let r = Renderer::new(&sensor, optics_only(), 0);
        let (mut n, mut worst) = (0, 0.0f64);
        for zi in 0..=13 {
            for ai in 0..12 {
                let s0 = sun_from_angles((zi as f64 * 5.0).to_radians(), (ai as f64 * 30.0 + 7.0).to_radians());
                for (m, c) in centroids(&sensor, &r, s0) {
                    worst = worst.max((c - m).abs());
                    n += 1;
                }
            }
        }
        assert!(n > 300, "{n} peaks compared");
        assert!(worst < 0.02, "worst centroid error {worst} px");
    }
}

#[test]
fn doubling_the_samples_moves_no_centroid_by_a_thousandth() {
    let sensor = gapped();
    let r1 = Renderer::new(&sensor, optics_only(), 0);
    let r2 = Renderer::new(&sensor, RenderOptions { sample_scale: 2, ..optics_only() }, 0);
    let mut worst = 0.0f64;
    for zi in 0..=7 {
        for ai in 0..6 {
            let s0 = sun_from_angles((zi as f64 * 10.0).to_radians(), (ai as f64 * 60.0 + 11.0).to_radians());
            let (a, b) = (centroids(&sensor, &r1, s0), centroids(&sensor, &r2, s0));
            for ((_, c1), (_, c2)) in a.iter().zip(&b) {
                worst = worst.max((c1 - c2).abs());
            }
        }
    }
    assert!(worst < 1e-3, "centroid moved {worst} px when doubling every sample count");
}

#[test]
fn a_fully_lit_pixel_collects_signal_e_at_normal_incidence() {
    // Closed form: a slit far wider than a pixel, a point source at the boresight, no dispersion.
    let mut s = Sensor::ss411();
    s.slits.width = 1.2e-3;
    s.d_x = 1.0e-3;
    s.source.angular_diameter_deg = 0.0;
    s.source.dispersion = "none".into();
    s.detector.edge_response = 1.0;
    let r = Renderer::new(&s, optics_only(), 0);
    let f = r.render_cpu(0, &[[0.0, 0.0, 1.0]]);
    let e_per_adu = s.detector.e_per_adu as f32;
    // The x1 strip covers x in [-1.6, -0.4] mm: pixel 80 (x ≈ -3.1 mm) is dark, pixel 100 at
    // x = rho_x + 100 * pitch * cos(psi) = -1.21 mm is fully inside.
    let lit = f.ideal[100] * e_per_adu;
    assert!((lit / s.detector.signal_e as f32 - 1.0).abs() < 1e-5, "{lit}");
    assert_eq!(f.ideal[80], 0.0);
}

#[test]
fn repeated_noisy_renders_match_the_noise_model() {
    let mut s = Sensor::ss411();
    s.detector.prnu = 0.0;
    let k = 3000;
    let r = Renderer::new(&s, RenderOptions::default(), 77);
    let suns = vec![[0.0, 0.0, 1.0]; k];
    let f = r.render_cpu(0, &suns);
    let px = s.pixels as usize;
    let d = &s.detector;
    let g = d.e_per_adu;
    let mut checked = 0;
    for m in [20usize, 110, 111, 140] {
        let ideal = f.ideal[m] as f64;
        let xs: Vec<f64> = (0..k).map(|i| f.counts[i * px + m] as f64).collect();
        let mean = xs.iter().sum::<f64>() / k as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1) as f64;
        // Model in ADU^2: shot (photo + dark charge) / g + read^2 / g^2 + quantisation 1/12.
        let charge = (ideal - d.bias_adu) * g;
        let want = charge / (g * g) + (d.read_noise_e / g).powi(2) + 1.0 / 12.0;
        assert!((mean - ideal).abs() < 5.0 * (want / k as f64).sqrt(), "pixel {m}: mean {mean} vs {ideal}");
        assert!((var / want - 1.0).abs() < 5.0 * (2.0 / k as f64).sqrt(), "pixel {m}: var {var} vs {want}");
        checked += 1;
    }
    assert_eq!(checked, 4);
}

#[test]
fn frames_do_not_depend_on_batching() {
    let s = Sensor::ss411();
    let r = Renderer::new(&s, RenderOptions::default(), 5);
    let suns: Vec<[f64; 3]> = (0..10).map(|i| sun_from_angles(0.05 * i as f64, 0.7 * i as f64)).collect();
    let all = r.render_cpu(100, &suns);
    let px = s.pixels as usize;
    let tail = r.render_cpu(104, &suns[4..]);
    assert_eq!(&all.counts[4 * px..], &tail.counts[..]);
    let other_seed = Renderer::new(&s, RenderOptions::default(), 6).render_cpu(100, &suns);
    assert_ne!(all.counts, other_seed.counts);
}

#[test]
fn gain_pattern_belongs_to_the_sensor_not_the_run() {
    let s = Sensor::ss411();
    let a = suncal::render::gain_pattern(&s, false);
    let table = Renderer::new(&s, RenderOptions::default(), 99).gain;
    assert_eq!(table.len(), 2 * s.pixels as usize, "the gain table holds the gain then the dark pattern");
    assert_eq!(a[..], table[..s.pixels as usize]);
    assert_eq!(suncal::render::dark_pattern(&s, false)[..], table[s.pixels as usize..]);
    let mean = a.iter().map(|&g| g as f64).sum::<f64>() / a.len() as f64;
    let rms = (a.iter().map(|&g| (g as f64 - mean).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
    assert!((rms / s.detector.prnu - 1.0).abs() < 0.3, "PRNU rms {rms}");
}

#[test]
fn saturation_clips_at_full_scale() {
    let mut s = Sensor::ss411();
    s.detector.signal_e = 1e6;
    let r = Renderer::new(&s, RenderOptions::default(), 1);
    let f = r.render_cpu(0, &[[0.0, 0.0, 1.0]]);
    let full = (1u32 << s.detector.adc_bits) - 1;
    assert_eq!(*f.counts.iter().max().unwrap(), full);
    assert!(f.ideal.iter().any(|&v| v > full as f32), "the ideal frame is not clipped");
}

/// Rms and mean of a pattern.
fn rms_mean(v: &[f64]) -> (f64, f64) {
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    ((v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt(), mean)
}

#[test]
fn dark_signal_nonuniformity_is_a_fixed_pattern_of_the_requested_rms() {
    // A sun behind the sensor: no light, so the ideal frame is dark_e * dark[m] / g + bias.
    let mut s = Sensor::ss411();
    s.detector.dsnu = 0.2;
    let d = s.detector.clone();
    let dark = [0.0, 0.0, -1.0];
    let px = s.pixels as usize;
    let ideal_dark = |s: &Sensor, seed: u64, first_id: u32| -> Vec<f64> {
        let f = Renderer::new(s, RenderOptions::default(), seed).render_cpu(first_id, &[dark, dark]);
        f.ideal.iter().map(|&v| (v as f64 - s.detector.bias_adu) * s.detector.e_per_adu).collect()
    };
    let a = ideal_dark(&s, 1, 0);
    // The requested rms about dark_e (256 pixels: a 4.4% standard error of the rms).
    let (rms, mean) = rms_mean(&a[..px]);
    assert!((rms / (d.dsnu * d.dark_e) - 1.0).abs() < 0.15, "DSNU rms {rms} e-, want {}", d.dsnu * d.dark_e);
    assert!((mean / d.dark_e - 1.0).abs() < 0.05, "mean dark {mean} e-");
    // Fixed per sensor: both frames of a batch, another run seed, other frame ids.
    assert_eq!(a[..px], a[px..]);
    assert_eq!(a, ideal_dark(&s, 99, 5000));
    // Another physical sensor (serial seed) has another pattern, of the same rms.
    let mut other = s.clone();
    other.detector.serial_seed += 1;
    let b = ideal_dark(&other, 1, 0);
    assert_ne!(a[..px], b[..px]);
    let corr =
        a[..px].iter().zip(&b[..px]).map(|(x, y)| (x - mean) * (y - mean)).sum::<f64>() / (px as f64 * rms * rms);
    assert!(corr.abs() < 0.25, "patterns of two sensors correlate by {corr}");
    // Independent of the gain pattern drawn from the same Philox block.
    let g: Vec<f64> = suncal::render::gain_pattern(&s, false).iter().map(|&v| v as f64).collect();
    let (grms, gmean) = rms_mean(&g);
    let cg = a[..px].iter().zip(&g).map(|(x, y)| (x - mean) * (y - gmean)).sum::<f64>() / (px as f64 * rms * grms);
    assert!(cg.abs() < 0.25, "dark and gain patterns correlate by {cg}");
    // dsnu = 0: every pixel collects dark_e.
    let mut flat = s.clone();
    flat.detector.dsnu = 0.0;
    assert!(ideal_dark(&flat, 1, 0).iter().all(|&e| (e - d.dark_e).abs() < 1e-3 * d.dark_e));
    // --optics-only: no dark charge at all, patterned or not.
    let f = Renderer::new(&s, optics_only(), 1).render_cpu(0, &[dark]);
    assert!(f.ideal.iter().all(|&v| v == 0.0), "optics-only frames carry dark charge");
    assert!(suncal::render::dark_pattern(&s, true).iter().all(|&v| v == 1.0));
}

#[test]
fn noisy_dark_frames_carry_the_dark_pattern() {
    // The counts, not only the ideal frame: the mean of 400 noisy dark frames follows the
    // pattern (per-pixel noise of the mean ~0.12 ADU against a 2 ADU rms pattern).
    let s = Sensor::ss411();
    let k = 400;
    let f = Renderer::new(&s, RenderOptions::default(), 3).render_cpu(0, &vec![[0.0, 0.0, -1.0]; k]);
    let px = s.pixels as usize;
    let mean: Vec<f64> = (0..px).map(|m| (0..k).map(|i| f.counts[i * px + m] as f64).sum::<f64>() / k as f64).collect();
    let want: Vec<f64> = f.ideal[..px].iter().map(|&v| v as f64).collect();
    let (rm, mm) = rms_mean(&mean);
    let (rw, mw) = rms_mean(&want);
    let corr = mean.iter().zip(&want).map(|(x, y)| (x - mm) * (y - mw)).sum::<f64>() / (px as f64 * rm * rw);
    assert!(rw > 1.5, "default DSNU pattern rms {rw} ADU");
    assert!(corr > 0.95, "mean of noisy dark frames correlates with the dark pattern by only {corr}");
}

#[test]
fn dsnu_outside_its_range_is_refused_naming_the_key() {
    for (v, rule) in [("-0.1", ">= 0"), ("1.5", "<= 1"), ("nan", ">= 0")] {
        let text = suncal::sensor::DEFAULT_SENSOR_TOML.replace("dsnu = 0.1 ", &format!("dsnu = {v} "));
        assert!(text.contains(&format!("dsnu = {v} ")), "the default file sets dsnu");
        let e = suncal::sensor::parse_sensor(&text, "s.toml").unwrap_err().to_string();
        assert!(e.starts_with("s.toml: key `detector.dsnu`") && e.contains(rule), "{v}: {e}");
        assert!(!e.contains('\n'));
    }
    let zero = suncal::sensor::DEFAULT_SENSOR_TOML.replace("dsnu = 0.1 ", "dsnu = 0.0 ");
    assert_eq!(suncal::sensor::parse_sensor(&zero, "s.toml").unwrap().detector.dsnu, 0.0);
}
