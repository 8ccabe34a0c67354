//! Lanes for the optics twin: a pixel's lit sum over the frame's rays eight rays at a time, in
//! [`F32x8`] lanes (AVX2 where the CPU has it), with no branch on which strips a ray's light
//! falls. Each lane does the scalar [`super::lit_area`]'s arithmetic in its order, the boxes that
//! end inside the pixel (strip ends, x/y crossings) are clipped lane by lane with
//! [`super::clip_area`], and the lanes' areas are added to the sum ray by ray as the scalar loop
//! adds them, so the lit sum is the scalar twin's bit for bit (`tests` below, and
//! `tests/render_cull.rs` over whole frames). A geometric frame runs whole in one dispatched
//! clone ([`frame_on`]): its rays made in lanes from the disc, its reach, the reach tests and
//! the lit sums. Geometric optics only: with diffraction the scalar path runs.

use super::{clip_area, PixelTable};
use crate::cpu::simd::{F32x8, LANES};
use crate::stages::render::{DiscSample, OpticsParams};

type V = F32x8;

/// A frame's rays eight to a vector: glass slopes and irradiance (padding: irradiance 0, which
/// the sum skips as the scalar loop skips unlit rays).
#[derive(Debug, Default)]
pub struct RayLanes {
    tx: Vec<V>,
    ty: Vec<V>,
    irradiance: Vec<V>,
}

impl RayLanes {
    /// The rays of one frame, as the scalar twin made them (the reference [`RayLanes::fill`] is
    /// tested against).
    #[cfg(test)]
    fn new(rays: &[super::Ray]) -> RayLanes {
        let mut r = RayLanes::default();
        for chunk in rays.chunks(LANES) {
            let get =
                |f: fn(&super::Ray) -> f32| crate::cpu::simd::array::<f32, LANES>(|l| chunk.get(l).map_or(0.0, f));
            r.tx.push(V::from(get(|r| r.tx)));
            r.ty.push(V::from(get(|r| r.ty)));
            r.irradiance.push(V::from(get(|r| r.irradiance)));
        }
        r
    }

    /// [`super::disc_ray`] of every disc sample (with its [`super::disc_turn`]) around the unit
    /// sun `s`, eight samples a vector, into `self`: each lane does the scalar's arithmetic in
    /// its order (no libm call, nothing fused), so these are [`RayLanes::new`] of the scalar
    /// rays, bit for bit.
    #[inline(always)]
    fn fill(&mut self, p: &OpticsParams, s: [f32; 3], disc: &[DiscSample], turns: &[(f32, f32)]) {
        self.tx.clear();
        self.ty.clear();
        self.irradiance.clear();
        // The tangent basis depends on the sun alone: once a frame, as scalars.
        let l = (s[0] * s[0] + s[1] * s[1]).sqrt();
        let e1 = if l > 1e-6 { [-s[1] / l, s[0] / l, 0.0] } else { [1.0, 0.0, 0.0] };
        let e2 = [s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]];
        let (one, zero) = (V::splat(1.0), V::ZERO);
        for (ds, ts) in disc.chunks(LANES).zip(turns.chunks(LANES)) {
            let get = |f: &dyn Fn(usize) -> f32| V::from_fn(|i| if i < ds.len() { f(i) } else { 0.0 });
            let (a, b) = (get(&|i| ds[i].a), get(&|i| ds[i].b));
            let (c, k) = (get(&|i| ts[i].0), get(&|i| ts[i].1));
            let (n, weight) = (get(&|i| ds[i].n), get(&|i| ds[i].weight));
            let dir = |i: usize| V::splat(s[i]) * c + (a * V::splat(e1[i]) + b * V::splat(e2[i])) * k;
            let dir = [dir(0), dir(1), dir(2)];
            let sx = (dir[0] * V::splat(p.cos_phi) + dir[1] * V::splat(p.sin_phi)) / n;
            let sy = (-dir[0] * V::splat(p.sin_phi) + dir[1] * V::splat(p.cos_phi)) / n;
            let sz = (one - sx * sx - sy * sy).sqrt();
            let irradiance = weight * dir[2] * fresnel_t(dir[2], p.n_glass) / V::splat(p.fresnel_t0);
            // The scalar's `Ray::default()` below the horizon, and the padding's zeros.
            let dark = dir[2].cmp_le(0.0) | V::mask_from_fn(|i| i >= ds.len());
            self.tx.push(dark.blend(zero, sx / sz));
            self.ty.push(dark.blend(zero, sy / sz));
            self.irradiance.push(dark.blend(zero, irradiance));
        }
    }

    /// The lit rays' extreme slopes, added in ray order (the scalar's unlit rays and the
    /// padding have irradiance 0).
    #[inline(always)]
    fn slope_range(&self) -> super::SlopeRange {
        let mut range = super::SlopeRange::EMPTY;
        for k in 0..self.irradiance.len() {
            let (tx, ty, irr) = (self.tx[k].to_array(), self.ty[k].to_array(), self.irradiance[k].to_array());
            for l in 0..LANES {
                if irr[l] != 0.0 {
                    range.add(tx[l], ty[l]);
                }
            }
        }
        range
    }
}

/// [`super::fresnel_t`] in lanes, the scalar's operations in its order.
#[inline(always)]
fn fresnel_t(ci: V, n: f32) -> V {
    let si2 = V::splat(1.0) - ci * ci;
    let ct = (V::splat(1.0) - si2 / V::splat(n * n)).max(V::ZERO).sqrt();
    let nv = V::splat(n);
    let rs = (ci - nv * ct) / (ci + nv * ct);
    let rp = (nv * ci - ct) / (nv * ci + ct);
    V::splat(1.0) - V::splat(0.5) * (rs * rs + rp * rp)
}

crate::cpu::simd::dispatch! {
    /// One geometric frame around the unit sun `s` on a chosen instruction set: the disc's rays
    /// in lanes, the frame's reach from them, the reach tests eight pixels at a time and the lit
    /// sums, all in one clone ([`super::pixel_from_rays_culled`] of every pixel, bit for bit).
    #[allow(clippy::too_many_arguments)]
    pub fn frame_on(
        p: &OpticsParams,
        s: [f32; 3],
        disc: &[DiscSample],
        turns: &[(f32, f32)],
        t: &PixelTable,
        lanes: &mut RayLanes,
        out: &mut [f32],
    ) {
        lanes.fill(p, s, disc, turns);
        let reach = super::reach_of_slopes(p, lanes.slope_range(), super::reach_depths(p));
        let sz = s[2];
        for (g, chunk) in out.chunks_mut(LANES).enumerate() {
            let m0 = g * LANES;
            let strips = if chunk.len() == LANES {
                reach.strips_of_eight(t, m0)
            } else {
                crate::cpu::simd::array(
                    |l| if l < chunk.len() { reach.strips_by_depth(t.centre[m0 + l], t.e) } else { [0; 2] },
                )
            };
            for (l, v) in chunk.iter_mut().enumerate() {
                let m = m0 + l;
                let lit = if strips[l] != [0; 2] { lit_sum(p, &t.rect, t.centre[m], t.e, lanes, strips[l]) } else { 0.0 };
                *v = t.value(p, sz, m, lit);
            }
        }
    }
}

crate::cpu::simd::dispatch! {
    /// [`lit_sum`] on a chosen instruction set, for the tests that hold both to the scalar twin
    /// pixel by pixel (the renderer runs it inside [`frame_on`]).
    #[cfg(test)]
    fn lit_sum_lanes(
        p: &OpticsParams,
        rect: &[[f32; 2]; 4],
        c: [f32; 2],
        e: [f32; 2],
        rays: &RayLanes,
        strips: [u8; 2],
    ) -> f32 {
        lit_sum(p, rect, c, e, rays, strips)
    }
}

/// Every ray's lit area of one pixel, direct then ghost, weighted by irradiance (as
/// [`super::lit_sum`], bit for bit). `strips` are the pixel's [`super::Reach::strips_by_depth`]: a
/// strip or depth left out is not clipped, its areas being the exact zeros the full sum would
/// add (the sum is never -0, so adding +0 leaves its bits).
#[inline(always)]
fn lit_sum(p: &OpticsParams, rect: &[[f32; 2]; 4], c: [f32; 2], e: [f32; 2], rays: &RayLanes, strips: [u8; 2]) -> f32 {
    // The products in lanes (each the scalar's own product, so the same bits), then added
    // to the sum one ray at a time in the scalar's order: the one serial part, kept short.
    // Unlit rays (padding) give +0 terms, which leave the sum as the scalar's skip does.
    let ghosts = p.ghost_gain > 0.0 && strips[1] != 0;
    let mut lit = 0.0f32;
    for (k, &irr) in rays.irradiance.iter().enumerate() {
        let dark = irr.cmp_eq(0.0);
        let direct = if strips[0] != 0 {
            dark.blend(V::ZERO, irr * lit_area_lanes(p, rect, c, e, rays.tx[k], rays.ty[k], 1.0, strips[0]))
        } else {
            V::ZERO
        };
        let d = direct.to_array();
        if ghosts {
            let area = lit_area_lanes(p, rect, c, e, rays.tx[k], rays.ty[k], 3.0, strips[1]);
            let g = dark.blend(V::ZERO, V::splat(p.ghost_gain) * irr * area).to_array();
            for l in 0..LANES {
                lit += d[l];
                lit += g[l];
            }
        } else {
            for v in d {
                lit += v;
            }
        }
    }
    lit
}

/// Mask of the lanes where box `b` meets the pixel bounds `±e` (the scalar `!misses`).
#[inline(always)]
fn meets(b: &[V; 4], e: [f32; 2]) -> V {
    !(b[1].cmp_lt(-e[0]) | b[0].cmp_gt(e[0]) | b[3].cmp_lt(-e[1]) | b[2].cmp_gt(e[1]))
}

/// [`super::slab_share`] in lanes: every branch computed, the scalar's choice selected. Its
/// three cases take the tails at `t0`, `t1`, `-t0`, `-t1` only where those are `|t0|` and
/// `|t1|` (right of the centre `0 <= t0 <= t1`, left `t0 <= t1 <= 0`, across `t0 < 0 < t1`), so
/// two tails serve all three, with the same bits (a tail reads `-0` as `+0`).
#[inline(always)]
fn slab_share(t0: V, t1: V, a: f32, b: f32) -> V {
    let (hi, lo) = if a >= b { (a, b) } else { (b, a) };
    let zero = V::ZERO;
    let tail = |t: V| {
        let r = V::splat(hi + lo) - t;
        let quad = r * r / V::splat(8.0 * hi * lo);
        let lin = V::splat(0.5) - t / V::splat(2.0 * hi);
        t.cmp_ge(hi + lo).blend(zero, t.cmp_ge(hi - lo).blend(quad, lin))
    };
    let (near, far) = (tail(t0.abs()), tail(t1.abs()));
    let (right, left, across) = (near - far, far - near, V::splat(1.0) - near - far);
    let share = t0.cmp_ge(0.0).blend(right, t1.cmp_le(0.0).blend(left, across));
    share.cmp_gt(0.0).blend(share, zero)
}

/// [`super::box_area`] in the lanes of `take`, 0 elsewhere: the slab closed forms in lanes, the
/// boxes that end inside the pixel clipped lane by lane.
#[inline(always)]
fn box_area(p: &OpticsParams, rect: &[[f32; 2]; 4], b: &[V; 4], e: [f32; 2], take: V) -> V {
    let (hl, hh) = (p.half_active_length, p.half_active_height);
    let area = V::splat(4.0 * hl * hh);
    let slab_x = b[2].cmp_le(-e[1]) & b[3].cmp_ge(e[1]);
    let slab_y = b[0].cmp_le(-e[0]) & b[1].cmp_ge(e[0]);
    // Each closed form only where some lane takes it (an x strip is rarely a y slab).
    let (in_x, in_y) = (take & slab_x, take & slab_y & !slab_x);
    let ax = if in_x.any() { area * slab_share(b[0], b[1], hl * p.cos_psi, hh * p.sin_psi) } else { V::ZERO };
    let ay = if in_y.any() { area * slab_share(b[2], b[3], hl * p.sin_psi, hh * p.cos_psi) } else { V::ZERO };
    let mut out = take.blend(slab_x.blend(ax, slab_y.blend(ay, V::ZERO)), V::ZERO);
    let clip = take & !slab_x & !slab_y;
    if clip.any() {
        let (bits, mut v) = (clip.bitmask(), out.to_array());
        let bl = [b[0].to_array(), b[1].to_array(), b[2].to_array(), b[3].to_array()];
        for (l, vl) in v.iter_mut().enumerate() {
            if bits >> l & 1 == 1 {
                *vl = clip_area(rect, [bl[0][l], bl[1][l], bl[2][l], bl[3][l]]);
            }
        }
        out = V::from(v);
    }
    out
}

/// [`super::lit_area`] (geometric) for eight rays with slopes `tx`, `ty`, over the strips of
/// the mask `strips` (bit `k`: x strip `k`, bit `2 + k`: y strip `k`; the others miss the pixel,
/// and so do their crossings).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn lit_area_lanes(
    p: &OpticsParams,
    rect: &[[f32; 2]; 4],
    c: [f32; 2],
    e: [f32; 2],
    tx: V,
    ty: V,
    depth: f32,
    strips: u8,
) -> V {
    let s = V::splat(-depth * p.h);
    let ox = s * tx - V::splat(c[0]);
    let oy = s * ty - V::splat(c[1]);
    let (w, l) = (V::splat(p.slit_half_width), V::splat(p.slit_half_length));
    // Written out, not `[_; 2].map`: an out-of-line `map` would run on the baseline.
    let (x0, x1) = (V::splat(-p.d_x) + ox, V::splat(p.d_x) + ox);
    let (y0, y1) = (V::splat(-p.d_y) + oy, V::splat(p.d_y) + oy);
    let xs = [[x0 - w, x0 + w, oy - l, oy + l], [x1 - w, x1 + w, oy - l, oy + l]];
    let ys = [[ox - l, ox + l, y0 - w, y0 + w], [ox - l, ox + l, y1 - w, y1 + w]];
    let on = |k: usize| strips >> k & 1 == 1;
    let mut area = V::ZERO;
    for (k, bx) in xs.iter().enumerate() {
        if !on(k) {
            continue;
        }
        let hit = meets(bx, e);
        if hit.any() {
            area += box_area(p, rect, bx, e, hit);
        }
    }
    for (k, by) in ys.iter().enumerate() {
        if !on(2 + k) {
            continue;
        }
        let hit = meets(by, e);
        if !hit.any() {
            continue;
        }
        area += box_area(p, rect, by, e, hit);
        for (kx, bx) in xs.iter().enumerate() {
            if !on(kx) {
                continue;
            }
            let both = [bx[0].max(by[0]), bx[1].min(by[1]), bx[2].max(by[2]), bx[3].min(by[3])];
            let take = hit & both[0].cmp_lt(both[1]) & both[2].cmp_lt(both[3]) & meets(&both, e);
            if take.any() {
                area -= box_area(p, rect, &both, e, take);
            }
        }
    }
    area
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::render::{frame_rays, frame_reach, lit_sum, pixel_centre, pixel_rect};
    use crate::cpu::render::{Ray, Reach};
    use crate::cpu::simd::Isa;
    use crate::sensor::Sensor;

    /// Frames of random sensors over the field (ghost on and off, every sign of slope), the
    /// optics parameters and rays of each.
    fn frames_of_random_sensors(n: usize) -> Vec<(OpticsParams, Vec<Ray>)> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let mut out = Vec::new();
        for case in 0..n {
            let mut sensor = crate::sensor::Sensor::ss411();
            sensor.h *= rng.random_range(0.5..1.5);
            sensor.psi += rng.random_range(-0.3..0.3);
            sensor.gap_long = rng.random_range(0.0..50e-6);
            sensor.gap_trans = rng.random_range(-20e-6..20e-6);
            sensor.detector.ghost_fraction = if case % 3 == 0 { 0.0 } else { 0.005 };
            let opts = crate::render::RenderOptions { noise: false, optics_only: false, sample_scale: 1 };
            let setup = crate::render::run::Renderer::new(&sensor, opts, 1).setup();
            let (p, _) = setup.params(0, 1);
            let (z, az) = (rng.random_range(0.0f32..1.2), rng.random_range(0.0f32..6.3));
            let sun = [z.sin() * az.cos(), z.sin() * az.sin(), z.cos(), 0.0];
            if let Some((_, rays)) = frame_rays(&p, &setup.disc, sun) {
                out.push((p, rays));
            }
        }
        out
    }

    /// The reach from the extreme slopes is the ray-by-ray union, bit for bit, with and without
    /// a ghost, and with no lit ray at all.
    #[test]
    fn geometric_reach_is_the_union_of_the_rays_boxes() {
        for (k, (p, mut rays)) in frames_of_random_sensors(300).into_iter().enumerate() {
            if k % 50 == 0 {
                rays.iter_mut().for_each(|r| r.irradiance = 0.0);
            }
            let depths = super::super::reach_depths(&p);
            let (fast, slow) =
                (super::super::geometric_reach(&p, &rays, depths), super::super::ray_reach(&p, &rays, depths));
            assert_eq!(fast.n, slow.n);
            let bits = |r: &Reach| r.boxes.map(|b| b.map(f32::to_bits));
            assert_eq!(bits(&fast), bits(&slow), "frame {k}");
        }
    }

    /// The disc's rays made in lanes are the scalar rays bit for bit (and the lit slopes the
    /// scalar's lit rays' in order): suns over the field, grazing suns whose disc dips below the
    /// horizon (the scalar's dark rays), and discs cut short of a whole vector (padding).
    #[test]
    fn rays_in_lanes_equal_the_scalar_rays() {
        use crate::cpu::render::{disc_ray, disc_turn};
        let opts = crate::render::RenderOptions { noise: false, optics_only: true, sample_scale: 2 };
        let setup = crate::render::run::Renderer::new(&Sensor::ss411(), opts, 1).setup();
        let (p, _) = setup.params(0, 1);
        let disc = &setup.disc;
        let turns: Vec<_> = disc.iter().map(|&d| disc_turn(d)).collect();
        let (mut lanes, mut dark, mut lit) = (RayLanes::default(), 0, 0);
        for k in 0..300 {
            let z = if k % 3 == 0 { 89.9f32.to_radians() } else { 1.2 * (k as f32 / 300.0).sqrt() };
            let az = k as f32 * 2.4;
            let sun = [z.sin() * az.cos(), z.sin() * az.sin(), z.cos(), 0.0];
            let s = super::super::unit_sun(sun).unwrap();
            let rays: Vec<Ray> = disc.iter().zip(&turns).map(|(&d, &t)| disc_ray(&p, s, d, t)).collect();
            for n in [disc.len(), disc.len() - 3, 5] {
                lanes.fill(&p, s, &disc[..n], &turns[..n]);
                let want = RayLanes::new(&rays[..n]);
                let bits = |v: &[V]| v.iter().flat_map(|x| x.to_array().map(f32::to_bits)).collect::<Vec<_>>();
                assert_eq!(bits(&lanes.tx), bits(&want.tx), "sun {k}, {n} samples");
                assert_eq!(bits(&lanes.ty), bits(&want.ty), "sun {k}, {n} samples");
                assert_eq!(bits(&lanes.irradiance), bits(&want.irradiance), "sun {k}, {n} samples");
                let scalar: Vec<Ray> = rays[..n].iter().copied().filter(|r| r.irradiance != 0.0).collect();
                let (mut want, got) = (super::super::SlopeRange::EMPTY, lanes.slope_range());
                scalar.iter().for_each(|r| want.add(r.tx, r.ty));
                let bits = |r: super::super::SlopeRange| [r.tx, r.ty].map(|v| v.map(f32::to_bits));
                assert_eq!(bits(got), bits(want), "sun {k}, {n} samples");
                dark += rays[..n].iter().filter(|r| r.irradiance == 0.0).count();
                lit += scalar.len();
            }
        }
        assert!(dark > 1000 && lit > 50_000, "{dark} dark rays, {lit} lit");
    }

    /// The box tests over eight pixels at a time give each pixel's own strips.
    #[test]
    fn strips_of_eight_pixels_equal_each_pixels_strips() {
        let mut reached = 0;
        for (p, rays) in frames_of_random_sensors(100) {
            let (t, reach) = (PixelTable::new(&p), frame_reach(&p, &rays));
            for m0 in (0..p.pixels as usize / LANES * LANES).step_by(LANES) {
                let eight = reach.strips_of_eight(&t, m0);
                for l in 0..LANES {
                    let (c, _) = pixel_centre(&p, (m0 + l) as u32);
                    assert_eq!(eight[l], reach.strips_by_depth(c, pixel_rect(&p).1), "pixel {}", m0 + l);
                    reached += (eight[l] != [0; 2]) as usize;
                }
            }
        }
        assert!(reached > 1000, "{reached} pixels reached");
    }

    /// Lit sums of every pixel of frames over the field, lanes against the scalar twin, on both
    /// instruction sets: equal bit for bit.
    #[test]
    fn lanes_equal_the_scalar_lit_sum() {
        let mut sensor = Sensor::ss411();
        sensor.gap_long = 25e-6;
        sensor.gap_trans = 12e-6;
        let opts = crate::render::RenderOptions { noise: false, optics_only: true, sample_scale: 1 };
        let setup = crate::render::run::Renderer::new(&sensor, opts, 1).setup();
        let (p, _) = setup.params(0, 1);
        let (mut lit, mut clipped) = (0, 0);
        for k in 0..300 {
            let (z, az) = (70f32.to_radians() * (k as f32 / 300.0).sqrt(), k as f32 * 2.4);
            let sun = [z.sin() * az.cos(), z.sin() * az.sin(), z.cos(), 0.0];
            let Some((_, rays)) = frame_rays(&p, &setup.disc, sun) else { continue };
            let lanes = RayLanes::new(&rays);
            let reach = frame_reach(&p, &rays);
            let (rect, e) = pixel_rect(&p);
            for m in 0..p.pixels {
                let (c, _) = pixel_centre(&p, m);
                if !reach.touches(c, e) {
                    continue;
                }
                let scalar = lit_sum(&p, &rect, c, e, &rays);
                for isa in [Isa::Baseline, Isa::Avx2] {
                    let v = lit_sum_lanes(isa, &p, &rect, c, e, &lanes, reach.strips_by_depth(c, e));
                    assert_eq!(v.to_bits(), scalar.to_bits(), "frame {k} pixel {m} {isa:?}: {v} vs {scalar}");
                }
                lit += (scalar > 0.0) as usize;
                clipped +=
                    (scalar > 0.0 && scalar < 0.99 * 64.0 * 4.0 * p.half_active_length * p.half_active_height) as usize;
            }
        }
        assert!(lit > 5000 && clipped > 1000, "{lit} lit pixels, {clipped} partly lit");
    }
}
