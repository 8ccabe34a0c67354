//! CPU twin of `shaders/render.wgsl` (the optics stage), written in the shader's shape and in
//! f32 like it: bindings (params, disc, suns, out), one invocation per (frame, pixel).
//!
//! For one direction inside the glass the slit pattern lands on the array plane as translated
//! strips, so a pixel's lit area is computed exactly: the photosensitive rectangle (turned by
//! psi) clipped against each strip's box; x/y strip crossings are counted once
//! (inclusion–exclusion, the mask's openings are a union). The disc is summed over stratified
//! samples, each weighted by its cosine of incidence and Fresnel transmission.

use crate::stages::render::{DiscSample, Frames, OpticsParams, RenderSetup};
use rayon::prelude::*;

/// A direction's contribution: glass slopes `(s_x/s_z, s_y/s_z)` and relative irradiance.
#[derive(Clone, Copy, Debug, Default)]
pub struct Ray {
    pub tx: f32,
    pub ty: f32,
    pub irradiance: f32,
}

/// Unpolarised Fresnel transmission into glass of index `n` at incidence cosine `ci`.
pub fn fresnel_t(ci: f32, n: f32) -> f32 {
    let si2 = 1.0 - ci * ci;
    let ct = (1.0 - si2 / (n * n)).max(0.0).sqrt();
    let rs = (ci - n * ct) / (ci + n * ct);
    let rp = (n * ci - ct) / (n * ci + ct);
    1.0 - 0.5 * (rs * rs + rp * rp)
}

/// One disc sample around the unit sun vector `s`: direction, refraction (eq 2.2), irradiance.
pub fn disc_ray(p: &OpticsParams, s: [f32; 3], d: DiscSample) -> Ray {
    // Tangent basis of s: e1 = z × s normalised (x when s is the boresight), e2 = s × e1.
    let l = (s[0] * s[0] + s[1] * s[1]).sqrt();
    let e1 = if l > 1e-6 { [-s[1] / l, s[0] / l, 0.0] } else { [1.0, 0.0, 0.0] };
    let e2 = [s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]];
    let r = (d.a * d.a + d.b * d.b).sqrt();
    let (c, k) = if r > 0.0 { (r.cos(), r.sin() / r) } else { (1.0, 1.0) };
    let dir = [0, 1, 2].map(|i| s[i] * c + (d.a * e1[i] + d.b * e2[i]) * k);
    if dir[2] <= 0.0 {
        return Ray::default();
    }
    // Snell at this sample's wavelength (the disc table carries the dispersed index).
    let sx = (dir[0] * p.cos_phi + dir[1] * p.sin_phi) / d.n;
    let sy = (-dir[0] * p.sin_phi + dir[1] * p.cos_phi) / d.n;
    let sz = (1.0 - sx * sx - sy * sy).sqrt();
    let irradiance = d.weight * dir[2] * fresnel_t(dir[2], p.n_glass) / p.fresnel_t0;
    Ray { tx: sx / sz, ty: sy / sz, irradiance }
}

/// Area of the convex polygon `poly[..n]` clipped to the box `[x0, x1] × [y0, y1]`
/// (Sutherland–Hodgman against the four edges, then the shoelace formula).
pub fn clip_area(rect: &[[f32; 2]; 4], b: [f32; 4]) -> f32 {
    let mut poly = [[0.0f32; 2]; 8];
    poly[..4].copy_from_slice(rect);
    let mut n = 4;
    for edge in 0..4 {
        let mut out = [[0.0f32; 2]; 8];
        let mut m = 0;
        for i in 0..n {
            let a = poly[i];
            let c = poly[(i + 1) % n];
            let (da, dc) = (edge_dist(a, b, edge), edge_dist(c, b, edge));
            if da >= 0.0 {
                out[m] = a;
                m += 1;
            }
            if (da >= 0.0) != (dc >= 0.0) {
                let t = da / (da - dc);
                out[m] = [a[0] + t * (c[0] - a[0]), a[1] + t * (c[1] - a[1])];
                m += 1;
            }
        }
        poly = out;
        n = m;
        if n == 0 {
            return 0.0;
        }
    }
    let mut twice = 0.0;
    for i in 0..n {
        let (a, c) = (poly[i], poly[(i + 1) % n]);
        twice += a[0] * c[1] - c[0] * a[1];
    }
    0.5 * twice.abs()
}

/// Signed distance inside edge `e` of box `[x0, x1, y0, y1]` (positive = inside).
fn edge_dist(q: [f32; 2], b: [f32; 4], e: usize) -> f32 {
    match e {
        0 => q[0] - b[0],
        1 => b[1] - q[0],
        2 => q[1] - b[2],
        _ => b[3] - q[1],
    }
}

/// Whether box `b` misses the axis-aligned bounds `[cx ± ex, cy ± ey]`.
fn misses(b: [f32; 4], c: [f32; 2], e: [f32; 2]) -> bool {
    b[1] < c[0] - e[0] || b[0] > c[0] + e[0] || b[3] < c[1] - e[1] || b[2] > c[1] + e[1]
}

/// Lit area of one pixel rectangle for one ray, the mask at depth `depth * h` above the array
/// (1: direct light; 3: the ghost that went array → mask underside → array). `rect` is in
/// coordinates relative to the pixel centre `c` (keeps f32 areas accurate), bounds `±e`.
pub fn lit_area(p: &OpticsParams, rect: &[[f32; 2]; 4], c: [f32; 2], e: [f32; 2], ray: Ray, depth: f32) -> f32 {
    let ox = -depth * p.h * ray.tx - c[0];
    let oy = -depth * p.h * ray.ty - c[1];
    let c = [0.0, 0.0];
    let (w, l) = (p.slit_half_width, p.slit_half_length);
    let xs = [-p.d_x, p.d_x].map(|x| [x + ox - w, x + ox + w, oy - l, oy + l]);
    let ys = [-p.d_y, p.d_y].map(|y| [ox - l, ox + l, y + oy - w, y + oy + w]);
    let mut area = 0.0;
    for bx in xs {
        if !misses(bx, c, e) {
            area += clip_area(rect, bx);
        }
    }
    for by in ys {
        if misses(by, c, e) {
            continue;
        }
        area += clip_area(rect, by);
        for bx in xs {
            let both = [bx[0].max(by[0]), bx[1].min(by[1]), bx[2].max(by[2]), bx[3].min(by[3])];
            if both[0] < both[1] && both[2] < both[3] && !misses(both, c, e) {
                area -= clip_area(rect, both);
            }
        }
    }
    area
}

/// Pixel `m`'s active-area centre and responsivity (split array, gaps, warped edge pixels).
pub fn pixel_centre(p: &OpticsParams, m: u32) -> ([f32; 2], f32) {
    let chip2 = m >= p.chip_pixels;
    let mut tau = m as f32 * p.pitch + if chip2 { p.gap_long } else { 0.0 };
    let g = if chip2 { p.gap_trans } else { 0.0 };
    let mut response = 1.0;
    if m + 1 == p.chip_pixels || m == p.chip_pixels {
        tau += if chip2 { p.edge_shift } else { -p.edge_shift };
        response = p.edge_response;
    }
    let c = [p.rho_x + tau * p.cos_psi - g * p.sin_psi, p.rho_y + tau * p.sin_psi + g * p.cos_psi];
    (c, response)
}

/// One invocation: the expected electrons of pixel `m` of frame `f` (direct light, ghost,
/// stray background), before gain pattern, dark charge and noise.
pub fn render_pixel(p: &OpticsParams, disc: &[DiscSample], sun: [f32; 4], m: u32) -> f32 {
    match frame_rays(p, disc, sun) {
        Some((s, rays)) => pixel_from_rays(p, s[2], &rays, m),
        None => 0.0,
    }
}

/// The shader's first phase, shared by a frame's pixels (its workgroup array): the unit sun
/// and one ray per disc sample. `None` for a sun that is not in front of the sensor.
pub fn frame_rays(p: &OpticsParams, disc: &[DiscSample], sun: [f32; 4]) -> Option<([f32; 3], Vec<Ray>)> {
    let n = (sun[0] * sun[0] + sun[1] * sun[1] + sun[2] * sun[2]).sqrt();
    if n.is_nan() || n <= 0.0 || sun[2] <= 0.0 {
        return None;
    }
    let s = [sun[0] / n, sun[1] / n, sun[2] / n];
    Some((s, disc.iter().map(|&d| disc_ray(p, s, d)).collect()))
}

/// The shader's second phase: pixel `m` from the frame's rays (`sz` = the sun's cosine).
pub fn pixel_from_rays(p: &OpticsParams, sz: f32, rays: &[Ray], m: u32) -> f32 {
    let (c, response) = pixel_centre(p, m);
    let (hl, hh) = (p.half_active_length, p.half_active_height);
    let (u, v) = ([p.cos_psi, p.sin_psi], [-p.sin_psi, p.cos_psi]);
    let rect = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
        .map(|(a, b)| [a * hl * u[0] + b * hh * v[0], a * hl * u[1] + b * hh * v[1]]);
    let e = [hl * u[0].abs() + hh * v[0].abs(), hl * u[1].abs() + hh * v[1].abs()];
    let mut lit = 0.0f32;
    for &ray in rays {
        if ray.irradiance == 0.0 {
            continue;
        }
        lit += ray.irradiance * lit_area(p, &rect, c, e, ray, 1.0);
        if p.ghost_gain > 0.0 {
            lit += p.ghost_gain * ray.irradiance * lit_area(p, &rect, c, e, ray, 3.0);
        }
    }
    let area = 4.0 * hl * hh;
    let stray = p.stray_fraction * sz * stray_profile(m, p.pixels);
    p.signal_e * response * (lit / area + stray)
}

/// Smooth stray-light profile over the array (assumption: broad, brightest mid-array).
pub fn stray_profile(m: u32, pixels: u32) -> f32 {
    let x = (m as f32 + 0.5) / pixels as f32 - 0.5;
    0.75 + 0.25 * (std::f32::consts::PI * x).cos()
}

/// The stage over a batch: `out[f * pixels + m]`, rayon over frames.
pub fn render_main(p: &OpticsParams, disc: &[DiscSample], suns: &[[f32; 4]], out: &mut [f32]) {
    let px = p.pixels as usize;
    out.par_chunks_mut(px).zip(suns.par_iter()).for_each(|(frame, &sun)| match frame_rays(p, disc, sun) {
        Some((s, rays)) => {
            for (m, v) in frame.iter_mut().enumerate() {
                *v = pixel_from_rays(p, s[2], &rays, m as u32);
            }
        }
        None => frame.fill(0.0),
    });
}

/// Both render stages on the CPU twins: the optics over a batch, then the detector; the twin of
/// GPU host's `RenderKernel::run`.
pub fn render_frames(setup: &RenderSetup, first_id: u32, suns: &[[f32; 4]]) -> Frames {
    let (o, d) = setup.params(first_id, suns.len());
    let n = suns.len() * o.pixels as usize;
    let mut electrons = vec![0.0f32; n];
    render_main(&o, &setup.disc, suns, &mut electrons);
    let (mut counts, mut ideal) = (vec![0u32; n], vec![0.0f32; n]);
    crate::cpu::detector::detector_main(&d, &setup.gain, &electrons, &mut counts, &mut ideal);
    Frames { counts, ideal }
}

/// The twin of a batched dispatch over several sensors: each part rendered with its own setup
/// and noise ids, the frames in part order (the shader's per-frame block lookup gives each frame
/// exactly what a single-setup batch of its part would).
pub fn render_batch(setups: &[RenderSetup], parts: &[crate::stages::render::BatchPart], suns: &[[f32; 4]]) -> Frames {
    let mut out = Frames { counts: Vec::new(), ideal: Vec::new() };
    let mut at = 0;
    for p in parts {
        let f = render_frames(&setups[p.setup], p.first_id, &suns[at..at + p.frames]);
        out.counts.extend(f.counts);
        out.ideal.extend(f.ideal);
        at += p.frames;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(c: [f32; 2], h: f32, angle: f32) -> [[f32; 2]; 4] {
        let (s, co) = angle.sin_cos();
        [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .map(|(a, b)| [c[0] + h * (a * co - b * s), c[1] + h * (a * s + b * co)])
    }

    #[test]
    fn clip_area_closed_forms() {
        let sq = square([0.0, 0.0], 1.0, 0.0);
        assert!((clip_area(&sq, [-5.0, 5.0, -5.0, 5.0]) - 4.0).abs() < 1e-6);
        assert!((clip_area(&sq, [0.0, 5.0, -5.0, 5.0]) - 2.0).abs() < 1e-6);
        assert_eq!(clip_area(&sq, [2.0, 5.0, -5.0, 5.0]), 0.0);
        // A diamond (square turned 45°) cut at x = 0.5: the cut-off tip is a triangle of area 0.5^2.
        let dia = square([0.0, 0.0], 1.0, std::f32::consts::FRAC_PI_4);
        let tip = (2f32.sqrt() - 0.5).powi(2);
        assert!((clip_area(&dia, [-5.0, 0.5, -5.0, 5.0]) - (4.0 - tip)).abs() < 1e-5);
    }

    #[test]
    fn clipped_area_matches_monte_carlo() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let rect = square([0.1, -0.2], 0.7, rng.random_range(0.0..1.5));
            let b = [
                rng.random_range(-1.0..0.3),
                rng.random_range(0.3..1.0),
                rng.random_range(-1.0..0.0),
                rng.random_range(0.0..1.0),
            ];
            let exact = clip_area(&rect, b);
            // Grid quadrature of the intersection's indicator.
            let n = 600;
            let mut hits = 0;
            for i in 0..n {
                for j in 0..n {
                    let (x, y) = (-1.0 + 2.0 * (i as f32 + 0.5) / n as f32, -1.0 + 2.0 * (j as f32 + 0.5) / n as f32);
                    let inside_rect = (0..4).all(|k| {
                        let (a, c) = (rect[k], rect[(k + 1) % 4]);
                        (c[0] - a[0]) * (y - a[1]) - (c[1] - a[1]) * (x - a[0]) >= 0.0
                    });
                    if inside_rect && x >= b[0] && x <= b[1] && y >= b[2] && y <= b[3] {
                        hits += 1;
                    }
                }
            }
            let quad = hits as f32 * 4.0 / (n * n) as f32;
            assert!((exact - quad).abs() < 0.01, "{exact} vs {quad}");
        }
    }

    #[test]
    fn fresnel_normal_incidence_closed_form() {
        let n = 1.51f32;
        let t0 = 1.0 - ((n - 1.0) / (n + 1.0)).powi(2);
        assert!((fresnel_t(1.0, n) - t0).abs() < 1e-6);
        // Grazing incidence transmits nothing.
        assert!(fresnel_t(1e-4, n) < 1e-3);
    }
}
