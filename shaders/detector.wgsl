// Detector stage of the frame renderer in f32: expected charge, ideal frame [ADU], and the noisy
// ADC counts (Poisson shot noise of photon and dark charge, Gaussian read noise, rounding,
// saturation). Mirrors src/cpu/detector.rs and src/philox.rs operation by operation; the host
// side is src/gpu/render.rs.
//
// One workgroup per frame (2-D grid: frame = wid.y * num_workgroups.x + wid.x), threads striding
// over its pixels. Draws are Philox4x32-10 keyed by (seed; frame id, pixel, 0, 0), so a frame
// does not depend on batching.

// Keep in sync with DetectorParams in src/render/mod.rs.
struct DetectorParams {
    inv_e_per_adu: f32,
    bias_adu: f32,
    read_noise_e: f32,
    dark_e: f32,
    full_scale: f32,
    key0: u32,
    key1: u32,
    first_id: u32,
    pixels: u32,
    n_frames: u32,
    // Bit 0: shot noise, bit 1: read noise.
    flags: u32,
    // First entry of this block's gain pattern in the gain table; its dark pattern follows it.
    gain_offset: u32,
    // Index in the batch of this block's first frame: frame f's id is first_id + f - first_frame.
    first_frame: u32,
    // Blocks in the batch (read from block 0).
    n_blocks: u32,
    _pad0: u32,
    _pad1: u32,
}

// Keep in sync with FLAG_SHOT / FLAG_READ in src/render/mod.rs.
const FLAG_SHOT: u32 = 1u;
const FLAG_READ: u32 = 2u;
// Keep in sync with POISSON_EXACT_BELOW in src/cpu/detector.rs.
const POISSON_EXACT_BELOW: f32 = 30.0;
const TAU: f32 = 6.28318530717958647692;
// Threads per workgroup; keep in sync with DETECTOR_WORKGROUP in src/gpu/render.rs.
const WG: u32 = 64u;

// One parameter block per sensor of the batch, in frame order, at most MAX_BLOCKS (keep in sync
// with src/stages/render.rs); block 0's n_frames and n_blocks describe the batch. A uniform array:
// downlevel devices allow only 4 storage buffers a stage.
const MAX_BLOCKS: u32 = 64u;
@group(0) @binding(0) var<uniform> blocks: array<DetectorParams, MAX_BLOCKS>;
// Every block's fixed patterns end to end: per sensor `pixels` gains, then `pixels` dark-charge
// factors (of dark_e). One table, not two: downlevel allows only 4 storage buffers a stage.
@group(0) @binding(1) var<storage, read> gain: array<f32>;
// Expected electrons from the optics stage, [frame * pixels + m].
@group(0) @binding(2) var<storage, read> electrons: array<f32>;
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> ideal: array<f32>;

// ---- Philox4x32-10 (Salmon et al., SC'11), bit-identical to src/philox.rs ----

const M0: u32 = 0xD2511F53u;
const M1: u32 = 0xCD9E8D57u;
const W0: u32 = 0x9E3779B9u;
const W1: u32 = 0xBB67AE85u;

// (high, low) 32-bit halves of the 64-bit product a * b, from 16-bit halves.
fn mulhilo(a: u32, b: u32) -> vec2<u32> {
    let a_lo = a & 0xffffu;
    let a_hi = a >> 16u;
    let b_lo = b & 0xffffu;
    let b_hi = b >> 16u;
    let ll = a_lo * b_lo;
    let hl = a_hi * b_lo;
    let lh = a_lo * b_hi;
    let hh = a_hi * b_hi;
    // At most 0xffff + 0xffff + 0xfffe0001 = 0xffffffff: no carry lost.
    let mid = (ll >> 16u) + (hl & 0xffffu) + lh;
    let hi = hh + (hl >> 16u) + (mid >> 16u);
    let lo = (mid << 16u) | (ll & 0xffffu);
    return vec2<u32>(hi, lo);
}

fn philox4x32(counter: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = counter;
    var k = key;
    for (var r = 0u; r < 10u; r++) {
        let p0 = mulhilo(M0, c.x);
        let p1 = mulhilo(M1, c.z);
        c = vec4<u32>(p1.x ^ c.y ^ k.x, p1.y, p0.x ^ c.w ^ k.y, p0.y);
        k = vec2<u32>(k.x + W0, k.y + W1);
    }
    return c;
}

// A uniform in (0, 1) from the top 24 bits, exact in f32.
fn uniform01(x: u32) -> f32 {
    return (f32(x >> 8u) + 0.5) * (1.0 / 16777216.0);
}

// ln x for a positive normal x (the twin's philox::ln: Cephes' logf, within 1 ulp). Not the
// builtin log, whose precision Vulkan leaves to the device.
fn ln_f32(x: f32) -> f32 {
    let b = bitcast<u32>(x);
    let m = bitcast<f32>((b & 0x007fffffu) | 0x3f800000u);
    let big = m > 1.41421356237309504880;
    let f = select(m, 0.5 * m, big) - 1.0;
    let e = f32(i32(b >> 23u) - 127 + select(0, 1, big));
    let z = f * f;
    var p = 7.0376836e-2;
    p = p * f - 1.1514610e-1;
    p = p * f + 1.1676999e-1;
    p = p * f - 1.2420141e-1;
    p = p * f + 1.4249323e-1;
    p = p * f - 1.6668058e-1;
    p = p * f + 2.0000715e-1;
    p = p * f - 2.4999994e-1;
    p = p * f + 3.3333331e-1;
    let y = f * z * p + e * -2.1219444e-4 - 0.5 * z;
    return f + y + e * 0.6933594;
}

// cos 2 pi u for u in [0, 1] (the twin's philox::cos_turns): the turn folded exactly to an
// eighth, then Cephes' sinf/cosf polynomials.
fn cos_turns(u: f32) -> f32 {
    let a = select(u, 1.0 - u, u > 0.5);
    let q = select(select(0.0, 1.0, a > 0.125), 2.0, a > 0.375);
    let x = (a - 0.25 * q) * TAU;
    let x2 = x * x;
    let s = x + x * x2 * ((-1.9515296e-4 * x2 + 8.3321609e-3) * x2 - 1.6666655e-1);
    let c = 1.0 - 0.5 * x2 + x2 * x2 * ((2.4433157e-5 * x2 - 1.3887316e-3) * x2 + 4.1666646e-2);
    return select(select(c, -s, q == 1.0), -c, q == 2.0);
}

// A standard normal (the twin's philox::box_muller, the cosine branch of Box–Muller).
fn box_muller_cos(u0: f32, u1: f32) -> f32 {
    return sqrt(-2.0 * ln_f32(u0)) * cos_turns(u1);
}

// Poisson draw of mean lambda: exact inversion below POISSON_EXACT_BELOW, else Cornish–Fisher.
fn poisson(lambda: f32, u: f32, u2: f32) -> f32 {
    if lambda <= 0.0 {
        return 0.0;
    }
    if lambda < POISSON_EXACT_BELOW {
        var k = 0.0;
        var q = exp(-lambda);
        var cdf = q;
        while u > cdf && k < 1000.0 {
            k += 1.0;
            q *= lambda / k;
            cdf += q;
        }
        return k;
    }
    let z = box_muller_cos(u, u2);
    let r = sqrt(lambda);
    let z2 = z * z;
    let w = r * z + (z2 - 1.0) / 6.0 + z * (z2 - 3.0) / (24.0 * r) - z * (2.0 * z2 - 5.0) / (36.0 * r);
    return max(floor(lambda + w + 0.5), 0.0);
}

@compute @workgroup_size(64)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let f = wid.y * nwg.x + wid.x;
    if f >= blocks[0].n_frames {
        return;
    }
    // The frame's block: the last whose first frame is at or before it.
    var b = 0u;
    for (var k = 1u; k < min(blocks[0].n_blocks, MAX_BLOCKS); k++) {
        if blocks[k].first_frame <= f {
            b = k;
        }
    }
    let p = blocks[b];
    let key = vec2<u32>(p.key0, p.key1);
    let id = p.first_id + (f - p.first_frame);
    for (var m = lid; m < p.pixels; m += WG) {
        let i = f * p.pixels + m;
        let lambda = gain[p.gain_offset + m] * electrons[i] + p.dark_e * gain[p.gain_offset + p.pixels + m];
        let x = lambda * p.inv_e_per_adu + p.bias_adu;
        ideal[i] = x;
        if p.flags == 0u {
            counts[i] = u32(clamp(floor(x + 0.5), 0.0, p.full_scale));
            continue;
        }
        let b = philox4x32(vec4<u32>(id, m, 0u, 0u), key);
        let r = vec4<f32>(uniform01(b.x), uniform01(b.y), uniform01(b.z), uniform01(b.w));
        var charge = lambda;
        if (p.flags & FLAG_SHOT) != 0u {
            charge = poisson(lambda, r.x, r.y);
        }
        if (p.flags & FLAG_READ) != 0u {
            charge += p.read_noise_e * box_muller_cos(r.z, r.w);
        }
        counts[i] = u32(clamp(floor(charge * p.inv_e_per_adu + p.bias_adu + 0.5), 0.0, p.full_scale));
    }
}
