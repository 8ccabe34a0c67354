//! CPU twin of `shaders/render.wgsl` (the optics stage), written in the shader's shape and in
//! f32 like it: bindings (params, disc, suns, out), one invocation per (frame, pixel).
//!
//! For one direction inside the glass the slit pattern lands on the array plane as translated
//! strips, so a pixel's lit area is computed exactly: the photosensitive rectangle (turned by
//! psi) clipped against each strip's box; x/y strip crossings are counted once
//! (inclusion–exclusion, the mask's openings are a union). The disc is summed over stratified
//! samples, each weighted by its cosine of incidence and Fresnel transmission.
//!
//! Two departures from the shader's shape: with `diffraction = "fresnel"` each strip's box
//! becomes its Fresnel single-slit pattern integrated over the pixel ([`fresnel`], in f64: the
//! reference the f32 shader is held to), and [`render_main`] skips the pixels that no strip of
//! the frame can reach ([`frame_reach`]), so its cost follows the lit pixels (issue 14) while
//! its frames stay bit-identical to [`render_main_unculled`]'s.

use crate::cpu::simd::{F32x8, LANES};
use crate::stages::render::{DiscSample, Frames, OpticsParams, RenderSetup, DIFFRACTION_FRESNEL};
use rayon::prelude::*;

pub mod fresnel;
pub mod lanes;

/// A direction's contribution: glass slopes `(s_x/s_z, s_y/s_z)`, relative irradiance and the
/// wavelength in the glass `lambda / n` \[m\] (diffraction).
#[derive(Clone, Copy, Debug, Default)]
pub struct Ray {
    pub tx: f32,
    pub ty: f32,
    pub irradiance: f32,
    pub lambda_glass: f32,
}

/// Unpolarised Fresnel transmission into glass of index `n` at incidence cosine `ci`.
pub fn fresnel_t(ci: f32, n: f32) -> f32 {
    let si2 = 1.0 - ci * ci;
    let ct = (1.0 - si2 / (n * n)).max(0.0).sqrt();
    let rs = (ci - n * ct) / (ci + n * ct);
    let rp = (n * ci - ct) / (n * ci + ct);
    1.0 - 0.5 * (rs * rs + rp * rp)
}

/// The rotation of a disc sample off the sun's centre, `(cos r, sin r / r)` at its angular
/// radius `r`: the same for every frame, so [`render_main`] computes it once per batch.
#[inline(always)]
pub fn disc_turn(d: DiscSample) -> (f32, f32) {
    let r = (d.a * d.a + d.b * d.b).sqrt();
    if r > 0.0 {
        (r.cos(), r.sin() / r)
    } else {
        (1.0, 1.0)
    }
}

/// One disc sample around the unit sun vector `s`, given its [`disc_turn`]: direction,
/// refraction (eq 2.2), irradiance.
#[inline(always)]
pub fn disc_ray(p: &OpticsParams, s: [f32; 3], d: DiscSample, (c, k): (f32, f32)) -> Ray {
    // Tangent basis of s: e1 = z × s normalised (x when s is the boresight), e2 = s × e1.
    let l = (s[0] * s[0] + s[1] * s[1]).sqrt();
    let e1 = if l > 1e-6 { [-s[1] / l, s[0] / l, 0.0] } else { [1.0, 0.0, 0.0] };
    let e2 = [s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]];
    let dir = [0, 1, 2].map(|i| s[i] * c + (d.a * e1[i] + d.b * e2[i]) * k);
    if dir[2] <= 0.0 {
        return Ray::default();
    }
    // Snell at this sample's wavelength (the disc table carries the dispersed index).
    let sx = (dir[0] * p.cos_phi + dir[1] * p.sin_phi) / d.n;
    let sy = (-dir[0] * p.sin_phi + dir[1] * p.cos_phi) / d.n;
    let sz = (1.0 - sx * sx - sy * sy).sqrt();
    let irradiance = d.weight * dir[2] * fresnel_t(dir[2], p.n_glass) / p.fresnel_t0;
    Ray { tx: sx / sz, ty: sy / sz, irradiance, lambda_glass: d.lambda / d.n }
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
            let c = poly[next(i, n)];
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
        let (a, c) = (poly[i], poly[next(i, n)]);
        twice += a[0] * c[1] - c[0] * a[1];
    }
    0.5 * twice.abs()
}

/// The vertex after `i` of a polygon of `n`: `(i + 1) % n` without the division (a few tens of
/// cycles each, and the clipping's inner loop takes one per vertex and edge).
#[inline(always)]
fn next(i: usize, n: usize) -> usize {
    if i + 1 == n {
        0
    } else {
        i + 1
    }
}

/// Area of the pixel rectangle (relative to its centre, bounds `±e`) inside box `b`. A box that
/// spans the pixel's whole extent across one axis is a slab along the other, and its area is the
/// rectangle's area times the slab's share of the rectangle's projection on that axis, a closed
/// form ([`slab_share`]); this is every x strip whose ends lie beyond the pixel, and likewise
/// for y, so the clipping of [`clip_area`] is left to boxes that end inside the pixel (the strip
/// ends and the x/y crossings).
#[inline(never)]
pub fn box_area(p: &OpticsParams, rect: &[[f32; 2]; 4], b: [f32; 4], e: [f32; 2]) -> f32 {
    let (hl, hh) = (p.half_active_length, p.half_active_height);
    let area = 4.0 * hl * hh;
    if b[2] <= -e[1] && b[3] >= e[1] {
        return area * slab_share(b[0], b[1], hl * p.cos_psi, hh * p.sin_psi);
    }
    if b[0] <= -e[0] && b[1] >= e[0] {
        return area * slab_share(b[2], b[3], hl * p.sin_psi, hh * p.cos_psi);
    }
    clip_area(rect, b)
}

/// Share of a centred rectangle's area between `t0 <= t1` along an axis on which its sides
/// project to half-widths `a` and `b`: the projection's density is the trapezoid of the sum of
/// two uniforms on `[-a, a]` and `[-b, b]`. Differences of one-sided tails (no cancellation
/// near 1 for a slab beside the centre).
pub fn slab_share(t0: f32, t1: f32, a: f32, b: f32) -> f32 {
    let (hi, lo) = if a >= b { (a, b) } else { (b, a) };
    // Share beyond `t >= 0` on one side.
    let tail = |t: f32| {
        if t >= hi + lo {
            0.0
        } else if t >= hi - lo {
            let r = hi + lo - t;
            r * r / (8.0 * hi * lo)
        } else {
            0.5 - t / (2.0 * hi)
        }
    };
    let share = if t0 >= 0.0 {
        tail(t0) - tail(t1)
    } else if t1 <= 0.0 {
        tail(-t1) - tail(-t0)
    } else {
        1.0 - tail(-t0) - tail(t1)
    };
    share.max(0.0)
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
/// With diffraction, [`lit_area_fresnel`].
pub fn lit_area(p: &OpticsParams, rect: &[[f32; 2]; 4], c: [f32; 2], e: [f32; 2], ray: Ray, depth: f32) -> f32 {
    if p.diffraction == DIFFRACTION_FRESNEL {
        return lit_area_fresnel(p, c, e, ray, depth);
    }
    let ox = -depth * p.h * ray.tx - c[0];
    let oy = -depth * p.h * ray.ty - c[1];
    let c = [0.0, 0.0];
    let (w, l) = (p.slit_half_width, p.slit_half_length);
    let xs = [-p.d_x, p.d_x].map(|x| [x + ox - w, x + ox + w, oy - l, oy + l]);
    let ys = [-p.d_y, p.d_y].map(|y| [ox - l, ox + l, y + oy - w, y + oy + w]);
    let mut area = 0.0;
    for bx in xs {
        if !misses(bx, c, e) {
            area += box_area(p, rect, bx, e);
        }
    }
    for by in ys {
        if misses(by, c, e) {
            continue;
        }
        area += box_area(p, rect, by, e);
        for bx in xs {
            let both = [bx[0].max(by[0]), bx[1].min(by[1]), bx[2].max(by[2]), bx[3].min(by[3])];
            if both[0] < both[1] && both[2] < both[3] && !misses(both, c, e) {
                area -= box_area(p, rect, both, e);
            }
        }
    }
    area
}

/// Path length of a ray from the mask to the array at `depth` (`depth h / cos(theta_r)`) [m].
fn path_length(p: &OpticsParams, ray: Ray, depth: f32) -> f64 {
    let (tx, ty) = (ray.tx as f64, ray.ty as f64);
    depth as f64 * p.h as f64 * (1.0 + tx * tx + ty * ty).sqrt()
}

/// The Fresnel scales of a ray's x strips and y strips at `depth` (slopes across each).
fn strip_scales(p: &OpticsParams, ray: Ray, depth: f32) -> (f64, f64) {
    let (path, lg) = (path_length(p, ray, depth), ray.lambda_glass as f64);
    (fresnel::fresnel_scale(lg, path, ray.tx as f64), fresnel::fresnel_scale(lg, path, ray.ty as f64))
}

/// [`lit_area`] with scalar Fresnel diffraction (in f64): each strip's single-slit pattern
/// across it ([`fresnel::slit_intensity`]) integrated over the pixel's chords
/// ([`fresnel::strip_integral`]) instead of the clipped box. Where an x and a y strip cross, the
/// opening is counted once by subtracting `(I_x 1_y + 1_x I_y) / 2` (each strip's pattern over
/// the other's geometric extent): it keeps the union's energy exactly (`w_x w_y`), stays
/// non-negative, and is the geometric crossing as lambda → 0. Same order of terms as the boxes.
pub fn lit_area_fresnel(p: &OpticsParams, c: [f32; 2], e: [f32; 2], ray: Ray, depth: f32) -> f32 {
    use fresnel::{strip_integral, Footprint, FRESNEL_WINDOW};
    let ox = -depth * p.h * ray.tx - c[0];
    let oy = -depth * p.h * ray.ty - c[1];
    let (w, l) = (p.slit_half_width, p.slit_half_length);
    let xs = [-p.d_x, p.d_x].map(|x| [x + ox - w, x + ox + w, oy - l, oy + l].map(|v| v as f64));
    let ys = [-p.d_y, p.d_y].map(|y| [ox - l, ox + l, y + oy - w, y + oy + w].map(|v| v as f64));
    let (sx, sy) = strip_scales(p, ray, depth);
    let (cp, sp) = (p.cos_psi as f64, p.sin_psi as f64);
    let (hl, hh) = (p.half_active_length as f64, p.half_active_height as f64);
    let (fx, fy) = (Footprint::x_strip(cp, sp, hl, hh), Footprint::y_strip(cp, sp, hl, hh));
    let (ex, ey) = (e[0] as f64, e[1] as f64);
    // Whether the pixel bounds meet box b widened across by (wx, wy).
    let meets =
        |b: [f64; 4], wx: f64, wy: f64| !(b[1] + wx < -ex || b[0] - wx > ex || b[3] + wy < -ey || b[2] - wy > ey);
    let (wx, wy) = (FRESNEL_WINDOW * sx, FRESNEL_WINDOW * sy);
    let mut area = 0.0f64;
    for bx in xs {
        if meets(bx, wx, 0.0) {
            area += strip_integral(&fx, bx[0], bx[1], sx, bx[2], bx[3]);
        }
    }
    for by in ys {
        if meets(by, 0.0, wy) {
            // The y strip's across axis is y, its along axis x.
            area += strip_integral(&fy, by[2], by[3], sy, by[0], by[1]);
        }
        for bx in xs {
            let both = [bx[0].max(by[0]), bx[1].min(by[1]), bx[2].max(by[2]), bx[3].min(by[3])];
            if !(both[0] < both[1] && both[2] < both[3]) {
                continue;
            }
            let mut cross = 0.0;
            if meets(both, wx, 0.0) {
                cross += strip_integral(&fx, bx[0], bx[1], sx, both[2], both[3]);
            }
            if meets(both, 0.0, wy) {
                cross += strip_integral(&fy, by[2], by[3], sy, both[0], both[1]);
            }
            area -= 0.5 * cross;
        }
    }
    area as f32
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
    let turns: Vec<_> = disc.iter().map(|&d| disc_turn(d)).collect();
    frame_rays_turned(p, disc, &turns, sun)
}

/// [`frame_rays`] given each disc sample's [`disc_turn`].
fn frame_rays_turned(
    p: &OpticsParams,
    disc: &[DiscSample],
    turns: &[(f32, f32)],
    sun: [f32; 4],
) -> Option<([f32; 3], Vec<Ray>)> {
    let s = unit_sun(sun)?;
    Some((s, disc.iter().zip(turns).map(|(&d, &t)| disc_ray(p, s, d, t)).collect()))
}

/// The frame's sun vector normalised; `None` (a dark frame) for a zero or NaN vector or a sun
/// at or behind the mask's plane.
fn unit_sun(sun: [f32; 4]) -> Option<[f32; 3]> {
    let n = (sun[0] * sun[0] + sun[1] * sun[1] + sun[2] * sun[2]).sqrt();
    if n.is_nan() || n <= 0.0 || sun[2] <= 0.0 {
        return None;
    }
    Some([sun[0] / n, sun[1] / n, sun[2] / n])
}

/// The shader's second phase: pixel `m` from the frame's rays (`sz` = the sun's cosine). Every
/// pixel is tested against every ray's strips: the reference that [`pixel_from_rays_culled`]
/// (what [`render_main`] runs) is held to, bit for bit.
pub fn pixel_from_rays(p: &OpticsParams, sz: f32, rays: &[Ray], m: u32) -> f32 {
    let (c, response) = pixel_centre(p, m);
    let (rect, e) = pixel_rect(p);
    pixel_value(p, sz, m, response, lit_sum(p, &rect, c, e, rays))
}

/// [`pixel_from_rays`] for a pixel that `reach` (the frame's [`frame_reach`]) may rule out: a
/// pixel beyond every strip the frame's rays can cast is not clipped at all. Its lit sum is then
/// the same `0.0` that the full loop adds up (every box misses), so the frame is bit-identical.
pub fn pixel_from_rays_culled(p: &OpticsParams, sz: f32, rays: &[Ray], reach: &Reach, m: u32) -> f32 {
    let (c, response) = pixel_centre(p, m);
    let (rect, e) = pixel_rect(p);
    let lit = if reach.touches(c, e) { lit_sum(p, &rect, c, e, rays) } else { 0.0 };
    pixel_value(p, sz, m, response, lit)
}

/// The pixel rectangle relative to its centre (turned by psi) and its axis-aligned half extents.
fn pixel_rect(p: &OpticsParams) -> ([[f32; 2]; 4], [f32; 2]) {
    let (hl, hh) = (p.half_active_length, p.half_active_height);
    let (u, v) = ([p.cos_psi, p.sin_psi], [-p.sin_psi, p.cos_psi]);
    let rect = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
        .map(|(a, b)| [a * hl * u[0] + b * hh * v[0], a * hl * u[1] + b * hh * v[1]]);
    let e = [hl * u[0].abs() + hh * v[0].abs(), hl * u[1].abs() + hh * v[1].abs()];
    (rect, e)
}

/// Every ray's lit area of one pixel, direct then ghost, weighted by irradiance.
fn lit_sum(p: &OpticsParams, rect: &[[f32; 2]; 4], c: [f32; 2], e: [f32; 2], rays: &[Ray]) -> f32 {
    let mut lit = 0.0f32;
    for &ray in rays {
        if ray.irradiance == 0.0 {
            continue;
        }
        lit += ray.irradiance * lit_area(p, rect, c, e, ray, 1.0);
        if p.ghost_gain > 0.0 {
            lit += p.ghost_gain * ray.irradiance * lit_area(p, rect, c, e, ray, 3.0);
        }
    }
    lit
}

/// Expected electrons of pixel `m` from its lit sum: direct and ghost light over the active
/// area, plus the stray background.
fn pixel_value(p: &OpticsParams, sz: f32, m: u32, response: f32, lit: f32) -> f32 {
    electrons(p, sz, response, stray_profile(m, p.pixels), lit)
}

/// [`pixel_value`] given the pixel's stray profile value.
#[inline(always)]
fn electrons(p: &OpticsParams, sz: f32, response: f32, profile: f32, lit: f32) -> f32 {
    let area = 4.0 * p.half_active_length * p.half_active_height;
    let stray = p.stray_fraction * sz * profile;
    p.signal_e * response * (lit / area + stray)
}

/// What every frame of a batch (one [`OpticsParams`]) shares per pixel, computed once: the
/// centre and the bounds `c ± e` that [`Reach`] tests, the edge response, the stray profile (a
/// cosine per pixel, once per batch instead of per frame), and the pixel rectangle. The same
/// values [`pixel_centre`], `pixel_rect` and [`stray_profile`] give, so the same frames.
#[derive(Debug, Clone)]
pub struct PixelTable {
    centre: Vec<[f32; 2]>,
    response: Vec<f32>,
    profile: Vec<f32>,
    /// `c - e` and `c + e` per axis, for eight pixels at a time.
    lo: [Vec<f32>; 2],
    hi: [Vec<f32>; 2],
    rect: [[f32; 2]; 4],
    e: [f32; 2],
}

impl PixelTable {
    /// The table of `p`'s array.
    pub fn new(p: &OpticsParams) -> PixelTable {
        let (rect, e) = pixel_rect(p);
        let (centre, response): (Vec<_>, Vec<_>) = (0..p.pixels).map(|m| pixel_centre(p, m)).unzip();
        PixelTable {
            lo: [0, 1].map(|i| centre.iter().map(|c| c[i] - e[i]).collect()),
            hi: [0, 1].map(|i| centre.iter().map(|c| c[i] + e[i]).collect()),
            profile: (0..p.pixels).map(|m| stray_profile(m, p.pixels)).collect(),
            centre,
            response,
            rect,
            e,
        }
    }

    /// Pixel `m`'s electrons from its lit sum ([`pixel_value`]).
    #[inline(always)]
    fn value(&self, p: &OpticsParams, sz: f32, m: usize, lit: f32) -> f32 {
        electrons(p, sz, self.response[m], self.profile[m], lit)
    }
}

/// Rounding margin of [`Reach`] \[m\]: the boxes of [`lit_area`] are formed relative to each pixel
/// centre in f32, the reach in absolute coordinates; their edges differ by a few ulp of the array
/// coordinates (~1e-9 m at centimetres), far inside this 1 um.
pub const REACH_MARGIN: f32 = 1e-6;

/// Where a frame's light can land: per depth (direct, ghost) and strip, the union over the
/// frame's lit rays of the strip's box in array coordinates, widened by [`REACH_MARGIN`] (and,
/// with diffraction, by the widest ray's window beyond the geometric edges). A pixel whose
/// bounds miss every box gets no light from any ray: the renderer skips it (issue 14).
#[derive(Clone, Copy, Debug)]
pub struct Reach {
    boxes: [[f32; 4]; 8],
    n: usize,
}

impl Reach {
    /// Whether the pixel bounds `c ± e` meet any box.
    pub fn touches(&self, c: [f32; 2], e: [f32; 2]) -> bool {
        self.strips_by_depth(c, e) != [0; 2]
    }

    /// The strips whose boxes the pixel bounds meet at each depth, `[direct, ghost]`, as bit
    /// masks (bits 0, 1: the x strips at `-d_x`, `+d_x`; bits 2, 3: the y strips at `-d_y`, `+d_y`;
    /// no ghost bits without a ghost). A strip (or a depth) the pixel misses adds exactly nothing
    /// to its lit sum.
    pub fn strips_by_depth(&self, c: [f32; 2], e: [f32; 2]) -> [u8; 2] {
        let mut bits = [0u8; 2];
        for (k, &b) in self.boxes[..self.n].iter().enumerate() {
            bits[k / 4] |= u8::from(!misses(b, c, e)) << (k % 4);
        }
        bits
    }

    /// [`Reach::strips_by_depth`] of the eight pixels `m0..m0 + 8` of `t`, the box tests in
    /// lanes over the pixels (the same comparisons of the same bounds); inlined into the lanes'
    /// frame clone.
    #[inline(always)]
    fn strips_of_eight(&self, t: &PixelTable, m0: usize) -> [[u8; 2]; LANES] {
        let ld = |v: &[f32]| F32x8::from_fn(|l| v[m0 + l]);
        let (lo, hi) = ([ld(&t.lo[0]), ld(&t.lo[1])], [ld(&t.hi[0]), ld(&t.hi[1])]);
        let mut out = [[0u8; 2]; LANES];
        for (k, b) in self.boxes[..self.n].iter().enumerate() {
            let miss = lo[0].cmp_gt(b[1]) | hi[0].cmp_lt(b[0]) | lo[1].cmp_gt(b[3]) | hi[1].cmp_lt(b[2]);
            let mut hit = !miss.bitmask() & 0xff;
            while hit != 0 {
                out[hit.trailing_zeros() as usize][k / 4] |= 1 << (k % 4);
                hit &= hit - 1;
            }
        }
        out
    }
}

/// The frame's [`Reach`] from its rays (the rays `lit_sum` would integrate).
pub fn frame_reach(p: &OpticsParams, rays: &[Ray]) -> Reach {
    let depths = reach_depths(p);
    if p.diffraction != DIFFRACTION_FRESNEL {
        return geometric_reach(p, rays, depths);
    }
    ray_reach(p, rays, depths)
}

/// The depths a frame's light lands from, in glass thicknesses: direct, and the ghost's third
/// pass when the sensor has a ghost.
fn reach_depths(p: &OpticsParams) -> &'static [f32] {
    if p.ghost_gain > 0.0 {
        &[1.0, 3.0]
    } else {
        &[1.0]
    }
}

/// [`frame_reach`] ray by ray: each lit ray's strip boxes (widened by its diffraction window)
/// added to the union.
fn ray_reach(p: &OpticsParams, rays: &[Ray], depths: &[f32]) -> Reach {
    let empty = [f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY];
    let mut boxes = [empty; 8];
    let (w, l, g) = (p.slit_half_width, p.slit_half_length, REACH_MARGIN);
    for &ray in rays.iter().filter(|r| r.irradiance != 0.0) {
        for (k, &depth) in depths.iter().enumerate() {
            let (ox, oy) = (-depth * p.h * ray.tx, -depth * p.h * ray.ty);
            let (tx, ty) = strip_windows(p, ray, depth);
            let strips = [
                [-p.d_x + ox - w - tx, -p.d_x + ox + w + tx, oy - l, oy + l],
                [p.d_x + ox - w - tx, p.d_x + ox + w + tx, oy - l, oy + l],
                [ox - l, ox + l, -p.d_y + oy - w - ty, -p.d_y + oy + w + ty],
                [ox - l, ox + l, p.d_y + oy - w - ty, p.d_y + oy + w + ty],
            ];
            for (j, s) in strips.iter().enumerate() {
                let b = &mut boxes[4 * k + j];
                *b = [b[0].min(s[0] - g), b[1].max(s[1] + g), b[2].min(s[2] - g), b[3].max(s[3] + g)];
            }
        }
    }
    Reach { boxes, n: 4 * depths.len() }
}

/// [`frame_reach`] without diffraction, from the extreme slopes of the lit rays. Every box
/// edge is a chain of roundings monotone in one slope (`ox = -depth h tx`, then constants added),
/// so its extreme over the rays is the chain at the extreme slope: the union the per-ray loop
/// builds, bit for bit, for four products per depth instead of a box per ray.
fn geometric_reach(p: &OpticsParams, rays: &[Ray], depths: &[f32]) -> Reach {
    let mut range = SlopeRange::EMPTY;
    for r in rays.iter().filter(|r| r.irradiance != 0.0) {
        range.add(r.tx, r.ty);
    }
    reach_of_slopes(p, range, depths)
}

/// The extreme slopes `[min, max]` of `tx` and `ty` over a frame's lit rays, added in ray order.
#[derive(Clone, Copy, Debug)]
struct SlopeRange {
    tx: [f32; 2],
    ty: [f32; 2],
}

impl SlopeRange {
    const EMPTY: SlopeRange =
        SlopeRange { tx: [f32::INFINITY, f32::NEG_INFINITY], ty: [f32::INFINITY, f32::NEG_INFINITY] };

    /// One lit ray's slopes. `min`/`max` skip NaN as the per-ray loop's box updates do.
    #[inline(always)]
    fn add(&mut self, tx: f32, ty: f32) {
        (self.tx, self.ty) = ([self.tx[0].min(tx), self.tx[1].max(tx)], [self.ty[0].min(ty), self.ty[1].max(ty)]);
    }
}

/// [`geometric_reach`] from the lit rays' extreme slopes.
#[inline(always)]
fn reach_of_slopes(p: &OpticsParams, range: SlopeRange, depths: &[f32]) -> Reach {
    let (w, l, g) = (p.slit_half_width, p.slit_half_length, REACH_MARGIN);
    let mut boxes = [[f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY]; 8];
    // A slope with no number at all leaves its coordinates of the boxes empty, as the per-ray
    // loop does.
    let (tx, ty) = (range.tx, range.ty);
    for (k, &depth) in depths.iter().enumerate() {
        // Both ends of each offset range, whatever the sign of `-depth h`.
        let span = |t: [f32; 2]| {
            if !(t[0] <= t[1]) {
                return [f32::INFINITY, f32::NEG_INFINITY];
            }
            let (a, b) = (-depth * p.h * t[0], -depth * p.h * t[1]);
            [a.min(b), a.max(b)]
        };
        let (ox, oy) = (span(tx), span(ty));
        // The `∓ 0.0` are the loop's zero diffraction windows, kept so each edge is its rounding
        // chain (`+ 0.0` turns a -0 into +0, as there).
        let x_strip = |d: f32| [d + ox[0] - w - 0.0 - g, d + ox[1] + w + 0.0 + g, oy[0] - l - g, oy[1] + l + g];
        let y_strip = |d: f32| [ox[0] - l - g, ox[1] + l + g, d + oy[0] - w - 0.0 - g, d + oy[1] + w + 0.0 + g];
        boxes[4 * k..4 * k + 4].copy_from_slice(&[x_strip(-p.d_x), x_strip(p.d_x), y_strip(-p.d_y), y_strip(p.d_y)]);
    }
    Reach { boxes, n: 4 * depths.len() }
}

/// How far beyond its geometric edges a ray's x and y strips can light the array at `depth`
/// (0 without diffraction; the window of [`fresnel::strip_integral`] with it).
fn strip_windows(p: &OpticsParams, ray: Ray, depth: f32) -> (f32, f32) {
    if p.diffraction != DIFFRACTION_FRESNEL {
        return (0.0, 0.0);
    }
    let (sx, sy) = strip_scales(p, ray, depth);
    ((fresnel::FRESNEL_WINDOW * sx) as f32, (fresnel::FRESNEL_WINDOW * sy) as f32)
}

/// Smooth stray-light profile over the array (assumption: broad, brightest mid-array).
pub fn stray_profile(m: u32, pixels: u32) -> f32 {
    let x = (m as f32 + 0.5) / pixels as f32 - 0.5;
    0.75 + 0.25 * (std::f32::consts::PI * x).cos()
}

/// The stage over a batch: `out[f * pixels + m]`, rayon over frames.
pub fn render_main(p: &OpticsParams, disc: &[DiscSample], suns: &[[f32; 4]], out: &mut [f32]) {
    let px = p.pixels as usize;
    let table = PixelTable::new(p);
    let turns: Vec<_> = disc.iter().map(|&d| disc_turn(d)).collect();
    if p.diffraction != DIFFRACTION_FRESNEL {
        // Geometric optics: rays, reach and pixels in lanes (the same frames bit for bit).
        let isa = crate::cpu::simd::Isa::current();
        out.par_chunks_mut(px).zip(suns.par_iter()).for_each_init(lanes::RayLanes::default, |rays, (frame, &sun)| {
            match unit_sun(sun) {
                Some(s) => lanes::frame_on(isa, p, s, disc, &turns, &table, rays, frame),
                None => frame.fill(0.0),
            }
        });
        return;
    }
    out.par_chunks_mut(px).zip(suns.par_iter()).for_each(|(frame, &sun)| {
        match frame_rays_turned(p, disc, &turns, sun) {
            Some((s, rays)) => {
                let reach = frame_reach(p, &rays);
                for (m, v) in frame.iter_mut().enumerate() {
                    *v = pixel_from_rays_culled(p, s[2], &rays, &reach, m as u32);
                }
            }
            None => frame.fill(0.0),
        }
    });
}

/// [`render_main`] without culling: every pixel through [`pixel_from_rays`] (the reference the
/// culled renderer is tested against, and the "before" of its benchmark).
pub fn render_main_unculled(p: &OpticsParams, disc: &[DiscSample], suns: &[[f32; 4]], out: &mut [f32]) {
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
    let (d, electrons) = optics_stage(setup, first_id, suns);
    let (mut counts, mut ideal) = (vec![0u32; electrons.len()], vec![0.0f32; electrons.len()]);
    crate::cpu::detector::detector_main(&d, &setup.gain, &electrons, &mut counts, &mut ideal);
    Frames { counts, ideal }
}

/// [`render_frames`]' ideal frames alone (the same bits), without the noisy counts' draws.
pub fn render_ideal(setup: &RenderSetup, first_id: u32, suns: &[[f32; 4]]) -> Vec<f32> {
    let (d, electrons) = optics_stage(setup, first_id, suns);
    let mut ideal = vec![0.0f32; electrons.len()];
    crate::cpu::detector::ideal_main(&d, &setup.gain, &electrons, &mut ideal);
    ideal
}

/// The optics stage of a batch (its electrons per pixel) and the detector stage's parameters.
fn optics_stage(
    setup: &RenderSetup,
    first_id: u32,
    suns: &[[f32; 4]],
) -> (crate::stages::detector::DetectorParams, Vec<f32>) {
    let (o, d) = setup.params(first_id, suns.len());
    let mut electrons = vec![0.0f32; suns.len() * o.pixels as usize];
    render_main(&o, &setup.disc, suns, &mut electrons);
    (d, electrons)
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

    /// The slab closed form against Sutherland–Hodgman on boxes that span the pixel across one
    /// axis, for pixels turned by any psi and of any aspect; and boxes that do not span it go
    /// to the clip unchanged.
    #[test]
    fn slab_area_equals_the_clipped_area() {
        use bytemuck::Zeroable;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut p = OpticsParams::zeroed();
        let mut slabs = 0;
        for case in 0..4000 {
            let psi: f32 = rng.random_range(0.01..1.56);
            (p.cos_psi, p.sin_psi) = (psi.cos(), psi.sin());
            p.half_active_length = rng.random_range(1e-6..2e-5);
            p.half_active_height = p.half_active_length * rng.random_range(0.05..20.0);
            let (rect, e) = pixel_rect(&p);
            let area = 4.0 * p.half_active_length * p.half_active_height;
            let (t0, t1) = (rng.random_range(-1.3..1.3), rng.random_range(-1.3..1.3));
            let (lo, hi) = (f32::min(t0, t1), f32::max(t0, t1));
            // About a fifth of the boxes end inside the pixel and take the clip.
            let far = rng.random_range(0.6..2.5);
            let b = if case % 2 == 0 {
                [lo * e[0], hi * e[0], -far * e[1], 2.0 * e[1]]
            } else {
                [-2.0 * e[0], far * e[0], lo * e[1], hi * e[1]]
            };
            let fast = box_area(&p, &rect, b, e);
            let clip = clip_area(&rect, b);
            slabs += (b[2] <= -e[1] && b[3] >= e[1] || b[0] <= -e[0] && b[1] >= e[0]) as usize;
            assert!((fast - clip).abs() <= 2e-6 * area, "case {case}: {fast} vs {clip} of {area}");
        }
        assert!((2800..3500).contains(&slabs), "{slabs} slabs");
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
