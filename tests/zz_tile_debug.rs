use suncal::gpu::{gpu_or_skip};
use suncal::gpu::render::RenderKernel;
use suncal::render::run::Renderer;
use suncal::render::{RenderOptions, pack_suns};
use suncal::sensor::geometry::sun_from_angles;
use suncal::Sensor;
#[test]
fn dbg() {
    let gpu = gpu_or_skip("dbg").unwrap();
    let src = std::fs::read_to_string("/tmp/dbg/render.wgsl").unwrap();
    let k = RenderKernel::from_sources(&gpu, &src, suncal::gpu::render::DETECTOR_WGSL).unwrap();
    let sensor = Sensor::ss411();
    for keep in [64usize, 300, 1000, 1024] { let scale = 4;
    let opts = RenderOptions { noise: false, optics_only: false, sample_scale: scale };
    let mut r = Renderer::new(&sensor, opts, 1); r.disc.truncate(keep); let k = RenderKernel::from_sources(&gpu, &src, suncal::gpu::render::DETECTOR_WGSL).unwrap();
    let suns: Vec<_> = (0..2).map(|i| sun_from_angles(0.05 * i as f64, 0.3 * i as f64)).collect();
    let t = std::time::Instant::now();
    let g = k.run(&gpu, &r, 0, &pack_suns(&suns)).unwrap();
    let tg = t.elapsed();
    let c = r.render_cpu(0, &suns);
    let d = g.ideal.iter().zip(&c.ideal).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    
    eprintln!("keep {keep} scale {scale}: max diff {d} ADU, gpu {tg:?} {:?}", &g.ideal[..4]);
    }
}
