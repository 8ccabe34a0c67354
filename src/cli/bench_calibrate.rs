//! `suncal bench calibrate`: one evaluation of the vector-domain calibration's cost (eq 2.41: the
//! inverse model and the angular error of every observation at one parameter state), and of its
//! residual vector (the statistics' and Gauss–Newton's), the scalar one-at-a-time loop against
//! the lanes on each instruction set and on the pool, in one run.

use crate::bench::{best_of, spiral, Report, REPEATS};
use crate::calibrate::{
    angle_errors_on, caller_share, residuals_on, CalState, Observation, ObservationLanes, StateModel, Truth,
    COST_CHUNK, GROUP,
};
use crate::cpu::simd::Isa;
use crate::Sensor;
use std::fmt::Write;
use std::hint::black_box;
use std::time::Duration;

/// Cost evaluations per timed repetition (a Nelder–Mead calibration makes about 1300).
const EVALUATIONS: usize = 50;

/// `n` observations over the field of the default SS-411, their peaks from a sensor whose glass
/// is 1 % thicker: the cost of a fit under way (errors of milliradians, every path exercised as
/// in a real set) rather than at its minimum.
fn observations(sensor: &Sensor, n: usize) -> Vec<Observation> {
    let mut truth = CalState::new(sensor.clone());
    truth.set("h", sensor.h * 1.01);
    spiral(sensor, n)
        .iter()
        .enumerate()
        .filter_map(|(i, &s0)| {
            let m = truth.sensor.forward(s0).ok()?.positions();
            Some(Observation { id: i as u64, m, truth: Truth::Sun(s0) })
        })
        .collect()
}

/// The baseline, and this CPU's best instruction set where it is another.
fn instruction_sets() -> Vec<Isa> {
    let mut isas = vec![Isa::Baseline];
    if Isa::current() != Isa::Baseline {
        isas.push(Isa::current());
    }
    isas
}

/// Best time of `run` on a pool thread, as the solver runs (`calibrate_beside`): each
/// evaluation's chunks are then a join inside the pool, not an injection from outside and a wait.
fn on_pool(run: impl FnMut() + Send) -> Duration {
    rayon::join(|| best_of(run), || ()).0
}

fn row(report: &mut Report<'_>, what: &str, n: usize, t: Duration, base: Duration) {
    let per_eval = t.as_secs_f64().max(1e-12) / EVALUATIONS as f64;
    let ratio = base.as_secs_f64() / t.as_secs_f64().max(1e-12);
    let _ = writeln!(
        report,
        "  {what:<46} {:>9.2} us/evaluation {:>7.2} ns/observation {ratio:>7.2}x",
        per_eval * 1e6,
        per_eval * 1e9 / n as f64
    );
}

/// Time the calibration cost on about `n` observations: the scalar loop over
/// [`crate::calibrate::StateModel::angle_error`] (one thread), the lanes
/// ([`angle_errors_on`], groups of [`GROUP`]) on the baseline and on this CPU's best instruction
/// set (one thread), and the lanes over the pool in the solver's chunks; ratios against the
/// scalar loop, and the lanes' largest difference from it in ulps.
pub fn bench_calibrate(n: usize, report: &mut Report<'_>) {
    let sensor = Sensor::ss411();
    let obs = observations(&sensor, n.max(1));
    let n = obs.len();
    let state = CalState::new(sensor);
    let model = state.model();
    let lanes = ObservationLanes::new(&obs);
    let miss = 1.0;
    let _ = writeln!(
        report,
        "calibration cost (vector domain, eq 2.41), {n} observations of the default SS-411 over the field, \
         {EVALUATIONS} evaluations a repetition, best of {REPEATS}"
    );
    let mut want = vec![0.0; n];
    let scalar = best_of(|| {
        for _ in 0..EVALUATIONS {
            for (e, o) in want.iter_mut().zip(&obs) {
                *e = model.angle_error(o).unwrap_or(miss);
            }
            black_box(&want);
        }
    });
    row(report, "cpu f64 scalar loop (1 thread)", n, scalar, scalar);
    let mut worst = 0.0f64;
    for isa in instruction_sets() {
        let mut got = vec![0.0; n];
        let t = best_of(|| {
            for _ in 0..EVALUATIONS {
                angle_errors_on(isa, &model, &lanes, 0, miss, &mut got);
                black_box(&got);
            }
        });
        row(report, &format!("cpu f64 lanes of {GROUP}, {} (1 thread)", isa.name()), n, t, scalar);
        for (g, w) in got.iter().zip(&want) {
            worst = worst.max((g - w).abs() / (f64::EPSILON * w.abs().max(f64::MIN_POSITIVE)));
        }
    }
    let mut got = vec![0.0; n];
    let threads = rayon::current_num_threads();
    let t = on_pool(|| {
        for _ in 0..EVALUATIONS {
            model.angle_errors_pooled(&lanes, miss, &mut got);
            black_box(&got);
        }
    });
    let mine = caller_share(n, threads);
    row(report, &format!("cpu f64 lanes, pool ({threads} threads, caller {mine})"), n, t, scalar);
    let _ = writeln!(report, "  lanes against the scalar loop: worst {worst:.1} ulp");
    bench_residuals(&model, &obs, &lanes, report);
}

/// The residual vector (two components an observation, [`StateModel::residual`]): the scalar
/// loop against the lanes ([`residuals_on`]) on each instruction set and on the pool, and how
/// many components differ from the scalar's bits (none should).
fn bench_residuals(model: &StateModel<'_>, obs: &[Observation], lanes: &ObservationLanes<'_>, report: &mut Report<'_>) {
    let n = obs.len();
    let _ = writeln!(report, "calibration residuals (the statistics' and Gauss-Newton's), the same {n} observations");
    let mut want = vec![[0.0; 2]; n];
    let scalar = best_of(|| {
        for _ in 0..EVALUATIONS {
            for (r, o) in want.iter_mut().zip(obs) {
                *r = model.residual(o);
            }
            black_box(&want);
        }
    });
    row(report, "cpu f64 scalar loop (1 thread)", n, scalar, scalar);
    let mut differ = 0;
    let mut got = vec![[0.0; 2]; n];
    let mut count = |got: &[[f64; 2]]| {
        differ += got.iter().flatten().zip(want.iter().flatten()).filter(|(g, w)| g.to_bits() != w.to_bits()).count()
    };
    for isa in instruction_sets() {
        let t = best_of(|| {
            for _ in 0..EVALUATIONS {
                residuals_on(isa, model, lanes, 0, &mut got);
                black_box(&got);
            }
        });
        row(report, &format!("cpu f64 lanes of {GROUP}, {} (1 thread)", isa.name()), n, t, scalar);
        count(&got);
    }
    let threads = rayon::current_num_threads();
    let t = on_pool(|| {
        for _ in 0..EVALUATIONS {
            model.residuals_pooled(lanes, &mut got);
            black_box(&got);
        }
    });
    row(report, &format!("cpu f64 lanes, pool ({threads} threads, {COST_CHUNK} a task)"), n, t, scalar);
    count(&got);
    let _ = writeln!(report, "  lanes against the scalar loop: {differ} components of different bits");
}
