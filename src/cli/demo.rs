//! `suncal demo`: the main job on the embedded default sensor: field points through the forward
//! and inverse models, a rendered calibration set of a "manufactured" sensor, the three
//! estimators, and the calibration back to the truth.

use super::args::OnOff;
use super::render::RenderArgs;
use crate::dataset::Dataset;
use crate::engine::{Backend, Engine};
use crate::fieldpoints::annulus_points;
use crate::say;
use crate::sensor::geometry::angle_between;
use crate::sensor::Sensor;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// Arguments of `suncal demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Where the demo writes its files (a temporary directory when omitted).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Engine for the batch stages.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: Backend,
}

/// Field points → forward → inverse on the default sensor, then an 800-point calibration set.
pub fn run(args: &DemoArgs, force: bool) -> Result<()> {
    let (out, backend) = (args.out.clone(), args.backend);
    let sensor = Sensor::ss411();
    let pts = annulus_points(800, 12, sensor.fov_half_angle())?;
    let mut statuses = std::collections::BTreeMap::<&str, usize>::new();
    let (mut three, mut worst) = (0usize, 0.0f64);
    for p in &pts {
        match sensor.forward(p.s0) {
            Ok(peaks) => {
                *statuses.entry("ok").or_default() += 1;
                three += (peaks.physical_count() == 3) as usize;
                let back = sensor.inverse(peaks.positions())?;
                worst = worst.max(angle_between(p.s0, back));
            }
            Err(e) => *statuses.entry(e.status()).or_default() += 1,
        }
    }
    say!("suncal demo: default sensor (assets/ss411.toml), {} field points, 12 annuli, 70 deg", pts.len());
    for (k, v) in &statuses {
        say!("  status {k:<14} {v}");
    }
    say!("  three-peak images  {three}");
    say!("  round trip (field points -> forward -> inverse): max angle error {worst:.3e} rad");
    let root = match out {
        Some(dir) => dir,
        None => tempdir_for_demo()?,
    };
    std::fs::create_dir_all(&root).with_context(|| format!("{}: cannot create", root.display()))?;
    let owned = ["manufactured.toml", "calibration-set", "calibrated.toml"].map(|f| root.join(f));
    let named: Vec<(&str, &Path)> = owned.iter().map(|p| ("demo output", p.as_path())).collect();
    super::check_outputs(&named, force)?;
    let engine = super::engine(backend)?;
    // A "manufactured" sensor: the nominal SS-411 with deviations of the size the thesis calibrates.
    let truth = demo_truth_sensor();
    let truth_file = root.join("manufactured.toml");
    std::fs::write(&truth_file, toml::to_string(&truth)?)
        .with_context(|| format!("{}: cannot write", truth_file.display()))?;
    let dir = root.join("calibration-set");
    let args = RenderArgs {
        sensor: Some(truth_file),
        points: Some(DEMO_SET.points),
        annuli: Some(DEMO_SET.annuli),
        fov_deg: Some(DEMO_SET.fov_deg),
        sun: None,
        platform: None,
        repeats: 1,
        seed: DEMO_SET.seed,
        first_id: 0,
        noise: OnOff::On,
        optics_only: false,
        sample_scale: 1,
        backend,
        out: dir.clone(),
        png: true,
    };
    super::render::render(&args, true, Some(&engine))?;
    say!("  rendered an 800-point calibration set of a manufactured sensor into {}", dir.display());
    demo_estimate_and_calibrate(&dir, &root, &truth, &engine)
}

/// How the demo renders its calibration set of [`demo_truth_sensor`] (and `bench numpy` the same
/// set when it is given none).
pub struct DemoSet {
    pub points: usize,
    pub annuli: usize,
    /// Full field of view \[deg\].
    pub fov_deg: f64,
    pub seed: u64,
}

/// The demo's calibration set: 800 field points on 12 annuli over the 70 deg field, seed 1.
pub const DEMO_SET: DemoSet = DemoSet { points: 800, annuli: 12, fov_deg: 70.0, seed: 1 };

/// The nominal sensor with manufacturing deviations (what the demo calibrates back, and what
/// `bench numpy` renders its calibration set of when it is given none).
pub fn demo_truth_sensor() -> Sensor {
    let mut s = Sensor::ss411();
    s.rho_x += 4e-5;
    s.rho_y -= 3e-5;
    s.phi = 2e-3;
    s.psi += 3e-3;
    s.h += 5e-5;
    s.n_glass = 1.495;
    s.gap_long = 30e-6;
    s.gap_trans = 10e-6;
    s
}

fn demo_estimate_and_calibrate(
    dir: &std::path::Path,
    root: &std::path::Path,
    truth: &Sensor,
    engine: &Engine,
) -> Result<()> {
    use crate::calibrate::{calibration_pass, observations, CalState, Cost, PassOptions, SolverKind};
    use crate::estimate::{estimate_frames, Algorithm, EstimateOptions, Status};
    let nominal = Sensor::ss411();
    let ds = Dataset::load(dir, None)?.with_sensor(nominal.clone(), "embedded default (nominal)");
    let truths = ds.truths.clone().context("the demo set has no truth.csv")?;
    say!("  estimates with the nominal sensor (mean / rms angular error):");
    for alg in Algorithm::ALL {
        let est = estimate_frames(&nominal, &ds.frames, &EstimateOptions::new(&nominal, alg), engine)?;
        let (obs, _) = observations(&ds, &truths, &nominal, alg, &Default::default(), None, engine)?;
        let st = crate::calibrate::error_stats(&CalState::new(nominal.clone()), &obs);
        let ok = est.iter().filter(|e| e.status == Status::Ok).count();
        say!(
            "    {:<13} {ok:>4}/{} ok   mean {:.3} mrad   rms {:.3} mrad",
            alg.name(),
            est.len(),
            st.mean * 1e3,
            st.rms * 1e3
        );
    }
    let specs = crate::calibrate::params::parse_params("rho_x,rho_y,phi,psi,h,n_glass,gap_long,gap_trans")?;
    // The calibration pass `suncal calibrate` runs (peaks, fit, re-fit with the fitted geometry).
    let mut opts = PassOptions::new(Algorithm::Nlsq);
    opts.cost = Cost::SumSq;
    opts.solver = SolverKind::GaussNewton;
    let (r, _) = calibration_pass(&ds, &truths, &CalState::new(nominal.clone()), &specs, &opts, engine)?;
    say!(
        "  calibration (NLSQ peaks, Gauss-Newton, 8 parameters): mean error {:.3} -> {:.3} mrad",
        r.before.mean * 1e3,
        r.after.mean * 1e3
    );
    if let Some(c) = r.residuals.chi2_dof {
        say!(
            "    chi2/dof {c:.2} against the peak-noise model{}",
            if r.residuals.misfit { " (model misfit)" } else { "" }
        );
    }
    for w in &r.warnings {
        say!("    warning: {w}");
    }
    let want = CalState::new(truth.clone());
    for (k, p) in specs.iter().enumerate() {
        say!(
            "    {:<10} true {:>12.5e}  fitted {:>12.5e}  +- {:.1e}",
            p.name,
            want.get(p.name),
            r.state.get(p.name),
            r.std_errors[k]
        );
    }
    let out = root.join("calibrated.toml");
    std::fs::write(&out, toml::to_string(&r.state.to_sensor())?)
        .with_context(|| format!("{}: cannot write", out.display()))?;
    say!("  calibrated sensor written to {}", out.display());
    Ok(())
}

/// A per-process scratch directory for the demo's outputs.
fn tempdir_for_demo() -> Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("suncal-demo-{}", std::process::id()));
    std::fs::create_dir_all(&d).with_context(|| format!("{}: cannot create", d.display()))?;
    Ok(d)
}
