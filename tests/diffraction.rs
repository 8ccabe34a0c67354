//! Scalar Fresnel diffraction through the slits (`[slits] diffraction = "fresnel"`) against
//! independent evaluations: the Fresnel integrals against Abramowitz & Stegun's table and a
//! quadrature of their definition; the rendered single-slit pattern at normal incidence against
//! a Fresnel–Kirchhoff integral evaluated here by quadrature and integrated over each pixel on a
//! grid; energy conservation; the strip quadrature's accuracy; the geometric limit lambda → 0.

use suncal::cpu::render::fresnel::{fresnel_integrals, slit_intensity, strip_integral, Footprint, FRESNEL_WINDOW};
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;

fn optics_only() -> RenderOptions {
    RenderOptions { noise: false, optics_only: true, sample_scale: 1 }
}

/// `∫_a^b f` by composite Simpson on `n` (even) intervals.
fn simpson(a: f64, b: f64, n: usize, f: impl Fn(f64) -> f64) -> f64 {
    let h = (b - a) / n as f64;
    let mut s = f(a) + f(b);
    for i in 1..n {
        s += if i % 2 == 1 { 4.0 } else { 2.0 } * f(a + i as f64 * h);
    }
    s * h / 3.0
}

#[test]
fn fresnel_integrals_match_abramowitz_and_stegun() {
    // A&S Table 7.7 (C(x), S(x) with the pi t^2 / 2 argument), 7 decimals.
    let table = [
        (0.5, 0.4923442, 0.0647324),
        (1.0, 0.7798934, 0.4382591),
        (1.5, 0.4452612, 0.6975050),
        (2.0, 0.4882534, 0.3434157),
        (3.0, 0.6057208, 0.4963130),
        (5.0, 0.5636312, 0.4991914),
    ];
    for (x, c, s) in table {
        let (fc, fs) = fresnel_integrals(x);
        assert!((fc - c).abs() < 6e-8 && (fs - s).abs() < 6e-8, "x = {x}: ({fc}, {fs}) vs ({c}, {s})");
    }
}

#[test]
fn fresnel_integrals_match_a_quadrature_of_their_definition() {
    let mut worst = 0.0f64;
    for i in 0..=400 {
        let x = i as f64 * 0.05; // 0 .. 20, both branches of the rational approximation
        let n = 2 * (200 + (x * x * 160.0) as usize);
        let c = simpson(0.0, x, n, |t| (0.5 * std::f64::consts::PI * t * t).cos());
        let s = simpson(0.0, x, n, |t| (0.5 * std::f64::consts::PI * t * t).sin());
        let (fc, fs) = fresnel_integrals(x);
        worst = worst.max((fc - c).abs()).max((fs - s).abs());
    }
    eprintln!("Fresnel integrals on [0, 20] against Simpson quadrature: max |error| {worst:.2e}");
    assert!(worst < 1e-10, "{worst:e}");
}

/// The single-slit pattern from the Fresnel–Kirchhoff integral in the Fresnel approximation,
/// evaluated by quadrature of its complex kernel: `|U|^2` with
/// `U(x) = (i lambda z)^(-1/2) ∫_ql^qr exp(i pi (x - xi)^2 / (lambda z)) d xi`.
fn kirchhoff_intensity(x: f64, ql: f64, qr: f64, lambda_z: f64) -> f64 {
    // Local phase rate grows with |x - xi|: enough Simpson intervals for the fastest fringe.
    let far = (x - ql).abs().max((x - qr).abs());
    let n = 2 * (400 + (far * (qr - ql) / lambda_z * 64.0) as usize);
    let k = std::f64::consts::PI / lambda_z;
    let re = simpson(ql, qr, n, |xi| (k * (x - xi).powi(2)).cos());
    let im = simpson(ql, qr, n, |xi| (k * (x - xi).powi(2)).sin());
    (re * re + im * im) / lambda_z
}

#[test]
fn single_slit_pattern_matches_the_kirchhoff_integral() {
    // 140 um slit, 4 mm of glass, 700 nm / 1.51: Fresnel number ~2.7.
    let (ql, qr, lz): (f64, f64, f64) = (-70e-6, 70e-6, 700e-9 / 1.51 * 4e-3);
    let s = (0.5 * lz).sqrt();
    let mut worst = 0.0f64;
    for i in -200..=200 {
        let x = i as f64 * 2e-6;
        let d = (slit_intensity(x, ql, qr, s) - kirchhoff_intensity(x, ql, qr, lz)).abs();
        worst = worst.max(d);
    }
    eprintln!("single-slit pattern against the Kirchhoff quadrature: max |dI| {worst:.2e} (open beam = 1)");
    assert!(worst < 1e-8, "{worst:e}");
}

/// A sensor whose peaks are far apart (y slits at ±2.5 mm), so that around the x1 peak only the
/// x1 strip's pattern reaches the array; a point source, one wavelength.
fn lone_strip_sensor(diffraction: &str) -> Sensor {
    let mut s = Sensor::ss411();
    s.d_y = 2.5e-3;
    s.source.angular_diameter_deg = 0.0;
    s.source.dispersion = "none".into();
    s.slits.diffraction = diffraction.into();
    s
}

#[test]
fn rendered_pattern_at_normal_incidence_matches_an_independent_pixel_integral() {
    let sensor = lone_strip_sensor("fresnel");
    let r = Renderer::new(&sensor, optics_only(), 0);
    let f = r.render_cpu(0, &[[0.0, 0.0, 1.0]]).ideal;
    let d = r.disc[0];
    let lz = (d.lambda / d.n) as f64 * sensor.h;
    let s = (0.5 * lz).sqrt();
    let (w2, win) = (0.5 * sensor.slits.width, FRESNEL_WINDOW * s);
    let (ql, qr) = (-sensor.d_x - w2, -sensor.d_x + w2);
    // The renderer integrates the pattern over [ql - K s, qr + K s]: the same window here.
    let pattern = |x: f64| if x < ql - win || x > qr + win { 0.0 } else { kirchhoff_intensity(x, ql, qr, lz) };
    // Tabulate on a 0.1 um grid, integrate over each pixel's rectangle on a 240 x 240 grid.
    let (x0, dx) = (ql - win - 1e-6, 0.1e-6);
    let table: Vec<f64> =
        (0..((qr - ql + 2.0 * win + 2e-6) / dx) as usize + 2).map(|i| pattern(x0 + i as f64 * dx)).collect();
    let lookup = |x: f64| {
        let t = (x - x0) / dx;
        if t < 0.0 || t >= (table.len() - 1) as f64 {
            return 0.0;
        }
        let i = t as usize;
        table[i] + (t - i as f64) * (table[i + 1] - table[i])
    };
    let (hl, hh) = (0.5 * sensor.pixel.active_length, 0.5 * sensor.pixel.active_height);
    let (u, v) = sensor.array_axes();
    let to_fraction = sensor.detector.e_per_adu / sensor.detector.signal_e;
    let n = 240;
    let (mut worst, mut peak) = (0.0f64, 0.0f64);
    for m in 92..=128u32 {
        let tau = m as f64 * sensor.pixel_pitch;
        let cx = sensor.rho_x + tau * u[0];
        let mut sum = 0.0;
        for i in 0..n {
            for j in 0..n {
                let a = -hl + (i as f64 + 0.5) * 2.0 * hl / n as f64;
                let b = -hh + (j as f64 + 0.5) * 2.0 * hh / n as f64;
                sum += lookup(cx + a * u[0] + b * v[0]);
            }
        }
        let want = sum / (n * n) as f64;
        let got = f[m as usize] as f64 * to_fraction;
        worst = worst.max((got - want).abs());
        peak = peak.max(want);
    }
    eprintln!("rendered pixels around the x1 peak against the Kirchhoff pixel integral: max |d| {worst:.2e} of a lit pixel (peak {peak:.3})");
    assert!(peak > 0.5, "{peak}");
    assert!(worst < 2e-5, "{worst:e}");
}

#[test]
fn strip_quadrature_is_accurate_over_oblique_footprints() {
    // Against a 40 000-interval Simpson rule of the same integrand, over pixel rectangles turned by
    // 35..55 deg, strips anywhere across them, Fresnel scales 20..110 um (the band's shortest
    // wavelength, 350 nm in glass over 4 mm at normal incidence, gives 21 um).
    let (hl, hh) = (27.75e-6, 31.75e-6);
    let mut worst = 0.0f64;
    for k in 0..60 {
        let psi = (35.0 + (k % 5) as f64 * 5.0).to_radians();
        let s = 20e-6 + (k % 7) as f64 * 15e-6;
        let centre = -150e-6 + (k as f64 * 37.0 % 300.0) * 1e-6;
        let (ql, qr) = (centre - 70e-6, centre + 70e-6);
        for f in [Footprint::x_strip(psi.cos(), psi.sin(), hl, hh), Footprint::y_strip(psi.cos(), psi.sin(), hl, hh)] {
            let got = strip_integral(&f, ql, qr, s, -1.0, 1.0);
            let (e, _) = f.extent();
            let (lo, hi) = ((-e).max(ql - FRESNEL_WINDOW * s), e.min(qr + FRESNEL_WINDOW * s));
            let want = if lo < hi {
                simpson(lo, hi, 40_000, |q| slit_intensity(q, ql, qr, s) * f.chord(q, -1.0, 1.0))
            } else {
                0.0
            };
            worst = worst.max((got - want).abs() / (4.0 * hl * hh));
        }
    }
    eprintln!("8-point Gauss–Legendre strip integral against fine Simpson: max error {worst:.2e} of a pixel's area");
    assert!(worst < 1e-5, "{worst:e}");
}

/// The fraction of a strip's light beyond the window, from the shadow's asymptote: each edge's
/// wave falls as `1 / (2 pi^2 u^2)` away from it, so beyond K scales on one side the near edge
/// leaves `s / (2 pi^2 K)` and the far one `s / (2 pi^2 (K + w / s))`; both sides, over `w`.
fn tails(s: f64, w: f64) -> f64 {
    s / (std::f64::consts::PI.powi(2) * w) * (1.0 / FRESNEL_WINDOW + 1.0 / (FRESNEL_WINDOW + w / s))
}

#[test]
fn a_strip_keeps_its_energy_but_for_the_truncated_tails() {
    // The pattern's energy across the window the renderer integrates, by fine quadrature: the
    // slit's width w less the shadow tails beyond the window ([`tails`]).
    let w = 140e-6;
    for s in [5e-6, 20e-6, 40e-6, 80e-6] {
        let (lo, hi) = (-0.5 * w - FRESNEL_WINDOW * s, 0.5 * w + FRESNEL_WINDOW * s);
        let dif = simpson(lo, hi, 200_000, |q| slit_intensity(q, -0.5 * w, 0.5 * w, s));
        let lost = 1.0 - dif / w;
        let tails = tails(s, w);
        eprintln!("s = {:.0} um: energy lost {lost:.3e}, tails beyond the window {tails:.3e}", s * 1e6);
        assert!((lost - tails).abs() < 0.1 * tails, "s = {s}: lost {lost:e}, tails {tails:e}");
    }
}

#[test]
fn rendered_frames_keep_the_energy_of_the_geometric_ones() {
    // Pixels without dead space tile the band the strips cross, so a frame's sum is the strips'
    // energy: diffraction may only lose the truncated tails.
    let mut sum = [0.0f64; 2];
    let mut lambda_n = 0.0;
    for (i, mode) in ["none", "fresnel"].iter().enumerate() {
        let mut s = lone_strip_sensor(mode);
        s.pixel.active_length = s.pixel_pitch;
        let r = Renderer::new(&s, optics_only(), 0);
        lambda_n = (r.disc[0].lambda / r.disc[0].n) as f64;
        let f = r.render_cpu(0, &[[0.0, 0.0, 1.0]]).ideal;
        sum[i] = f[60..200].iter().map(|&v| v as f64).sum();
    }
    let s = (0.5 * lambda_n * 4e-3).sqrt();
    let tails = tails(s, 140e-6);
    let lost = 1.0 - sum[1] / sum[0];
    eprintln!("frame energy lost to diffraction {lost:.3e} (tails beyond the window {tails:.3e})");
    assert!(lost > 0.0 && (lost - tails).abs() < 0.15 * tails, "lost {lost:e}, tails {tails:e}");
}

#[test]
fn frames_approach_the_geometric_ones_as_the_wavelength_vanishes() {
    // Default sensor (disc, dispersion, ghost, stray light), a spread of sun directions; the
    // sample wavelengths scaled down: the frames converge on the `"none"` frames as sqrt(lambda).
    let geo = Renderer::new(&Sensor::ss411(), RenderOptions { noise: false, ..RenderOptions::default() }, 0);
    let mut fresnel = Sensor::ss411();
    fresnel.slits.diffraction = "fresnel".into();
    let suns: Vec<[f64; 3]> =
        (0..12).map(|k| sun_from_angles((k as f64 * 5.5).to_radians(), (k as f64 * 47.0).to_radians())).collect();
    let g = geo.render_cpu(0, &suns).ideal;
    let full = ((1u32 << fresnel.detector.adc_bits) - 1) as f64;
    let mut last = f64::INFINITY;
    for scale in [1.0f32, 1e-2, 1e-4, 1e-8] {
        let mut r = Renderer::new(&fresnel, RenderOptions { noise: false, ..RenderOptions::default() }, 0);
        for d in &mut r.disc {
            d.lambda *= scale;
        }
        let f = r.render_cpu(0, &suns).ideal;
        let worst = f.iter().zip(&g).map(|(a, b)| (*a as f64 - *b as f64).abs() / full).fold(0.0, f64::max);
        eprintln!("wavelengths x {scale:e}: max |fresnel - none| = {worst:.3e} of full scale");
        assert!(worst < last, "no convergence at scale {scale}");
        last = worst;
    }
    // The edge ripple a quadrature node sees falls as s / distance, s as sqrt(lambda).
    assert!(last < 1e-4, "{last:e}");
}

#[test]
fn diffraction_key_is_checked() {
    let text = suncal::sensor::DEFAULT_SENSOR_TOML.replace("diffraction = \"none\"", "diffraction = \"fraunhofer\"");
    let e = suncal::sensor::parse_sensor(&text, "s.toml").unwrap_err().to_string();
    assert!(e.contains("slits.diffraction") && e.contains("fresnel"), "{e}");
    let text = suncal::sensor::DEFAULT_SENSOR_TOML.replace("diffraction = \"none\"", "diffraction = \"fresnel\"");
    assert_eq!(suncal::sensor::parse_sensor(&text, "s.toml").unwrap().slits.diffraction, "fresnel");
}
