//! Physically based frame renderer: the solar disc ray-traced through the slit mask and the
//! glass onto the split array (stage `render`), then the detector (stage `detector`).
//! Physics and defaults are documented in `docs/render.md`.
//!
//! Both stages exist as WGSL (`shaders/render.wgsl`, `shaders/detector.wgsl`) and as CPU twins
//! (`src/cpu/render.rs`, `src/cpu/detector.rs`) taking the same `#[repr(C)]` parameter blocks.

pub mod run;

use crate::sensor::{Sensor, Source};
use crate::stages::detector::{DetectorParams, FLAG_READ, FLAG_SHOT};
use crate::stages::render::{DiscSample, OpticsParams, DIFFRACTION_FRESNEL, DIFFRACTION_NONE};

/// What to render: the physical switches of one run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Random draws on (shot, read noise) — off gives the ideal frame only.
    pub noise: bool,
    /// Direct light only: no stray light, ghost, gain pattern, dark charge or bias.
    pub optics_only: bool,
    /// Multiplies the disc sample counts (convergence studies).
    pub sample_scale: u32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { noise: true, optics_only: false, sample_scale: 1 }
    }
}

impl OpticsParams {
    /// The optics parameters of `sensor` for `opts`.
    pub fn new(sensor: &Sensor, opts: &RenderOptions, n_disc: u32, n_frames: u32) -> OpticsParams {
        let d = &sensor.detector;
        let (sp, cp) = sensor.phi.sin_cos();
        let (ss, cs) = sensor.psi.sin_cos();
        let r0 = ((sensor.n_glass - 1.0) / (sensor.n_glass + 1.0)).powi(2);
        let direct_only = opts.optics_only;
        OpticsParams {
            cos_phi: cp as f32,
            sin_phi: sp as f32,
            n_glass: sensor.n_glass as f32,
            h: sensor.h as f32,
            d_x: sensor.d_x as f32,
            d_y: sensor.d_y as f32,
            slit_half_width: (0.5 * sensor.slits.width) as f32,
            slit_half_length: (0.5 * sensor.slits.length) as f32,
            rho_x: sensor.rho_x as f32,
            rho_y: sensor.rho_y as f32,
            cos_psi: cs as f32,
            sin_psi: ss as f32,
            pitch: sensor.pixel_pitch as f32,
            gap_long: sensor.gap_long as f32,
            gap_trans: sensor.gap_trans as f32,
            half_active_length: (0.5 * sensor.pixel.active_length) as f32,
            half_active_height: (0.5 * sensor.pixel.active_height) as f32,
            signal_e: d.signal_e as f32,
            ghost_gain: if direct_only { 0.0 } else { d.ghost_fraction as f32 },
            stray_fraction: if direct_only { 0.0 } else { d.stray_fraction as f32 },
            edge_response: d.edge_response as f32,
            edge_shift: d.edge_shift as f32,
            fresnel_t0: (1.0 - r0) as f32,
            pixels: sensor.pixels,
            chip_pixels: sensor.chip_pixels(),
            n_disc,
            n_frames,
            disc_offset: 0,
            diffraction: if sensor.slits.diffraction == "fresnel" { DIFFRACTION_FRESNEL } else { DIFFRACTION_NONE },
            _pad: [0; 3],
        }
    }
}

impl DetectorParams {
    /// The detector parameters of `sensor` for a run seeded `seed`, frames from `first_id`.
    pub fn new(sensor: &Sensor, opts: &RenderOptions, seed: u64, first_id: u32, n_frames: u32) -> DetectorParams {
        let d = &sensor.detector;
        let k = crate::philox::key(seed);
        let mut flags = 0;
        if opts.noise && d.shot_noise {
            flags |= FLAG_SHOT;
        }
        if opts.noise && d.read_noise && d.read_noise_e > 0.0 {
            flags |= FLAG_READ;
        }
        let (bias, dark) = if opts.optics_only { (0.0, 0.0) } else { (d.bias_adu, d.dark_e) };
        DetectorParams {
            inv_e_per_adu: (1.0 / d.e_per_adu) as f32,
            bias_adu: bias as f32,
            read_noise_e: d.read_noise_e as f32,
            dark_e: dark as f32,
            full_scale: ((1u32 << d.adc_bits) - 1) as f32,
            key0: k[0],
            key1: k[1],
            first_id,
            pixels: sensor.pixels,
            n_frames,
            flags,
            gain_offset: 0,
            first_frame: 0,
            n_blocks: 1,
            _pad: [0; 2],
        }
    }
}

/// Equal-area stratified disc samples: `rings` annuli of equal area (edges at `R sqrt(j/rings)`),
/// each cut into `sectors` cells, one sample at each cell's area-median point, alternate rings
/// turned by half a sector. Weights carry limb darkening and sum to 1. Each sample also carries
/// one stratified wavelength of the detected spectrum (see [`spectral_indices`]), assigned by a
/// coprime stride so that wavelength and position on the disc are decorrelated.
pub fn disc_samples(source: &Source, n_glass: f64, scale: u32) -> Vec<DiscSample> {
    let radius = 0.5 * source.angular_diameter_deg.to_radians();
    let (rings, sectors) = (source.rings * scale, source.sectors * scale);
    let mut out = Vec::with_capacity((rings * sectors) as usize);
    let lambda = (mean_wavelength_nm(source.temperature_k) * 1e-9) as f32;
    for j in 0..rings {
        let rho = ((j as f64 + 0.5) / rings as f64).sqrt();
        let mu = (1.0 - rho * rho).max(0.0).sqrt();
        let w = 1.0 - source.limb_darkening * (1.0 - mu);
        for k in 0..sectors {
            let turn = if j % 2 == 1 { 0.5 } else { 0.0 };
            let th = std::f64::consts::TAU * (k as f64 + 0.5 + turn) / sectors as f64;
            let (a, b) = ((radius * rho * th.cos()) as f32, (radius * rho * th.sin()) as f32);
            out.push(DiscSample { a, b, weight: w as f32, n: n_glass as f32, lambda, _pad: [0.0; 3] });
        }
    }
    if source.dispersion == "bk7" {
        let idx = spectral_samples(source.temperature_k, n_glass, out.len());
        let stride = coprime_stride(out.len());
        for (j, s) in out.iter_mut().enumerate() {
            let (nm, n) = idx[(j * stride) % idx.len()];
            (s.n, s.lambda) = (n as f32, (nm * 1e-9) as f32);
        }
    }
    let total: f64 = out.iter().map(|s| s.weight as f64).sum();
    for s in &mut out {
        s.weight = (s.weight as f64 / total) as f32;
    }
    out
}

/// The fixed-pattern gain of one physical sensor (PRNU), keyed by its serial seed so it is the
/// same in every dataset: `1 + prnu * z`, z standard normal from Philox (frame id u32::MAX).
pub fn gain_pattern(sensor: &Sensor, optics_only: bool) -> Vec<f32> {
    pattern(sensor, optics_only, sensor.detector.prnu, 0)
}

/// The fixed-pattern dark charge of one physical sensor (DSNU) as factors of `dark_e`:
/// `max(0, 1 + dsnu * z)`, z standard normal from the same Philox block as the gain pattern's
/// (its other two uniforms), so the two patterns are independent and both keyed by the serial seed.
pub fn dark_pattern(sensor: &Sensor, optics_only: bool) -> Vec<f32> {
    pattern(sensor, optics_only, sensor.detector.dsnu, 2)
}

/// What the detector stage's gain table holds for one sensor: the gain pattern, then the dark
/// pattern, `2 * pixels` entries (`DetectorParams::gain_offset` points at the first).
pub fn fixed_pattern(sensor: &Sensor, optics_only: bool) -> Vec<f32> {
    let mut t = gain_pattern(sensor, optics_only);
    t.extend(dark_pattern(sensor, optics_only));
    t
}

/// `max(0, 1 + rms * z)` per pixel, z from uniforms `first`, `first + 1` of the pixel's Philox
/// block keyed by the serial seed; all ones with `optics_only` or `rms == 0`.
fn pattern(sensor: &Sensor, optics_only: bool, rms: f64, first: usize) -> Vec<f32> {
    let k = crate::philox::key(sensor.detector.serial_seed);
    (0..sensor.pixels)
        .map(|m| {
            if optics_only || rms == 0.0 {
                return 1.0;
            }
            let u = crate::philox::uniforms4(k, u32::MAX, m, 0);
            let z = crate::philox::box_muller(u[first], u[first + 1]);
            (1.0 + rms * z as f64).max(0.0) as f32
        })
        .collect()
}

pub use crate::stages::render::pack_suns;

/// BK7 refraction index at `um` micrometres (Schott Sellmeier coefficients).
pub fn n_bk7(um: f64) -> f64 {
    let l2 = um * um;
    let t = 1.039_612_12 * l2 / (l2 - 0.006_000_698_67)
        + 0.231_792_344 * l2 / (l2 - 0.020_017_914_4)
        + 1.010_469_45 * l2 / (l2 - 103.560_653);
    (1.0 + t).sqrt()
}

/// Relative quantum efficiency of a TSL1401-class silicon photodiode (normalised to 1 at 800 nm;
/// assumption: a typical front-illuminated silicon curve, zero outside 350–1100 nm).
pub fn silicon_qe(nm: f64) -> f64 {
    const T: [(f64, f64); 9] = [
        (350.0, 0.0),
        (400.0, 0.30),
        (500.0, 0.55),
        (600.0, 0.75),
        (700.0, 0.90),
        (800.0, 1.0),
        (900.0, 0.85),
        (1000.0, 0.45),
        (1100.0, 0.0),
    ];
    if nm <= T[0].0 || nm >= T[8].0 {
        return 0.0;
    }
    let i = T.iter().position(|&(x, _)| x > nm).unwrap_or(8);
    let ((x0, y0), (x1, y1)) = (T[i - 1], T[i]);
    y0 + (y1 - y0) * (nm - x0) / (x1 - x0)
}

/// Detected photon spectrum: blackbody photon radiance at `t_k` times silicon QE (unnormalised).
pub fn detected_spectrum(nm: f64, t_k: f64) -> f64 {
    let l = nm * 1e-9;
    let x = 1.438_776_9e-2 / (l * t_k); // h c / (lambda k T)
    silicon_qe(nm) / (l.powi(4) * x.exp_m1())
}

/// `count` equally weighted glass indices at the stratified quantiles of the detected spectrum,
/// shifted so their weighted mean is `n_glass`: the sensor file's index is the band-effective
/// index the geometric model uses, BK7's Sellmeier curve gives the spread about it.
pub fn spectral_indices(t_k: f64, n_glass: f64, count: usize) -> Vec<f64> {
    spectral_samples(t_k, n_glass, count).into_iter().map(|(_, n)| n).collect()
}

/// The detected spectrum's photon-weighted mean wavelength \[nm\]: the one wavelength of
/// monochromatic renders (`dispersion = "none"`), which diffraction needs.
pub fn mean_wavelength_nm(t_k: f64) -> f64 {
    let (mut sw, mut swl) = (0.0, 0.0);
    for nm in 350..=1100 {
        let w = detected_spectrum(nm as f64, t_k);
        (sw, swl) = (sw + w, swl + w * nm as f64);
    }
    swl / sw
}

/// [`spectral_indices`] with each quantile's wavelength: `(nm, n)` pairs.
pub fn spectral_samples(t_k: f64, n_glass: f64, count: usize) -> Vec<(f64, f64)> {
    let grid: Vec<f64> = (350..=1100).map(|nm| nm as f64).collect();
    let w: Vec<f64> = grid.iter().map(|&nm| detected_spectrum(nm, t_k)).collect();
    let total: f64 = w.iter().sum();
    let n_eff = grid.iter().zip(&w).map(|(&nm, &wi)| n_bk7(nm / 1000.0) * wi).sum::<f64>() / total;
    let mut out = Vec::with_capacity(count);
    let (mut cdf, mut i) = (0.0, 0usize);
    for k in 0..count {
        let q = (k as f64 + 0.5) / count as f64 * total;
        while i + 1 < w.len() && cdf + w[i] < q {
            cdf += w[i];
            i += 1;
        }
        let nm = grid[i] + (q - cdf) / w[i].max(1e-300) - 0.5;
        out.push((nm, n_glass + n_bk7(nm / 1000.0) - n_eff));
    }
    out
}

/// A stride near the golden fraction of `n` that is coprime with it (a full-period permutation).
fn coprime_stride(n: usize) -> usize {
    let gcd = |mut a: usize, mut b: usize| {
        while b != 0 {
            (a, b) = (b, a % b);
        }
        a
    };
    let mut s = ((n as f64 * 0.618_033_988_75) as usize).max(1);
    while gcd(s, n) != 1 {
        s += 1;
    }
    s
}
