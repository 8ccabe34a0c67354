//! `suncal ekf --frames`: the filter fed by sun vectors estimated from rendered frames, beside
//! the geometry-fed filter on the same truths (docs/ekf.md, "Fed by frames").

use super::args::EkfArgs;
use super::out::{check_in_view, print_case, progress, setup_json, write_case, write_sensor_map, Out};
use crate::ekf::frames::{monte_carlo_frames, repeat_directions, FrameFed, FrameSensor, REPEAT_PAIRS};
use crate::ekf::sensors::{Mismatch, SS411_SIGMA_DEG};
use crate::ekf::study::{paired_difference, summarize, FilterSettings, Scenario};
use crate::plot::line_plot;
use crate::progress::Progress;
use crate::Sensor;
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};

/// The true sensor and the one the estimator inverts, with their descriptions.
fn frame_sensors(spec: &str, nominal: Option<&str>) -> Result<(Sensor, Sensor, String, String)> {
    let load = |p: &str| crate::sensor::load_sensor(std::path::Path::new(p)).with_context(|| format!("--frames: {p}"));
    let truth = match spec {
        "ss411" => {
            let m = Mismatch::default();
            let d = format!(
                "built-in mismatch truth: gap_long={} m, gap_trans={} m, n_glass={}",
                m.gap_long, m.gap_trans, m.n_glass
            );
            (m.truth(), d)
        }
        p if p.ends_with(".toml") => (load(p)?, p.to_string()),
        other => bail!("--frames needs a sensor that makes frames: --sensor ss411 or a sensor TOML, got `{other}`"),
    };
    let believed = match nominal {
        Some(p) => (load(p)?, p.to_string()),
        None => (Sensor::ss411(), "the embedded SS-411".to_string()),
    };
    Ok((truth.0, believed.0, truth.1, believed.1))
}

/// Run the frame-fed case and its geometry-fed twin; write both cases' files, the comparison
/// plot and `summary.json`.
pub(super) fn run_frames(args: &EkfArgs, scn: &Scenario, fs: &FilterSettings, out: &Out) -> Result<()> {
    let spec = args.sensor.as_deref().expect("checked by run");
    let (truth, believed, tname, bname) = frame_sensors(spec, args.nominal.as_deref())?;
    let sensor = FrameSensor::new(&truth, &believed, args.algorithm, args.seed ^ 0x005E_EDF4_A3E5)?;
    check_in_view(scn, &sensor.geometry_model(SS411_SIGMA_DEG.to_radians()))?;
    let engine = crate::cli::engine(args.backend)?;
    let dirs = repeat_directions(scn, &sensor.geometry_model(0.0), args.seed, REPEAT_PAIRS);
    let repeat_id = (args.runs * scn.samples()) as u32; // below 2^31: setup bounds runs x steps
    let noise = sensor.characterise(&engine, &dirs, repeat_id).context("--frames characterisation")?;
    let sigma = args.sigma_deg.map(f64::to_radians).unwrap_or(noise.sigma(args.frame_sigma));
    let geometry = sensor.geometry_model(sigma);
    let pb = progress(args.runs as u64, "ekf --frames");
    let ff = monte_carlo_frames(scn, &geometry, &sensor, &engine, fs, &[args.relative], args.runs, args.seed, &|| {
        pb.advance(1)
    })
    .context("frame-fed Monte Carlo failed")?;
    pb.finish();
    let (g, f) = (&ff.geometry[0], &ff.frames[0]);
    let (cg, cf) = (summarize(scn, g, None), summarize(scn, f, None));
    write_case(out, scn, "geometry", args.relative, g)?;
    write_case(out, scn, "frames", args.relative, f)?;
    write_sensor_map(out, &geometry)?;
    write_comparison(out, scn, &ff, args.relative)?;
    let (d, d_sem) = paired_difference(g, f);
    let obs = super::out::obs_name(args.relative);
    let failures: serde_json::Map<String, Value> =
        ff.failures.iter().map(|(s, n)| (s.as_str().to_string(), json!(n))).collect();
    let summary = json!({
        "cases": {"geometry": {obs: cg}, "frames": {obs: cf}},
        "frames_minus_geometry": {"mean": d, "sem": d_sem, "relative_change": d / cg.mean_error},
        "readings": {"geometry": ff.readings_geometry, "frames": ff.readings_frames},
        "frame_feed": {
            "algorithm": args.algorithm.name(),
            "backend": engine.name(),
            "truth_sensor": tname,
            "estimate_sensor": bname,
            "characterisation": {
                "repeatability_sigma_deg": noise.repeatability.to_degrees(),
                "accuracy_sigma_deg": noise.accuracy.to_degrees(),
                "pairs": noise.pairs,
            },
            "filter_sigma_deg": sigma.to_degrees(),
            "sigma_source": match args.sigma_deg {
                Some(_) => json!("--sigma-deg"),
                None => json!(args.frame_sigma),
            },
            "frames_rendered": ff.frames_rendered,
            "failures": failures,
        },
        "nees_mean": cf.nees_mean,
        "settle_s": scn.settle,
        "setup": setup_json(args, scn, fs, &[&geometry]),
    });
    out.json("summary.json", &summary)?;
    println!(
        "frames: {} of {tname} with {bname}; sigma: repeatability {:.5} deg, accuracy {:.5} deg ({} pairs), filter {:.5} deg",
        args.algorithm.name(),
        noise.repeatability.to_degrees(),
        noise.accuracy.to_degrees(),
        noise.pairs,
        sigma.to_degrees()
    );
    for (name, r) in [("geometry", &ff.readings_geometry), ("frames", &ff.readings_frames)] {
        println!(
            "{name:<8} readings: mean {:.3e} rad, rms {:.3e}, max {:.3e}, {} missing of {}",
            r.mean,
            r.rms,
            r.max,
            r.missing,
            r.count + r.missing
        );
    }
    print_case("geometry", args.relative, &cg);
    print_case("frames", args.relative, &cf);
    println!("frames - geometry: mean error {d:+.3e} ± {d_sem:.1e} (paired)");
    Ok(())
}

/// `err_frames_vs_geometry.png`: the Monte Carlo mean error of both feeds against time.
fn write_comparison(out: &Out, scn: &Scenario, ff: &FrameFed, relative: bool) -> Result<()> {
    let t = |k: usize| k as f64 * scn.dt;
    let series = |v: &[f64]| -> Vec<(f64, f64)> {
        v.iter().enumerate().filter(|(_, e)| e.is_finite()).map(|(k, &e)| (t(k), e)).collect()
    };
    let runs = ff.frames[0].runs.len();
    line_plot(
        out.path("err_frames_vs_geometry.png"),
        &format!(
            "Mean error vector magnitude in s over {runs} runs ({})",
            if relative { "sun vector + relative observation" } else { "sun-vector observation" }
        ),
        "time [s]",
        "|s_est - s| (small angle) [rad]",
        &[
            ("fed by geometry (bias map + isotropic noise)", series(&ff.geometry[0].err_mean)),
            ("fed by estimated frames", series(&ff.frames[0].err_mean)),
        ],
        true,
    )?;
    Ok(())
}
