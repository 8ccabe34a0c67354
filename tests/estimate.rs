//! Estimation end to end: model-matched frames, rendered frames, statuses, the CLI.

use suncal::detect::Layout;
use suncal::estimate::report::accuracy;
use suncal::estimate::{estimate_frames, Algorithm, EstimateOptions, Status};
use suncal::fieldpoints::annulus_points;
use suncal::gpu::Engine;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::Sensor;

fn rendered(sensor: &Sensor, noise: bool, n: usize) -> (Vec<[f64; 3]>, Vec<f32>) {
    let pts = annulus_points(n, 12, 70f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).collect();
    let r = Renderer::new(sensor, RenderOptions { noise, optics_only: false, sample_scale: 1 }, 1);
    let f = r.render_cpu(0, &suns);
    let frames = if noise { f.counts.iter().map(|&c| c as f32).collect() } else { f.ideal };
    (suns, frames)
}

#[test]
fn scratch_study() {
    let s = Sensor::ss411();
    for noise in [false, true] {
        let (suns, frames) = rendered(&s, noise, 800);
        for alg in Algorithm::ALL {
            let mut o = EstimateOptions::new(&s, alg);
            o.noise.quantised = noise;
            let t = std::time::Instant::now();
            let r = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
            let rep = accuracy(alg.name(), &r, &suns);
            eprintln!("noise {noise} {:.3}s\n{}", t.elapsed().as_secs_f64(), rep.text());
        }
    }
    let _ = (Layout::new(&s), Status::Ok);
}

#[test]
fn scratch_positions() {
    let s = Sensor::ss411();
    let pts = annulus_points(800, 12, 70f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).collect();
    for optics in [true, false] {
        let r = Renderer::new(&s, RenderOptions { noise: false, optics_only: optics, sample_scale: 1 }, 1);
        let frames = r.render_cpu(0, &suns).ideal;
        for alg in Algorithm::ALL {
            let mut o = EstimateOptions::new(&s, alg);
            o.noise.quantised = false;
            let res = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
            let mut errs = [vec![], vec![], vec![], vec![]];
            let mut worst = (0.0, 0usize, 0usize);
            for (i, (r, s0)) in res.iter().zip(&suns).enumerate() {
                let Some(m) = r.m else { continue };
                let t = s.forward(*s0).unwrap().positions();
                for k in 0..4 {
                    let e: f64 = m[k] - t[k];
                    errs[k].push(e);
                    if e.abs() > worst.0 { worst = (e.abs(), i, k); }
                }
            }
            let st = |v: &Vec<f64>| { let n = v.len() as f64; let m = v.iter().sum::<f64>() / n; let r = (v.iter().map(|e| e * e).sum::<f64>() / n).sqrt(); format!("mean {m:+.4} rms {r:.4}") };
            eprintln!("optics_only {optics} {:<12} x1 {} | x2 {} | y1 {} | y2 {} | worst {:.3} frame {} peak {} truth {:?}", alg.name(), st(&errs[0]), st(&errs[1]), st(&errs[2]), st(&errs[3]), worst.0, worst.1, worst.2, s.forward(suns[worst.1]).unwrap().positions());
        }
    }
}

#[test]
fn scratch_diverged() {
    use suncal::estimate::{prepare, nlsq::Nlsq, FrameContext};
    let s = Sensor::ss411();
    let (suns, frames) = rendered(&s, false, 800);
    let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
    o.noise.quantised = false;
    let res = estimate_frames(&s, &frames, &o, &Engine::Cpu).unwrap();
    let layout = Layout::new(&s);
    let n = Nlsq::new(layout, &o);
    for (i, r) in res.iter().enumerate() {
        if r.status == Status::Ok { continue; }
        let f = &frames[i * 256..(i + 1) * 256];
        let p = prepare(f, &layout, &o, &mut Vec::new()).unwrap();
        let setup = n.setup(&FrameContext { frame: f, prep: &p });
        let out = suncal::cpu::nlsq::fit_frame(&n.params, &setup, f);
        eprintln!("frame {i} {:?} truth {:?}\n match {:?}\n setup {:?}\n out {:?}", r.status, s.forward(suns[i]).unwrap().positions(), p.matched, setup, out);
    }
}

#[test]
fn scratch_crlb() {
    use suncal::estimate::crlb::model_matched_study;
    use suncal::estimate::synth::SynthSpec;
    use suncal::estimate::NoiseModel;
    let s = Sensor::ss411();
    let pts = annulus_points(200, 12, 70f64.to_radians()).unwrap();
    let suns: Vec<[f64; 3]> = pts.iter().map(|p| p.s0).filter(|&s0| s.forward(s0).map(|p| p.physical_count() == 4).unwrap_or(false)).collect();
    for quantised in [false, true] {
        let mut noise = NoiseModel::from_sensor(&s);
        noise.quantised = quantised;
        let t = std::time::Instant::now();
        let rows = model_matched_study(&s, &SynthSpec::default(), &noise, &suns, 20, 7, &Algorithm::ALL);
        for r in rows { eprintln!("q {quantised} {:?}", r); }
        eprintln!("{:.2}s", t.elapsed().as_secs_f64());
    }
    let mut o = EstimateOptions::new(&s, Algorithm::Nlsq);
    o.nlsq.weighted = false;
    let _ = o;
}

#[test]
fn scratch_lp_iters() {
    use suncal::estimate::synth::{self, SynthSpec};
    use suncal::estimate::width_model::WidthModel;
    let s = Sensor::ss411();
    let layout = Layout::new(&s);
    let pts = annulus_points(200, 12, 70f64.to_radians()).unwrap();
    for iters in [1u32, 2, 3, 5, 10, 20] {
        for alg in [Algorithm::LinearPhase, Algorithm::Centroid, Algorithm::Nlsq] {
            let mut o = EstimateOptions::new(&s, alg);
            o.linear_phase.iterations = iters;
            o.noise.quantised = false;
            let mut worst: f64 = 0.0; let mut ss = 0.0; let mut n = 0;
            for p in &pts {
                let Ok(t) = synth::truth(&s, &SynthSpec::default(), p.s0) else { continue };
                if s.forward(p.s0).unwrap().physical_count() != 4 { continue; }
                let f: Vec<f32> = synth::expected_frame(&layout, &WidthModel::default(), t.u, t.amp, 70.0).iter().map(|&v| v as f32).collect();
                let r = estimate_frames(&s, &f, &o, &Engine::Cpu).unwrap()[0];
                let Some(m) = r.m else { eprintln!("{:?}", r.status); continue };
                for k in 0..4 { let e = m[k] - t.m[k]; worst = worst.max(e.abs()); ss += e * e; n += 1; }
            }
            eprintln!("iters {iters} {:<12} worst {worst:.2e} rms {:.2e}", alg.name(), (ss / n as f64).sqrt());
        }
    }
}
