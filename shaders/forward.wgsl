// Forward sensor model in f32: sun vector -> four logical peak positions.
// Mirrors Sensor::forward (src/sensor/geometry.rs) step by step; the CPU twin is src/cpu/forward.rs.
// The host precomputes every derived constant in f64 (src/gpu/forward.rs, ForwardParams::new) so
// that each peak is m = scale * slope + offset, one multiply-add in f32.

// Keep in sync with ForwardParams in src/gpu/forward.rs.
struct ForwardParams {
    // Rotation by phi folded with 1/n (eq 2.2): (cos/n, sin/n, -sin/n, cos/n).
    rot: vec4<f32>,
    // Per peak [x1, x2, y1, y2]: pixels per unit glass slope (same on both chips).
    scale: vec4<f32>,
    // Per peak: chip-1 pixel at zero slope.
    offset1: vec4<f32>,
    // Per peak: chip-2 pixel at zero slope (gaps included).
    offset2: vec4<f32>,
    // (cos fov, sin fov, 0, 0).
    fov: vec4<f32>,
    // (chip edge = chip_pixels - 0.5, array end = pixels - 0.5, overlap_px, 0).
    limits: vec4<f32>,
    // (number of sun vectors in this dispatch, 0, 0, 0).
    count: vec4<u32>,
}

// Keep in sync with ForwardOut in src/gpu/forward.rs.
struct ForwardOut {
    m: array<f32, 4>,
    // Bit k set: peak k lies on chip 2.
    chip: u32,
    status: u32,
    // Physical peaks (4, or 3 when an x and a y peak overlap); 0 on error.
    count: u32,
    // Bits 0..3: overlapping pairs, bit 2 i + (j - 2); bits 8..10: failing peak for off_array/in_gap.
    detail: u32,
}

// Status codes, in sync with STATUS_* in src/gpu/forward.rs.
const STATUS_OK: u32 = 0u;
const STATUS_INVALID_INPUT: u32 = 1u;
const STATUS_BEHIND_SENSOR: u32 = 2u;
const STATUS_OUT_OF_FOV: u32 = 3u;
const STATUS_OFF_ARRAY: u32 = 4u;
const STATUS_IN_GAP: u32 = 5u;

@group(0) @binding(0) var<uniform> params: ForwardParams;
@group(0) @binding(1) var<storage, read> suns: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> out: array<ForwardOut>;

fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn failed(status: u32, peak: u32, m_bad: f32) -> ForwardOut {
    var r: ForwardOut;
    r.m = array<f32, 4>(0.0, 0.0, 0.0, 0.0);
    if status == STATUS_OFF_ARRAY {
        r.m[peak] = m_bad;
    }
    r.chip = 0u;
    r.status = status;
    r.count = 0u;
    if status == STATUS_OFF_ARRAY || status == STATUS_IN_GAP {
        r.detail = peak << 8u;
    } else {
        r.detail = 0u;
    }
    return r;
}

fn forward(v: vec3<f32>) -> ForwardOut {
    // check_sun: finite, non-zero, in front, inside the field of view.
    if !(is_finite(v.x) && is_finite(v.y) && is_finite(v.z)) {
        return failed(STATUS_INVALID_INPUT, 0u, 0.0);
    }
    let big = max(max(abs(v.x), abs(v.y)), abs(v.z));
    if big == 0.0 {
        return failed(STATUS_INVALID_INPUT, 0u, 0.0);
    }
    let w = v / big; // no overflow or underflow in the length below
    let s = w / length(w);
    if s.z <= 0.0 {
        return failed(STATUS_BEHIND_SENSOR, 0u, 0.0);
    }
    // zeta = atan2(hypot, z) > fov  <=>  hypot cos(fov) - z sin(fov) > 0 (both angles in [0, pi]).
    let hyp = length(s.xy);
    if hyp * params.fov.x - s.z * params.fov.y > 0.0 {
        return failed(STATUS_OUT_OF_FOV, 0u, 0.0);
    }

    // glass_slopes: rotate by phi, refract (eq 2.2), slope of the ray inside the glass.
    let sx = params.rot.x * s.x + params.rot.y * s.y;
    let sy = params.rot.z * s.x + params.rot.w * s.y;
    let sz = sqrt(1.0 - sx * sx - sy * sy);
    let t = vec4<f32>(sx / sz, sx / sz, sy / sz, sy / sz);

    // strip_lines + crossing + locate, per peak.
    let m1 = params.scale * t + params.offset1;
    let m2 = params.scale * t + params.offset2;
    let edge = params.limits.x;
    let end = params.limits.y;
    var r: ForwardOut;
    r.chip = 0u;
    for (var k = 0u; k < 4u; k++) {
        if m1[k] < -0.5 {
            return failed(STATUS_OFF_ARRAY, k, m1[k]);
        }
        if m1[k] < edge {
            r.m[k] = m1[k];
            continue;
        }
        if m2[k] < edge {
            return failed(STATUS_IN_GAP, k, 0.0);
        }
        if m2[k] > end {
            return failed(STATUS_OFF_ARRAY, k, m2[k]);
        }
        r.m[k] = m2[k];
        r.chip |= 1u << k;
    }

    // overlaps: x/y pairs closer than overlap_px, at most two.
    var pairs = 0u;
    var n = 0u;
    for (var i = 0u; i < 2u; i++) {
        for (var j = 2u; j < 4u; j++) {
            if abs(r.m[i] - r.m[j]) < params.limits.z && n < 2u {
                pairs |= 1u << (2u * i + (j - 2u));
                n += 1u;
            }
        }
    }
    r.status = STATUS_OK;
    r.count = 4u - n;
    r.detail = pairs;
    return r;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if i >= params.count.x {
        return;
    }
    out[i] = forward(suns[i].xyz);
}
