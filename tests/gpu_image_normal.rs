//! GPU (WGSL) vs CPU twin parity of the image-domain normal-equations stage. Skips without an
//! adapter unless `SUNCAL_REQUIRE_GPU=1`.

use suncal::cpu::image_normal::image_normal_main;
use suncal::fieldpoints::annulus_points;
use suncal::gpu::{gpu_or_skip, ImageNormalKernel};
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::stages::image_normal::{
    rows_per_frame, ImageNormalFrame, ImageNormalOut, ImageNormalParams, FRAME_USED, IMAGE_NORMAL_WGSL,
};
use suncal::Sensor;

/// A parameter's setter and its scale (the calibration's scaled units).
type Step = (fn(&mut Sensor, f64), f64);

/// Rows of `n` frames: noisy counts of a gapped sensor, weights from its noise model, the ideal
/// frame of a slightly different sensor and its forward-difference derivatives in rho_x, h and
/// n_glass (scaled as the calibration scales them). Frame 5 is predicted flat (no contrast),
/// frame 9 is unused.
fn rows(n: usize) -> (ImageNormalParams, Vec<ImageNormalFrame>, Vec<f32>) {
    let mut truth = Sensor::ss411();
    truth.gap_long = 25e-6;
    let suns: Vec<[f64; 3]> = annulus_points(n, 6, 65f64.to_radians()).unwrap().iter().map(|p| p.s0).collect();
    let counts = Renderer::new(&truth, RenderOptions::default(), 5).render_cpu(0, &suns).counts;
    let ideal = RenderOptions { noise: false, ..RenderOptions::default() };
    let mut model = truth.clone();
    model.rho_x += 2e-6;
    let pred = Renderer::new(&model, ideal, 0).render_cpu(0, &suns).ideal;
    let steps: [Step; 3] = [(|s, v| s.rho_x += v, 1e-7), (|s, v| s.h += v, 1e-7), (|s, v| s.n_glass += v, 1e-5)];
    let d: Vec<Vec<f32>> = steps
        .iter()
        .map(|(set, step)| {
            let mut s = model.clone();
            set(&mut s, *step);
            let p = Renderer::new(&s, ideal, 0).render_cpu(0, &suns).ideal;
            p.iter().zip(&pred).map(|(a, b)| (a - b) / 1e-3).collect()
        })
        .collect();
    let px = truth.pixels as usize;
    let np = d.len();
    let len = rows_per_frame(np) * px;
    let g = truth.detector.e_per_adu as f32;
    let mut out = vec![0f32; suns.len() * len];
    for f in 0..suns.len() {
        let row = &mut out[f * len..(f + 1) * len];
        for m in 0..px {
            let c = counts[f * px + m] as f32;
            row[m] = c;
            let var = (c - truth.detector.bias_adu as f32).max(0.0) / g + 1.0;
            row[px + m] = 1.0 / var.sqrt();
            row[2 * px + m] = if f == 5 { 100.0 } else { pred[f * px + m] };
            for k in 0..np {
                row[(3 + k) * px + m] = d[k][f * px + m];
            }
        }
    }
    let mut frames = vec![ImageNormalFrame { flags: [FRAME_USED, 0, 0, 0] }; suns.len()];
    frames[9].flags[0] = 0;
    (ImageNormalParams::new(px, np), frames, out)
}

#[test]
fn gpu_matches_cpu_twin_and_chunking_is_invisible() {
    let Some(gpu) = gpu_or_skip("image_normal gpu_matches_cpu_twin") else {
        return;
    };
    let (params, frames, rows) = rows(120);
    let kernel = ImageNormalKernel::new(&gpu, "image_normal.wgsl", IMAGE_NORMAL_WGSL).unwrap();
    let len = params.row_len();
    let g = kernel.run(&gpu, &params, len, &frames, &rows, usize::MAX).unwrap();
    assert_eq!(g, kernel.run(&gpu, &params, len, &frames, &rows, 7).unwrap());
    let mut c = vec![bytemuck::Zeroable::zeroed(); frames.len()];
    image_normal_main(&params, &frames, &rows, &mut c);
    let np = params.counts[1] as usize;
    let (mut worst_jtj, mut worst_jtr, mut worst_rtr) = (0.0f64, 0.0f64, 0.0f64);
    for (i, (g, c)) in g.iter().zip(&c as &[ImageNormalOut]).enumerate() {
        // f32 sums of 256 pixels in the same order; the shader may fuse multiply-adds: entries
        // on the scale sqrt(J_kk J_ll) (and sqrt(J_kk r^T r)) to 1e-5.
        let rtr = c.misc[0] as f64;
        worst_rtr = worst_rtr.max((g.misc[0] as f64 - rtr).abs() / rtr.max(1e-30));
        for k in 0..np {
            for l in 0..np {
                let scale = ((c.jtj[k][k] * c.jtj[l][l]) as f64).sqrt().max(1e-30);
                worst_jtj = worst_jtj.max((g.jtj[k][l] - c.jtj[k][l]).abs() as f64 / scale);
            }
            let scale = (c.jtj[k][k] as f64 * rtr).sqrt().max(1e-30);
            worst_jtr = worst_jtr.max((g.jtr[k] - c.jtr[k]).abs() as f64 / scale);
        }
        assert_eq!(g.misc[3], c.misc[3], "frame {i}: flat flag");
        if i == 9 {
            assert_eq!(*g, bytemuck::Zeroable::zeroed(), "an unused frame's block is zero");
        }
    }
    eprintln!(
        "image_normal: max relative |gpu - cpu| J^T J {worst_jtj:.2e}, J^T r {worst_jtr:.2e}, r^T r {worst_rtr:.2e}"
    );
    assert!(worst_jtj < 1e-5 && worst_jtr < 1e-5 && worst_rtr < 1e-5);
    assert_eq!(c[5].misc[3], suncal::stages::image_normal::OUT_FLAT_PREDICTION, "a flat prediction is flagged");
    assert!(c[5].jtj[0][0] == 0.0 && c[0].jtj[0][0] > 0.0);
}
