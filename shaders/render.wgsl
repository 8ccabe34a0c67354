// Optics stage of the frame renderer in f32: expected electrons of every pixel of every frame
// (direct light through the slit mask and the glass, the internal-reflection ghost, the smooth
// stray background), before gain pattern, dark charge and noise.
// Mirrors src/cpu/render.rs operation by operation: frame_rays is the workgroup's first phase,
// pixel_from_rays (here render_pixel) each thread's second; the host side is src/gpu/render.rs.
//
// One workgroup per frame (2-D grid: frame = wid.y * num_workgroups.x + wid.x), one thread per
// pixel (striding when a sensor has more than WG). The frame's rays (glass slopes and irradiance
// of every disc sample) are computed once into workgroup memory; then each thread integrates its
// pixel over them in the CPU twin's order. A disc table larger than the workgroup array (TILE
// samples; sample_scale >= 4) is read straight from storage, each thread computing the same rays.
//
// Loop budget: Mesa's llvmpipe/lavapipe ends every loop of an invocation once the loops' back
// edges together reach 65535 (LP_MAX_TGSI_LOOP_ITERATIONS, one counter shared by all loops,
// never reset), silently. So the clipping below has no loops (Sutherland–Hodgman unrolled over
// its at most 8 vertices, with constant array indices only: dynamic indexing of private arrays
// is slow there), the 8 boxes of a ray are one loop, and a pixel costs at most 1 + 2 * 9 = 19
// back edges per disc sample; src/gpu/render.rs (SOFTWARE_LOOP_BUDGET) refuses a software
// adapter a disc table that would overrun.

// Keep in sync with OpticsParams in src/stages/render.rs.
struct OpticsParams {
    cos_phi: f32,
    sin_phi: f32,
    n_glass: f32,
    h: f32,
    d_x: f32,
    d_y: f32,
    slit_half_width: f32,
    slit_half_length: f32,
    rho_x: f32,
    rho_y: f32,
    cos_psi: f32,
    sin_psi: f32,
    pitch: f32,
    gap_long: f32,
    gap_trans: f32,
    half_active_length: f32,
    half_active_height: f32,
    signal_e: f32,
    ghost_gain: f32,
    stray_fraction: f32,
    edge_response: f32,
    edge_shift: f32,
    fresnel_t0: f32,
    pixels: u32,
    chip_pixels: u32,
    n_disc: u32,
    n_frames: u32,
    // First entry of this block's disc samples in the disc table.
    disc_offset: u32,
    // 0: geometric strips; 1: scalar Fresnel diffraction (DIFFRACTION_FRESNEL).
    diffraction: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// One disc sample: angular offsets, weight, glass index and vacuum wavelength [m] at its
// wavelength. Keep in sync with DiscSample in src/stages/render.rs.
struct DiscSample {
    a: f32,
    b: f32,
    weight: f32,
    n: f32,
    lambda: f32,
    pad0: f32,
    pad1: f32,
    pad2: f32,
}

// Threads per workgroup; keep in sync with OPTICS_WORKGROUP in src/gpu/render.rs.
const WG: u32 = 256u;
// Disc samples held in workgroup memory (16 bytes each, within downlevel's 16352 bytes);
// keep in sync with MAX_DISC_SAMPLES in src/render/mod.rs.
const TILE: u32 = 1000u;
const PI: f32 = 3.14159265358979323846;

// One parameter block per sensor of the batch (a sweep renders many sensors in one dispatch),
// at most MAX_BLOCKS (keep in sync with src/stages/render.rs); block 0's n_frames is the batch's
// frame count. A uniform array: downlevel devices allow only 4 storage buffers a stage.
const MAX_BLOCKS: u32 = 64u;
@group(0) @binding(0) var<uniform> blocks: array<OpticsParams, MAX_BLOCKS>;
// Every block's disc samples end to end.
@group(0) @binding(1) var<storage, read> disc: array<DiscSample>;
// Sun vectors, xyz, and w: the frame's block index (its bits, bitcast).
@group(0) @binding(2) var<storage, read> suns: array<vec4<f32>>;
// Electrons, [frame * pixels + m].
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// (tx, ty, irradiance, lambda / n) of the disc samples for this workgroup's frame.
var<workgroup> rays: array<vec4<f32>, TILE>;
// This invocation's frame's block (set first thing in main).
var<private> p: OpticsParams;

// Unpolarised Fresnel transmission into glass of index n at incidence cosine ci.
fn fresnel_t(ci: f32, n: f32) -> f32 {
    let si2 = 1.0 - ci * ci;
    let ct = sqrt(max(1.0 - si2 / (n * n), 0.0));
    let rs = (ci - n * ct) / (ci + n * ct);
    let rp = (n * ci - ct) / (n * ci + ct);
    return 1.0 - 0.5 * (rs * rs + rp * rp);
}

// One disc sample d around the unit sun vector s: (tx, ty, irradiance, lambda / n).
fn disc_ray(s: vec3<f32>, d: DiscSample) -> vec4<f32> {
    // Tangent basis of s: e1 = z x s normalised (x when s is the boresight), e2 = s x e1.
    let l = sqrt(s.x * s.x + s.y * s.y);
    var e1 = vec3<f32>(1.0, 0.0, 0.0);
    if l > 1e-6 {
        e1 = vec3<f32>(-s.y / l, s.x / l, 0.0);
    }
    let e2 = vec3<f32>(s.y * e1.z - s.z * e1.y, s.z * e1.x - s.x * e1.z, s.x * e1.y - s.y * e1.x);
    let r = sqrt(d.a * d.a + d.b * d.b);
    var c = 1.0;
    var k = 1.0;
    if r > 0.0 {
        c = cos(r);
        k = sin(r) / r;
    }
    let dir = vec3<f32>(
        s.x * c + (d.a * e1.x + d.b * e2.x) * k,
        s.y * c + (d.a * e1.y + d.b * e2.y) * k,
        s.z * c + (d.a * e1.z + d.b * e2.z) * k,
    );
    if dir.z <= 0.0 {
        return vec4<f32>(0.0);
    }
    // Snell at this sample's wavelength (the disc table carries the dispersed index).
    let sx = (dir.x * p.cos_phi + dir.y * p.sin_phi) / d.n;
    let sy = (-dir.x * p.sin_phi + dir.y * p.cos_phi) / d.n;
    let sz = sqrt(1.0 - sx * sx - sy * sy);
    let irradiance = d.weight * dir.z * fresnel_t(dir.z, p.n_glass) / p.fresnel_t0;
    return vec4<f32>(sx / sz, sy / sz, irradiance, d.lambda / d.n);
}

// Signed distance inside edge e of box b = [x0, x1, y0, y1] (positive = inside).
fn edge_dist(q: vec2<f32>, b: vec4<f32>, e: u32) -> f32 {
    switch e {
        case 0u: { return q.x - b.x; }
        case 1u: { return b.y - q.x; }
        case 2u: { return q.y - b.z; }
        default: { return b.w - q.y; }
    }
}

// A convex polygon of at most 8 vertices.
struct Poly {
    v: array<vec2<f32>, 8>,
    n: u32,
}

// Sutherland–Hodgman's step for vertex i of `poly` against edge `e` of box b, appending to `o`.
fn clip_vertex(o: ptr<function, Poly>, poly: ptr<function, Poly>, i: u32, b: vec4<f32>, e: u32) {
    let n = (*poly).n;
    if i >= n {
        return;
    }
    let a = (*poly).v[i];
    // (*poly).v[(i + 1) % n] with constant indices only (i is a literal at every call).
    var c = (*poly).v[0];
    if i + 1u < n {
        c = (*poly).v[min(i + 1u, 7u)];
    }
    let da = edge_dist(a, b, e);
    let dc = edge_dist(c, b, e);
    if da >= 0.0 {
        append(o, a);
    }
    if (da >= 0.0) != (dc >= 0.0) {
        let t = da / (da - dc);
        append(o, vec2<f32>(a.x + t * (c.x - a.x), a.y + t * (c.y - a.y)));
    }
}

// Append vertex q to `o` (constant-index stores).
fn append(o: ptr<function, Poly>, q: vec2<f32>) {
    switch (*o).n {
        case 0u: { (*o).v[0] = q; }
        case 1u: { (*o).v[1] = q; }
        case 2u: { (*o).v[2] = q; }
        case 3u: { (*o).v[3] = q; }
        case 4u: { (*o).v[4] = q; }
        case 5u: { (*o).v[5] = q; }
        case 6u: { (*o).v[6] = q; }
        default: { (*o).v[7] = q; }
    }
    (*o).n += 1u;
}

// `poly` clipped against edge e of box b (the twin's loop over i < n, unrolled).
fn clip_edge(poly: ptr<function, Poly>, b: vec4<f32>, e: u32) {
    var o: Poly;
    o.n = 0u;
    clip_vertex(&o, poly, 0u, b, e);
    clip_vertex(&o, poly, 1u, b, e);
    clip_vertex(&o, poly, 2u, b, e);
    clip_vertex(&o, poly, 3u, b, e);
    clip_vertex(&o, poly, 4u, b, e);
    clip_vertex(&o, poly, 5u, b, e);
    clip_vertex(&o, poly, 6u, b, e);
    clip_vertex(&o, poly, 7u, b, e);
    *poly = o;
}

// Twice the signed area's term of vertex i (0 past the last vertex: adding it changes nothing).
fn shoelace_term(poly: ptr<function, Poly>, i: u32) -> f32 {
    let n = (*poly).n;
    if i >= n {
        return 0.0;
    }
    let a = (*poly).v[i];
    var c = (*poly).v[0];
    if i + 1u < n {
        c = (*poly).v[min(i + 1u, 7u)];
    }
    return a.x * c.y - c.x * a.y;
}

// Area of the rectangle (4 corners) clipped to box b: Sutherland–Hodgman against the four
// edges, then the shoelace formula.
fn clip_area(rect: array<vec2<f32>, 4>, b: vec4<f32>) -> f32 {
    var poly: Poly;
    poly.v[0] = rect[0];
    poly.v[1] = rect[1];
    poly.v[2] = rect[2];
    poly.v[3] = rect[3];
    poly.n = 4u;
    clip_edge(&poly, b, 0u);
    if poly.n == 0u {
        return 0.0;
    }
    clip_edge(&poly, b, 1u);
    if poly.n == 0u {
        return 0.0;
    }
    clip_edge(&poly, b, 2u);
    if poly.n == 0u {
        return 0.0;
    }
    clip_edge(&poly, b, 3u);
    if poly.n == 0u {
        return 0.0;
    }
    var twice = 0.0;
    twice += shoelace_term(&poly, 0u);
    twice += shoelace_term(&poly, 1u);
    twice += shoelace_term(&poly, 2u);
    twice += shoelace_term(&poly, 3u);
    twice += shoelace_term(&poly, 4u);
    twice += shoelace_term(&poly, 5u);
    twice += shoelace_term(&poly, 6u);
    twice += shoelace_term(&poly, 7u);
    return 0.5 * abs(twice);
}

// Share of a centred rectangle's area between t0 <= t1 along an axis on which its sides project
// to half-widths a and b (the twin's slab_share: the trapezoid of two uniforms, one-sided tails).
fn slab_tail(t: f32, hi: f32, lo: f32) -> f32 {
    if t >= hi + lo {
        return 0.0;
    }
    if t >= hi - lo {
        let r = hi + lo - t;
        return r * r / (8.0 * hi * lo);
    }
    return 0.5 - t / (2.0 * hi);
}

fn slab_share(t0: f32, t1: f32, a: f32, b: f32) -> f32 {
    let hi = max(a, b);
    let lo = min(a, b);
    var share: f32;
    if t0 >= 0.0 {
        share = slab_tail(t0, hi, lo) - slab_tail(t1, hi, lo);
    } else if t1 <= 0.0 {
        share = slab_tail(-t1, hi, lo) - slab_tail(-t0, hi, lo);
    } else {
        share = 1.0 - slab_tail(-t0, hi, lo) - slab_tail(t1, hi, lo);
    }
    return max(share, 0.0);
}

// Area of the pixel rectangle inside box b (the twin's box_area): a box spanning the pixel's
// whole extent across one axis is a slab along the other (closed form), else clip_area.
fn box_area(rect: array<vec2<f32>, 4>, b: vec4<f32>, e: vec2<f32>) -> f32 {
    let hl = p.half_active_length;
    let hh = p.half_active_height;
    let area = 4.0 * hl * hh;
    if b.z <= -e.y && b.w >= e.y {
        return area * slab_share(b.x, b.y, hl * p.cos_psi, hh * p.sin_psi);
    }
    if b.x <= -e.x && b.y >= e.x {
        return area * slab_share(b.z, b.w, hl * p.sin_psi, hh * p.cos_psi);
    }
    return clip_area(rect, b);
}

// Whether box b misses the bounds [-e.x, e.x] x [-e.y, e.y] (the pixel centre is the origin).
fn misses(b: vec4<f32>, e: vec2<f32>) -> bool {
    return b.y < -e.x || b.x > e.x || b.w < -e.y || b.z > e.y;
}

// The intersection of an x strip's box and a y strip's box (empty when min >= max).
fn crossing(bx: vec4<f32>, by: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(max(bx.x, by.x), min(bx.y, by.y), max(bx.z, by.z), min(bx.w, by.w));
}

// Lit area of one pixel rectangle (relative to its centre c, bounds +-e) for one ray, the mask
// at depth * h above the array (1: direct light; 3: the ghost). The twin's order of terms as one
// loop over 8 boxes: +x0, +x1, +y0, -x0y0, -x1y0, +y1, -x0y1, -x1y1. With diffraction,
// lit_area_fresnel.
fn lit_area(rect: array<vec2<f32>, 4>, c: vec2<f32>, e: vec2<f32>, ray: vec4<f32>, depth: f32) -> f32 {
    if p.diffraction == 1u {
        return lit_area_fresnel(c, e, ray, depth);
    }
    let ox = -depth * p.h * ray.x - c.x;
    let oy = -depth * p.h * ray.y - c.y;
    let w = p.slit_half_width;
    let l = p.slit_half_length;
    let x0 = vec4<f32>(-p.d_x + ox - w, -p.d_x + ox + w, oy - l, oy + l);
    let x1 = vec4<f32>(p.d_x + ox - w, p.d_x + ox + w, oy - l, oy + l);
    let y0 = vec4<f32>(ox - l, ox + l, -p.d_y + oy - w, -p.d_y + oy + w);
    let y1 = vec4<f32>(ox - l, ox + l, p.d_y + oy - w, p.d_y + oy + w);
    let y0_hits = !misses(y0, e);
    let y1_hits = !misses(y1, e);
    // The twin's sum of no terms; skipping the loop saves most of the time on SIMD adapters.
    if !(y0_hits || y1_hits) && misses(x0, e) && misses(x1, e) {
        return 0.0;
    }
    var area = 0.0;
    for (var k = 0u; k < 8u; k++) {
        var b: vec4<f32>;
        var take: bool;
        var crossed = false;
        switch k {
            case 0u: { b = x0; take = !misses(x0, e); }
            case 1u: { b = x1; take = !misses(x1, e); }
            case 2u: { b = y0; take = y0_hits; }
            case 3u: { b = crossing(x0, y0); take = y0_hits; crossed = true; }
            case 4u: { b = crossing(x1, y0); take = y0_hits; crossed = true; }
            case 5u: { b = y1; take = y1_hits; }
            case 6u: { b = crossing(x0, y1); take = y1_hits; crossed = true; }
            default: { b = crossing(x1, y1); take = y1_hits; crossed = true; }
        }
        if crossed {
            take = take && b.x < b.y && b.z < b.w && !misses(b, e);
        }
        if take {
            let a = box_area(rect, b, e);
            if crossed {
                area -= a;
            } else {
                area += a;
            }
        }
    }
    return area;
}

// ---- Scalar Fresnel diffraction (p.diffraction == 1), the twin's src/cpu/render/fresnel.rs in
// f32. Pattern half-width beyond each geometric edge, in Fresnel scales: keep in sync with
// FRESNEL_WINDOW there.
const FRESNEL_WINDOW: f32 = 10.0;

// The Fresnel integrals (C(x), S(x)): Cephes' fresnl rational approximations (the twin's
// fresnel_integrals, same coefficients, highest power first). The phase pi x^2 / 2 is reduced
// modulo 2 pi through x^2 mod 4 first, so sin and cos see arguments in [0, 2 pi) on every device.
fn fresnel_cs(x: f32) -> vec2<f32> {
    let ax = abs(x);
    let x2 = ax * ax;
    var r = vec2<f32>(0.5, 0.5);
    if x2 < 2.5625 {
        let t = x2 * x2;
        let sn = ((((-2.99181919401019853726e3 * t + 7.08840045257738576863e5) * t - 6.29741486205862506537e7) * t
            + 2.54890880573376359104e9) * t - 4.42979518059697779103e10) * t + 3.18016297876567817986e11;
        let sd = (((((t + 2.81376268889994315696e2) * t + 4.55847810806532581675e4) * t + 5.17343888770096400730e6) * t
            + 4.19320245898111231129e8) * t + 2.24411795645340920940e10) * t + 6.07366389490084639049e11;
        let cn = ((((-4.98843114573573548651e-8 * t + 9.50428062829859605134e-6) * t - 6.45191435683965050962e-4) * t
            + 1.88843319396703850064e-2) * t - 2.05525900955013891793e-1) * t + 9.99999999999999998822e-1;
        let cd = (((((3.99982968972495980367e-12 * t + 9.15439215774657478799e-10) * t + 1.25001862479598821474e-7) * t
            + 1.22262789024179030997e-5) * t + 8.68029542941784300606e-4) * t + 4.12142090722199792936e-2) * t
            + 1.00000000000000000118e0;
        r = vec2<f32>(ax * cn / cd, ax * x2 * sn / sd);
    } else if ax <= 36974.0 {
        let t = PI * x2;
        let u = 1.0 / (t * t);
        let fnum = ((((((((4.21543555043677546506e-1 * u + 1.43407919780758885261e-1) * u + 1.15220955073585758835e-2) * u
            + 3.45017939782574027900e-4) * u + 4.63613749287867322088e-6) * u + 3.05568983790257605827e-8) * u
            + 1.02304514164907233465e-10) * u + 1.72010743268161828879e-13) * u + 1.34283276233062758925e-16) * u
            + 3.76329711269987889006e-20;
        let fden = (((((((((u + 7.51586398353378947175e-1) * u + 1.16888925859191382142e-1) * u
            + 6.44051526508858611005e-3) * u + 1.55934409164153020873e-4) * u + 1.84627567348930545870e-6) * u
            + 1.12699224763999035261e-8) * u + 3.60140029589371370404e-11) * u + 5.88754533621578410010e-14) * u
            + 4.52001434074129701496e-17) * u + 1.25443237090011264384e-20;
        let gnum = (((((((((5.04442073643383265887e-1 * u + 1.97102833525523411709e-1) * u + 1.87648584092575249293e-2) * u
            + 6.84079380915393090172e-4) * u + 1.15138826111884280931e-5) * u + 9.82852443688422223854e-8) * u
            + 4.45344415861750144738e-10) * u + 1.08268041139020870318e-12) * u + 1.37555460633261799868e-15) * u
            + 8.36354435630677421531e-19) * u + 1.86958710162783235106e-22;
        let gden = ((((((((((u + 1.47495759925128324529e0) * u + 3.37748989120019970451e-1) * u
            + 2.53603741420338795122e-2) * u + 8.14679107184306179049e-4) * u + 1.27545075667729118702e-5) * u
            + 1.04314589657571990585e-7) * u + 4.60680728146520428211e-10) * u + 1.10273215066240270757e-12) * u
            + 1.38796531259578871258e-15) * u + 8.39158816283118707363e-19) * u + 1.86958710162783236342e-22;
        let f = 1.0 - u * fnum / fden;
        let g = gnum / (t * gden);
        let ph = 0.5 * PI * (x2 - 4.0 * floor(0.25 * x2));
        let sn = sin(ph);
        let cs = cos(ph);
        let pt = PI * ax;
        r = vec2<f32>(0.5 + (f * sn - g * cs) / pt, 0.5 - (f * cs + g * sn) / pt);
    }
    return select(r, -r, x < 0.0);
}

// The single-slit pattern at q of a strip with edges ql < qr and Fresnel scale s > 0, relative
// to the open beam (the twin's slit_intensity).
fn slit_intensity(q: f32, ql: f32, qr: f32, s: f32) -> f32 {
    let d = fresnel_cs((qr - q) / s) - fresnel_cs((ql - q) / s);
    return 0.5 * dot(d, d);
}

// Chord of the pixel rectangle along a strip at across coordinate q, within [t0, t1]; f is the
// footprint (au, av, bu, bv): the strip's across and along axes on the rectangle's u and v.
fn chord(f: vec4<f32>, q: f32, t0: f32, t1: f32) -> f32 {
    let m1 = -q * f.x / f.z;
    let r1 = p.half_active_length / abs(f.z);
    let m2 = -q * f.y / f.w;
    let r2 = p.half_active_height / abs(f.w);
    return max(min(min(m1 + r1, m2 + r2), t1) - max(max(m1 - r1, m2 - r2), t0), 0.0);
}

// The integrand at q: pattern times chord (chord alone for the geometric box, s = 0).
fn strip_integrand(f: vec4<f32>, q: f32, ql: f32, qr: f32, s: f32, t0: f32, t1: f32) -> f32 {
    let ch = chord(f, q, t0, t1);
    if s > 0.0 {
        return slit_intensity(q, ql, qr, s) * ch;
    }
    return ch;
}

// 8-point Gauss–Legendre rule of the integrand over [a, b], unrolled (no loop back edges).
fn gauss8(f: vec4<f32>, a: f32, b: f32, ql: f32, qr: f32, s: f32, t0: f32, t1: f32) -> f32 {
    let m = 0.5 * (a + b);
    let r = 0.5 * (b - a);
    var sum = 0.0;
    sum += 0.3626837833783620 * (strip_integrand(f, m - r * 0.1834346424956498, ql, qr, s, t0, t1)
        + strip_integrand(f, m + r * 0.1834346424956498, ql, qr, s, t0, t1));
    sum += 0.3137066458778873 * (strip_integrand(f, m - r * 0.5255324099163290, ql, qr, s, t0, t1)
        + strip_integrand(f, m + r * 0.5255324099163290, ql, qr, s, t0, t1));
    sum += 0.2223810344533745 * (strip_integrand(f, m - r * 0.7966664774136267, ql, qr, s, t0, t1)
        + strip_integrand(f, m + r * 0.7966664774136267, ql, qr, s, t0, t1));
    sum += 0.1012285362903763 * (strip_integrand(f, m - r * 0.9602898564975363, ql, qr, s, t0, t1)
        + strip_integrand(f, m + r * 0.9602898564975363, ql, qr, s, t0, t1));
    return r * sum;
}

// Most panels on one piece, unrolled in piece_integral: keep in sync with MAX_PANELS in
// src/cpu/render/fresnel.rs.
const MAX_PANELS: f32 = 4.0;

// The twin's panels and their Gauss–Legendre rules over one piece [c, d] of a strip w wide:
// one panel a fringe of the pattern's fastest beat (w (d - c) / (2 s^2) of them), at most 4.
fn piece_integral(f: vec4<f32>, c: f32, d: f32, ql: f32, qr: f32, s: f32, t0: f32, t1: f32) -> f32 {
    var n = 1u;
    if s > 0.0 {
        n = u32(clamp(ceil((qr - ql) * (d - c) / (2.0 * s * s)), 1.0, MAX_PANELS));
    }
    let h = (d - c) / f32(n);
    var b = d;
    if n > 1u {
        b = c + h;
    }
    var sum = gauss8(f, c, b, ql, qr, s, t0, t1);
    if n > 1u {
        b = d;
        if n > 2u {
            b = c + 2.0 * h;
        }
        sum += gauss8(f, c + h, b, ql, qr, s, t0, t1);
    }
    if n > 2u {
        b = d;
        if n > 3u {
            b = c + 3.0 * h;
        }
        sum += gauss8(f, c + 2.0 * h, b, ql, qr, s, t0, t1);
    }
    if n > 3u {
        sum += gauss8(f, c + 3.0 * h, d, ql, qr, s, t0, t1);
    }
    return sum;
}

// The twin's strip_integral: the pattern of a strip (edges ql < qr, scale s) times the pixel's
// chords within [t0, t1], over the chord's three linear parts, each cut at the strip's edges and
// truncated to the window [ql - K s, qr + K s]. Loops: 3 + 3 * 3 back edges.
fn strip_integral(f: vec4<f32>, ql: f32, qr: f32, s: f32, t0: f32, t1: f32) -> f32 {
    let ea = p.half_active_length * abs(f.x);
    let eb = p.half_active_height * abs(f.y);
    let e = ea + eb;
    let e2 = abs(ea - eb);
    let win = FRESNEL_WINDOW * s;
    let lo = max(-e, ql - win);
    let hi = min(e, qr + win);
    if !(lo < hi && t0 < t1) {
        return 0.0;
    }
    var sum = 0.0;
    for (var k = 0u; k < 3u; k++) {
        var b0 = e2;
        var b1 = e;
        if k == 0u {
            b0 = -e;
            b1 = -e2;
        } else if k == 1u {
            b0 = -e2;
            b1 = e2;
        }
        let a = max(b0, lo);
        let b = min(b1, hi);
        if !(a < b) {
            continue;
        }
        for (var j = 0u; j < 3u; j++) {
            var c = max(a, qr);
            var d = b;
            if j == 0u {
                c = a;
                d = min(b, ql);
            } else if j == 1u {
                c = max(a, ql);
                d = min(b, qr);
            }
            if c < d && (s > 0.0 || j == 1u) {
                sum += piece_integral(f, c, d, ql, qr, s, t0, t1);
            }
        }
    }
    return sum;
}

// Whether the pixel bounds +-e meet box b widened across by (wx, wy).
fn meets(b: vec4<f32>, wx: f32, wy: f32, e: vec2<f32>) -> bool {
    return !(b.y + wx < -e.x || b.x - wx > e.x || b.w + wy < -e.y || b.z - wy > e.y);
}

// The twin's lit_area_fresnel: every strip's pattern over the pixel's chords, the crossings
// counted once by subtracting (I_x 1_y + 1_x I_y) / 2. One loop over the twin's 12 terms in its
// order: +x0, +x1, +y0, -x0y0 (x part, y part), -x1y0 (x, y), +y1, -x0y1 (x, y), -x1y1 (x, y).
fn lit_area_fresnel(c: vec2<f32>, e: vec2<f32>, ray: vec4<f32>, depth: f32) -> f32 {
    let ox = -depth * p.h * ray.x - c.x;
    let oy = -depth * p.h * ray.y - c.y;
    let w = p.slit_half_width;
    let l = p.slit_half_length;
    let x0 = vec4<f32>(-p.d_x + ox - w, -p.d_x + ox + w, oy - l, oy + l);
    let x1 = vec4<f32>(p.d_x + ox - w, p.d_x + ox + w, oy - l, oy + l);
    let y0 = vec4<f32>(ox - l, ox + l, -p.d_y + oy - w, -p.d_y + oy + w);
    let y1 = vec4<f32>(ox - l, ox + l, p.d_y + oy - w, p.d_y + oy + w);
    let path = depth * p.h * sqrt(1.0 + ray.x * ray.x + ray.y * ray.y);
    let sx = sqrt(0.5 * ray.w * path * (1.0 + ray.x * ray.x));
    let sy = sqrt(0.5 * ray.w * path * (1.0 + ray.y * ray.y));
    let wx = FRESNEL_WINDOW * sx;
    let wy = FRESNEL_WINDOW * sy;
    // The twin's sum of no terms when no strip comes near the pixel.
    if !(meets(x0, wx, 0.0, e) || meets(x1, wx, 0.0, e) || meets(y0, 0.0, wy, e) || meets(y1, 0.0, wy, e)) {
        return 0.0;
    }
    let fx = vec4<f32>(p.cos_psi, -p.sin_psi, p.sin_psi, p.cos_psi);
    let fy = vec4<f32>(p.sin_psi, p.cos_psi, p.cos_psi, -p.sin_psi);
    var area = 0.0;
    for (var k = 0u; k < 12u; k++) {
        // The term's strip (x: across x; y: across y) and the box whose along range it takes.
        var xs = x0;
        var ys = y0;
        var along = x0;
        var is_x = true;
        var sign = 1.0;
        switch k {
            case 0u: { xs = x0; along = x0; }
            case 1u: { xs = x1; along = x1; }
            case 2u: { ys = y0; along = y0; is_x = false; }
            case 3u: { xs = x0; along = crossing(x0, y0); sign = -0.5; }
            case 4u: { ys = y0; along = crossing(x0, y0); is_x = false; sign = -0.5; }
            case 5u: { xs = x1; along = crossing(x1, y0); sign = -0.5; }
            case 6u: { ys = y0; along = crossing(x1, y0); is_x = false; sign = -0.5; }
            case 7u: { ys = y1; along = y1; is_x = false; }
            case 8u: { xs = x0; along = crossing(x0, y1); sign = -0.5; }
            case 9u: { ys = y1; along = crossing(x0, y1); is_x = false; sign = -0.5; }
            case 10u: { xs = x1; along = crossing(x1, y1); sign = -0.5; }
            default: { ys = y1; along = crossing(x1, y1); is_x = false; sign = -0.5; }
        }
        if sign < 0.0 && !(along.x < along.y && along.z < along.w) {
            continue;
        }
        if is_x {
            if meets(along, wx, 0.0, e) {
                area += sign * strip_integral(fx, xs.x, xs.y, sx, along.z, along.w);
            }
        } else if meets(along, 0.0, wy, e) {
            area += sign * strip_integral(fy, ys.z, ys.w, sy, along.x, along.y);
        }
    }
    return area;
}

// Pixel m's active-area centre (xy) and responsivity (z): split array, gaps, warped edge pixels.
fn pixel_centre(m: u32) -> vec3<f32> {
    let chip2 = m >= p.chip_pixels;
    var tau = f32(m) * p.pitch;
    var g = 0.0;
    if chip2 {
        tau = f32(m) * p.pitch + p.gap_long;
        g = p.gap_trans;
    }
    var response = 1.0;
    if m + 1u == p.chip_pixels || m == p.chip_pixels {
        if chip2 {
            tau += p.edge_shift;
        } else {
            tau += -p.edge_shift;
        }
        response = p.edge_response;
    }
    return vec3<f32>(
        p.rho_x + tau * p.cos_psi - g * p.sin_psi,
        p.rho_y + tau * p.sin_psi + g * p.cos_psi,
        response,
    );
}

// Smooth stray-light profile over the array (broad, brightest mid-array).
fn stray_profile(m: u32, pixels: u32) -> f32 {
    let x = (f32(m) + 0.5) / f32(pixels) - 0.5;
    return 0.75 + 0.25 * cos(PI * x);
}

// The expected electrons of pixel m for the unit sun vector s: every ray's lit area, direct then
// ghost, then the stray background. With `cached` the rays come from workgroup memory, else each
// is computed here; the values and their order are the same either way.
fn render_pixel(s: vec3<f32>, m: u32, rect: array<vec2<f32>, 4>, e: vec2<f32>, cached: bool) -> f32 {
    let pc = pixel_centre(m);
    let c = pc.xy;
    var depths = 1u;
    if p.ghost_gain > 0.0 {
        depths = 2u;
    }
    var lit = 0.0;
    for (var i = 0u; i < p.n_disc; i++) {
        var ray: vec4<f32>;
        if cached {
            ray = rays[i];
        } else {
            ray = disc_ray(s, disc[p.disc_offset + i]);
        }
        if ray.z == 0.0 {
            continue;
        }
        for (var k = 0u; k < depths; k++) {
            if k == 0u {
                lit += ray.z * lit_area(rect, c, e, ray, 1.0);
            } else {
                lit += p.ghost_gain * ray.z * lit_area(rect, c, e, ray, 3.0);
            }
        }
    }
    let area = 4.0 * p.half_active_length * p.half_active_height;
    let stray = p.stray_fraction * s.z * stray_profile(m, p.pixels);
    return p.signal_e * pc.z * (lit / area + stray);
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let frame = wid.y * nwg.x + wid.x;
    // Every thread reaches the barrier (it needs uniform control flow); a frame past the batch
    // or an invalid sun vector only skips the work.
    let in_batch = frame < blocks[0].n_frames;
    var sun = vec4<f32>(0.0, 0.0, 1.0, 0.0);
    if in_batch {
        sun = suns[frame];
    }
    p = blocks[min(bitcast<u32>(sun.w), MAX_BLOCKS - 1u)];
    let base = frame * p.pixels;
    let n = sqrt(sun.x * sun.x + sun.y * sun.y + sun.z * sun.z);
    let valid = in_batch && n > 0.0 && sun.z > 0.0;
    let s = vec3<f32>(sun.x / n, sun.y / n, sun.z / n);

    // The pixel rectangle relative to its centre, and its axis-aligned half extents.
    let hl = p.half_active_length;
    let hh = p.half_active_height;
    let u = vec2<f32>(p.cos_psi, p.sin_psi);
    let v = vec2<f32>(-p.sin_psi, p.cos_psi);
    let rect = array<vec2<f32>, 4>(
        vec2<f32>(-1.0 * hl * u.x + -1.0 * hh * v.x, -1.0 * hl * u.y + -1.0 * hh * v.y),
        vec2<f32>(1.0 * hl * u.x + -1.0 * hh * v.x, 1.0 * hl * u.y + -1.0 * hh * v.y),
        vec2<f32>(1.0 * hl * u.x + 1.0 * hh * v.x, 1.0 * hl * u.y + 1.0 * hh * v.y),
        vec2<f32>(-1.0 * hl * u.x + 1.0 * hh * v.x, -1.0 * hl * u.y + 1.0 * hh * v.y),
    );
    let e = vec2<f32>(hl * abs(u.x) + hh * abs(v.x), hl * abs(u.y) + hh * abs(v.y));

    // The barrier stays out of loops and branches: p is the same for the whole workgroup (one
    // frame), but a private variable is not uniform to the analysis.
    let cached = p.n_disc <= TILE;
    if cached && valid {
        for (var i = lid; i < p.n_disc; i += WG) {
            rays[i] = disc_ray(s, disc[p.disc_offset + i]);
        }
    }
    workgroupBarrier();
    if !in_batch {
        return;
    }
    for (var m = lid; m < p.pixels; m += WG) {
        if valid {
            out[base + m] = render_pixel(s, m, rect, e, cached);
        } else {
            out[base + m] = 0.0;
        }
    }
}
