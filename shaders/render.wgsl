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

// Keep in sync with OpticsParams in src/render/mod.rs.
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
// DiscSample {a, b, weight, n}, every block's samples end to end.
@group(0) @binding(1) var<storage, read> disc: array<vec4<f32>>;
// Sun vectors, xyz, and w: the frame's block index (its bits, bitcast).
@group(0) @binding(2) var<storage, read> suns: array<vec4<f32>>;
// Electrons, [frame * pixels + m].
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// (tx, ty, irradiance, 0) of the disc samples for this workgroup's frame.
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

// One disc sample d = (a, b, weight, n) around the unit sun vector s: (tx, ty, irradiance, 0).
fn disc_ray(s: vec3<f32>, d: vec4<f32>) -> vec4<f32> {
    // Tangent basis of s: e1 = z x s normalised (x when s is the boresight), e2 = s x e1.
    let l = sqrt(s.x * s.x + s.y * s.y);
    var e1 = vec3<f32>(1.0, 0.0, 0.0);
    if l > 1e-6 {
        e1 = vec3<f32>(-s.y / l, s.x / l, 0.0);
    }
    let e2 = vec3<f32>(s.y * e1.z - s.z * e1.y, s.z * e1.x - s.x * e1.z, s.x * e1.y - s.y * e1.x);
    let r = sqrt(d.x * d.x + d.y * d.y);
    var c = 1.0;
    var k = 1.0;
    if r > 0.0 {
        c = cos(r);
        k = sin(r) / r;
    }
    let dir = vec3<f32>(
        s.x * c + (d.x * e1.x + d.y * e2.x) * k,
        s.y * c + (d.x * e1.y + d.y * e2.y) * k,
        s.z * c + (d.x * e1.z + d.y * e2.z) * k,
    );
    if dir.z <= 0.0 {
        return vec4<f32>(0.0);
    }
    // Snell at this sample's wavelength (the disc table carries the dispersed index).
    let sx = (dir.x * p.cos_phi + dir.y * p.sin_phi) / d.w;
    let sy = (-dir.x * p.sin_phi + dir.y * p.cos_phi) / d.w;
    let sz = sqrt(1.0 - sx * sx - sy * sy);
    let irradiance = d.z * dir.z * fresnel_t(dir.z, p.n_glass) / p.fresnel_t0;
    return vec4<f32>(sx / sz, sy / sz, irradiance, 0.0);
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
// loop over 8 boxes: +x0, +x1, +y0, -x0y0, -x1y0, +y1, -x0y1, -x1y1.
fn lit_area(rect: array<vec2<f32>, 4>, c: vec2<f32>, e: vec2<f32>, ray: vec4<f32>, depth: f32) -> f32 {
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
            let a = clip_area(rect, b);
            if crossed {
                area -= a;
            } else {
                area += a;
            }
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
