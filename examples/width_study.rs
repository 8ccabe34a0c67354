//! Peak width across the array from the renderer's geometry (compare thesis Fig 3.2/3.3,
//! Table 3.1): noise-free, direct-light frames for suns along both array axes; each isolated
//! peak fitted with a Gaussian (eq 3.1), beside the thesis' width curve (eq 3.4, Table 3.1).
//! Usage: `cargo run --release --example width_study [width_um] [none|fresnel]` (the second
//! argument sets `[slits] diffraction`).

use suncal::peakfit::fit_gaussian;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;

fn main() {
    let mut sensor = Sensor::ss411();
    if let Some(w) = std::env::args().nth(1).and_then(|a| a.parse::<f64>().ok()) {
        sensor.slits.width = w * 1e-6;
    }
    if let Some(mode) = std::env::args().nth(2) {
        sensor.slits.diffraction = mode;
    }
    let opts = RenderOptions { noise: false, optics_only: true, sample_scale: 1 };
    let r = Renderer::new(&sensor, opts, 0);
    println!("slit width {:.1} um, diffraction {}", sensor.slits.width * 1e6, sensor.slits.diffraction);
    println!("zeta_deg az_deg peak m_geo centroid-m_geo gauss-m_geo sigma_px sigma8_px rms8_px thesis_eq3.4_px");
    for az in [0.0f64, 90.0, 45.0, 225.0] {
        for zi in 0..=14 {
            let zeta = zi as f64 * 5.0;
            let s0 = sun_from_angles(zeta.to_radians(), az.to_radians());
            let Ok(peaks) = sensor.forward(s0) else { continue };
            let f = r.render_cpu(0, &[s0]);
            let frame: Vec<f64> = f.ideal.iter().map(|&v| v as f64).collect();
            let m = peaks.positions();
            for (k, &mk) in m.iter().enumerate() {
                let isolated = m.iter().enumerate().all(|(j, &o)| j == k || (o - mk).abs() > 10.0);
                let c = mk.round() as usize;
                if !isolated || c < 8 || c + 8 >= frame.len() || (mk - 127.5).abs() < 8.0 {
                    continue;
                }
                let (lo, hi) = (c - 4, c + 4);
                let sw: f64 = frame[lo..=hi].iter().sum();
                let cen = (lo..=hi).map(|i| i as f64 * frame[i]).sum::<f64>() / sw;
                let g = fit_gaussian(&frame, lo, hi, false).unwrap();
                // The same fit over +-8 px (the NLSQ window), and the rms width there.
                let g8 = fit_gaussian(&frame, c - 8, c + 8, false).unwrap();
                let w8: f64 = frame[c - 8..=c + 8].iter().sum();
                let m8 = (c - 8..=c + 8).map(|i| i as f64 * frame[i]).sum::<f64>() / w8;
                let rms8 = ((c - 8..=c + 8).map(|i| (i as f64 - m8).powi(2) * frame[i]).sum::<f64>() / w8).sqrt();
                // Eq 3.4 with Table 3.1's parameters.
                let x = g.centre - 120.42;
                let thesis = 1.30e-8 * x.powi(4) + 7.24e-5 * x * x + 0.974;
                println!(
                    "{zeta:5.1} {az:5.0} {} {mk:8.3} {:+.4} {:+.4} {:.3} {:.3} {rms8:.3} {thesis:.3}",
                    suncal::sensor::PEAK_NAMES[k],
                    cen - mk,
                    g.centre - mk,
                    g.sigma,
                    g8.sigma
                );
            }
        }
    }
}
