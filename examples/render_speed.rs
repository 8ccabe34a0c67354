//! Frames per second of the CPU optics twin (default SS-411, ghost and stray light on, 64 disc ×
//! wavelength samples) on `n` sun vectors spread over the 70 deg field: every pixel clipped
//! against every ray (the renderer before issue 14's culling), the culled renderer, and the culled
//! renderer with `[slits] diffraction = "fresnel"`. Best of 3 after a warm-up, all threads.
//! Usage: `cargo run --release --example render_speed [n]`.

use std::time::Instant;
use suncal::cpu::render::{render_main, render_main_unculled};
use suncal::render::run::Renderer;
use suncal::render::{pack_suns, RenderOptions};
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;

type Optics = fn(&suncal::stages::render::OpticsParams, &[suncal::stages::render::DiscSample], &[[f32; 4]], &mut [f32]);

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(2000);
    let base = Sensor::ss411();
    let cos_fov = base.fov_half_angle().cos();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let suns: Vec<[f64; 3]> = (0..n)
        .map(|i| sun_from_angles((1.0 - (1.0 - cos_fov) * (i as f64 + 0.5) / n as f64).acos(), i as f64 * golden))
        .collect();
    let packed = pack_suns(&suns);
    println!("CPU optics twin, {n} frames, {} threads", rayon::current_num_threads());
    let mut reference = None;
    for (what, diffraction, f) in [
        ("geometric, unculled (before)", "none", render_main_unculled as Optics),
        ("geometric, culled", "none", render_main as Optics),
        ("fresnel, unculled", "fresnel", render_main_unculled as Optics),
        ("fresnel, culled", "fresnel", render_main as Optics),
    ] {
        let mut s = base.clone();
        s.slits.diffraction = diffraction.into();
        let r = Renderer::new(&s, RenderOptions { noise: false, ..RenderOptions::default() }, 1);
        let (o, _) = r.params(0, n);
        let mut out = vec![0.0f32; n * s.pixels as usize];
        f(&o, &r.disc, &packed, &mut out);
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t = Instant::now();
            f(&o, &r.disc, &packed, &mut out);
            best = best.min(t.elapsed().as_secs_f64());
        }
        let rate = n as f64 / best;
        let base_rate = *reference.get_or_insert(rate);
        println!("  {what:<30} {:>9.0} frames/s  ({:.2}x)", rate, rate / base_rate);
    }
}
