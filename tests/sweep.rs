//! `suncal sweep` end to end: sharded + merged = unsharded byte for byte, resume after
//! `kill -9`, refused merges, bad specs, physics sanity, and `render --first-id`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn suncal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_suncal")).args(args).stdin(Stdio::null()).output().unwrap()
}

fn ok(args: &[&str]) -> String {
    let out = suncal(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// Exit 1 with one line on stderr naming `needle`.
fn fails(args: &[&str], needle: &str) {
    let out = suncal(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
    let last: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(last.len(), 1, "{args:?}: {err}");
    assert!(!err.contains("panicked") && !err.contains("internal error"), "{err}");
    assert!(last[0].contains(needle), "{args:?}: `{needle}` not in {err}");
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

const MC: &str = "seed = 5\ndesign = \"lhs\"\ndraws = 9\n\
    [points]\ncount = 25\nannuli = 2\nfov_deg = 50\n\
    [run]\nalgorithms = [\"centroid\", \"nlsq\"]\n\
    [[vary]]\nkey = \"h\"\ndist = \"normal\"\nsd = 5e-5\n\
    [[vary]]\nkey = \"detector.read_noise_e\"\ndist = \"uniform\"\nlow = 10\nhigh = 200\n";

#[test]
fn shards_merge_into_the_unsharded_run_byte_for_byte() {
    let t = tempfile::tempdir().unwrap();
    let spec = write(t.path(), "mc.toml", MC);
    let whole = t.path().join("whole");
    let summary = ok(&["sweep", "--spec", s(&spec), "--out", s(&whole), "--backend", "cpu"]);
    assert!(summary.contains("9 of 9 points done") && summary.contains("driven most by"), "{summary}");
    let mut shards = Vec::new();
    for k in 1..=3 {
        let d = t.path().join(format!("shard-{k}"));
        ok(&["sweep", "--spec", s(&spec), "--out", s(&d), "--shard", &format!("{k}/3"), "--backend", "cpu"]);
        shards.push(d);
    }
    let merged = t.path().join("merged");
    let mut args = vec!["sweep", "merge", "--out", s(&merged)];
    args.extend(shards.iter().map(|d| s(d)));
    ok(&args);
    for f in ["results.csv", "sensitivity.csv"] {
        let (a, b) = (std::fs::read(whole.join(f)).unwrap(), std::fs::read(merged.join(f)).unwrap());
        assert!(a == b, "{f} of the merge differs from the unsharded run");
    }
    let csv = std::fs::read_to_string(whole.join("results.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    assert_eq!(
        header,
        "point,h,detector.read_noise_e,centroid_mean_rad,centroid_rms_rad,centroid_p95_rad,centroid_max_rad,\
         centroid_ok_fraction,nlsq_mean_rad,nlsq_rms_rad,nlsq_p95_rad,nlsq_max_rad,nlsq_ok_fraction,status,message"
    );
    assert_eq!(csv.lines().count(), 10);
    let sens = std::fs::read_to_string(whole.join("sensitivity.csv")).unwrap();
    assert!(sens.starts_with("metric,key,src,src_r2,src_dev,src_dev_r2,s1,s1_conf95,st,st_conf95,points\n"), "{sens}");
    // Read noise drives the noisy error far more than 50 um of glass: its |SRC| is the larger.
    let src = |key: &str| -> f64 {
        let row = sens.lines().find(|l| l.starts_with("nlsq_rms_rad,") && l.contains(&format!(",{key},"))).unwrap();
        row.split(',').nth(2).unwrap().parse().unwrap()
    };
    assert!(src("detector.read_noise_e") > src("h").abs(), "{sens}");
    assert!(whole.join("plots/error_vs_h.png").is_file());

    // Refusals: a missing shard, an overlapping one, a shard of another spec, an incomplete one.
    fails(&["sweep", "merge", "--out", s(&t.path().join("m1")), s(&shards[0]), s(&shards[1])], "missing shard(s) 3/3");
    fails(
        &["sweep", "merge", "--out", s(&t.path().join("m2")), s(&shards[0]), s(&shards[0]), s(&shards[2])],
        "overlapping",
    );
    let other = write(t.path(), "other.toml", &MC.replace("seed = 5", "seed = 6"));
    let o3 = t.path().join("o3");
    ok(&["sweep", "--spec", s(&other), "--out", s(&o3), "--shard", "3/3", "--backend", "cpu"]);
    fails(&["sweep", "merge", "--out", s(&t.path().join("m3")), s(&shards[0]), s(&shards[1]), s(&o3)], "another spec");
    let first = std::fs::read_dir(shards[1].join("points")).unwrap().next().unwrap().unwrap().path();
    std::fs::remove_file(first).unwrap();
    fails(
        &["sweep", "merge", "--out", s(&t.path().join("m4")), s(&shards[0]), s(&shards[1]), s(&shards[2])],
        "incomplete",
    );
    // --resume of the damaged shard restores it, and the merge is whole again.
    ok(&["sweep", "--spec", s(&spec), "--out", s(&shards[1]), "--shard", "2/3", "--resume", "--backend", "cpu"]);
    let m5 = t.path().join("m5");
    ok(&["sweep", "merge", "--out", s(&m5), s(&shards[0]), s(&shards[1]), s(&shards[2])]);
    assert!(std::fs::read(m5.join("results.csv")).unwrap() == std::fs::read(whole.join("results.csv")).unwrap());
    // An existing sweep is neither overwritten nor resumed by accident.
    fails(&["sweep", "--spec", s(&spec), "--out", s(&whole), "--backend", "cpu"], "--resume finishes it");
    fails(&["sweep", "--spec", s(&other), "--out", s(&whole), "--resume", "--backend", "cpu"], "another spec");
}

#[test]
fn a_killed_sweep_resumes_with_nothing_lost_or_duplicated() {
    let t = tempfile::tempdir().unwrap();
    let spec = write(
        t.path(),
        "grid.toml",
        "seed = 3\n[points]\ncount = 120\nannuli = 4\nfov_deg = 60\n[run]\nalgorithms = [\"nlsq\", \"linear-phase\"]\n\
         [[vary]]\nkey = \"detector.signal_e\"\nfrom = 2500\nto = 40000\nsteps = 16\n",
    );
    let clean = t.path().join("clean");
    ok(&["sweep", "--spec", s(&spec), "--out", s(&clean), "--backend", "cpu"]);
    let out = t.path().join("killed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(["sweep", "--spec", s(&spec), "--out", s(&out), "--backend", "cpu"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let records = |d: &Path| {
        std::fs::read_dir(d.join("points"))
            .map(|r| r.filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "json")).count())
            .unwrap_or(0)
    };
    let t0 = std::time::Instant::now();
    while records(&out) < 3 && t0.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL: no handler runs
    child.wait().unwrap();
    let at_kill = records(&out);
    assert!((3..16).contains(&at_kill), "killed after {at_kill} of 16 points: the test proves nothing");
    fails(&["sweep", "--spec", s(&spec), "--out", s(&out), "--backend", "cpu"], "--resume");
    let summary = ok(&["sweep", "--spec", s(&spec), "--out", s(&out), "--resume", "--backend", "cpu"]);
    assert!(summary.contains("16 of 16 points done"), "{summary}");
    assert!(summary.contains(&format!("{} run now", 16 - at_kill)), "done points ran again: {summary}");
    assert!(std::fs::read(out.join("results.csv")).unwrap() == std::fs::read(clean.join("results.csv")).unwrap());
    let left: Vec<_> = std::fs::read_dir(out.join("points"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "temporaries left: {left:?}");
    // Physics on the way: the NLSQ error falls as the signal rises. Its noise part scales as
    // 1/sqrt(signal) (shot noise; read noise faster), over a floor of the estimator's bias
    // (about 0.2 mrad on this renderer's frames): from 2.5 to 40 ke- the rms must at least
    // halve between the first and the last four points (b = 0.2, n(40 ke-) = 0.11 mrad: 0.48).
    let csv = std::fs::read_to_string(clean.join("results.csv")).unwrap();
    let rms: Vec<f64> = csv.lines().skip(1).map(|l| l.split(',').nth(3).unwrap().parse().unwrap()).collect();
    let (lo, hi) = (rms[..4].iter().sum::<f64>() / 4.0, rms[12..].iter().sum::<f64>() / 4.0);
    assert!(hi < 0.6 * lo, "rms at 30-40 ke- {hi} vs 2.5-10 ke- {lo}: {rms:?}");
    assert!(clean.join("plots/error_vs_detector_signal_e.png").is_file());
}

#[test]
fn a_gap_matters_only_when_it_exists_and_non_physical_points_are_counted() {
    let t = tempfile::tempdir().unwrap();
    // Frames of a gapped sensor estimated with the nominal (gap-free) one: the error grows with
    // the gap; with no gap the nominal sensor is the drawn one and the error is the floor.
    let spec = write(
        t.path(),
        "gap.toml",
        "seed = 1\n[points]\ncount = 80\nannuli = 3\nfov_deg = 60\n[run]\nalgorithms = [\"nlsq\"]\n\
         estimate_with = \"nominal\"\nnoise = false\n\
         [[vary]]\nkey = \"gap_long\"\nvalues = [0.0, 60e-6]\n\
         [[vary]]\nkey = \"slits.width\"\nvalues = [140e-6, 600e-6]\n",
    );
    let out = t.path().join("gap");
    let summary = ok(&["sweep", "--spec", s(&spec), "--out", s(&out), "--backend", "cpu"]);
    assert!(summary.contains("2 ok, 2 non-physical"), "{summary}");
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    let rms = |r: &Vec<&str>| r[4].parse::<f64>().unwrap();
    assert_eq!(rows[1][8], "non_physical");
    assert!(rows[1][9].contains("slits.width"), "{:?}", rows[1]);
    assert!(rms(&rows[2]) > 5.0 * rms(&rows[0]), "gap {} vs none {}", rms(&rows[2]), rms(&rows[0]));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["counts"]["non_physical"], 2);
    assert!(m["rejected"][0][1].as_str().unwrap().contains("slits.width"));
    assert!(out.join("plots/heatmap_nlsq.png").is_file());
}

#[test]
fn bad_specs_and_shards_fail_with_one_line() {
    let t = tempfile::tempdir().unwrap();
    let head = "seed = 1\n[points]\ncount = 10\nannuli = 1\nfov_deg = 30\n";
    for (body, needle) in [
        ("[[vary]]\nkey = \"slits.widht\"\nvalues = [1e-4]\n", "(`slits.widht`): not a sensor key"),
        ("[[vary]]\nkey = \"h\"\nvalues = []\n", "`values` is empty"),
        ("[[vary]]\nkey = \"h\"\nfrom = 1e-3\nto = 2e-3\nsteps = 0\n", "`steps` must be at least 1"),
        ("[[vary]]\nkey = \"h\"\nfrom = 2e-3\nto = 2e-3\nsteps = 3\n", "empty range"),
        ("[[vary]]\nkey = \"h\"\ndist = \"normal\"\nsd = 1e-5\n", "needs design"),
        ("[[vary]]\nkey = \"h\"\nvaluse = [1]\n", "unknown field `valuse`"),
    ] {
        let p = write(t.path(), "bad.toml", &format!("{head}{body}"));
        fails(&["sweep", "--spec", s(&p), "--out", s(&t.path().join("o")), "--backend", "cpu"], needle);
        assert!(!t.path().join("o").exists(), "a refused spec created its output");
    }
    let p = write(
        t.path(),
        "rand.toml",
        &format!("design = \"random\"\ndraws = 3\n{head}[[vary]]\nkey = \"h\"\ndist = \"gumbel\"\n"),
    );
    fails(&["sweep", "--spec", s(&p), "--out", s(&t.path().join("o"))], "unknown distribution `gumbel`");
    let good = write(t.path(), "good.toml", head);
    for shard in ["0/3", "4/3", "x"] {
        fails(
            &["sweep", "--spec", s(&good), "--out", s(&t.path().join("o")), "--shard", shard],
            &format!("--shard {shard}"),
        );
    }
    let notes = t.path().join("notes");
    std::fs::create_dir(&notes).unwrap();
    std::fs::write(notes.join("mine.txt"), "keep me").unwrap();
    fails(&["--force", "sweep", "--spec", s(&good), "--out", s(&notes), "--backend", "cpu"], "not a sweep directory");
    assert_eq!(std::fs::read_to_string(notes.join("mine.txt")).unwrap(), "keep me");
}

#[test]
fn split_renders_equal_one_render_row_for_row() {
    let t = tempfile::tempdir().unwrap();
    let rows: Vec<String> = (0..10)
        .map(|i| {
            let a = i as f64 * 0.6;
            format!("{i},{},{},{}", 0.3 * a.cos(), 0.3 * a.sin(), (1.0f64 - 0.09).sqrt())
        })
        .collect();
    let all = write(t.path(), "all.csv", &format!("id,s0x,s0y,s0z\n{}\n", rows.join("\n")));
    let a = write(t.path(), "a.csv", &format!("id,s0x,s0y,s0z\n{}\n", rows[..4].join("\n")));
    let b = write(t.path(), "b.csv", &format!("id,s0x,s0y,s0z\n{}\n", rows[4..].join("\n")));
    let render = |sun: &Path, first: &str, out: &str| {
        ok(&[
            "render",
            "--sun",
            s(sun),
            "--seed",
            "9",
            "--first-id",
            first,
            "--backend",
            "cpu",
            "--out",
            s(&t.path().join(out)),
        ]);
        let bytes = std::fs::read(t.path().join(out).join("frames.npy")).unwrap();
        let header = 10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        bytes[header..].to_vec()
    };
    let whole = render(&all, "0", "whole");
    let mut split = render(&a, "0", "a");
    split.extend(render(&b, "4", "b"));
    assert!(whole == split, "split renders differ from one render");
    let wrong = render(&b, "0", "b0");
    assert!(wrong != whole[whole.len() - wrong.len()..], "the first id keys the noise");
}

#[test]
fn batched_points_give_the_rows_of_single_points() {
    use suncal::sweep::{design, run, spec};
    let t = tempfile::tempdir().unwrap();
    let p = write(
        t.path(),
        "b.toml",
        "seed = 4\ndesign = \"random\"\ndraws = 5\n[points]\ncount = 20\nannuli = 2\nfov_deg = 50\n\
         [run]\nalgorithms = [\"nlsq\", \"centroid\"]\nrepeats = 2\n\
         [[vary]]\nkey = \"h\"\ndist = \"uniform\"\npm = 2e-4\n\
         [[vary]]\nkey = \"slits.width\"\ndist = \"uniform\"\nlow = 1e-4\nhigh = 5.5e-4\n",
    );
    let sp = spec::load_spec(&p).unwrap();
    let values = design::generate(&sp);
    let points: Vec<(usize, &[f64])> = values.iter().enumerate().map(|(i, v)| (i, v.as_slice())).collect();
    let check = |engine: &suncal::engine::Engine| {
        let batched = run::evaluate_batch(&sp, &points, engine);
        assert_eq!(batched.len(), 5);
        for (i, e) in &batched {
            assert_eq!(*e, run::evaluate(&sp, *i, &values[*i], engine), "point {i}");
        }
        assert!(batched.iter().any(|(_, e)| e.status == run::PointStatus::NonPhysical), "no rejected draw to skip");
        assert!(batched.iter().filter(|(_, e)| e.status == run::PointStatus::Ok).count() >= 2);
        batched
    };
    let cpu = check(&suncal::engine::Engine::Cpu);
    let Some(gpu) = suncal::gpu::gpu_or_skip("batched_points_give_the_rows_of_single_points") else { return };
    let gpu = check(&suncal::engine::Engine::Gpu(gpu));
    // The GPU path (f32 kernels) gives the CPU's rows to within the estimators' noise.
    for ((_, a), (_, b)) in cpu.iter().zip(&gpu) {
        assert_eq!(a.status, b.status);
        for (x, y) in a.cells.iter().zip(&b.cells) {
            if let (Ok(x), Ok(y)) = (x.parse::<f64>(), y.parse::<f64>()) {
                assert!((x - y).abs() <= 0.05 * x.abs().max(y.abs()) + 1e-6, "cpu {x} gpu {y}");
            }
        }
    }
}

#[test]
fn calibration_in_the_loop_recovers_the_drawn_sensor() {
    let t = tempfile::tempdir().unwrap();
    // Manufactured sensors (h and rho_x off by tens of um, a longitudinal gap): calibrating the
    // nominal sensor on each point's set must bring the held-out error down to near the
    // estimator floor and the fitted values close to the drawn ones.
    let spec = write(
        t.path(),
        "cal.toml",
        "seed = 8\ndesign = \"random\"\ndraws = 3\n[points]\ncount = 150\nannuli = 5\nfov_deg = 60\n\
         [run]\nalgorithms = [\"nlsq\"]\ncalibrate = true\nparams = [\"rho_x\", \"h\", \"gap_long\"]\n\
         [[vary]]\nkey = \"h\"\ndist = \"normal\"\nsd = 40e-6\n\
         [[vary]]\nkey = \"rho_x\"\ndist = \"normal\"\nsd = 30e-6\n\
         [[vary]]\nkey = \"gap_long\"\ndist = \"uniform\"\nlow = 20e-6\nhigh = 50e-6\n",
    );
    let out = t.path().join("cal");
    ok(&["sweep", "--spec", s(&spec), "--out", s(&out), "--backend", "cpu"]);
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    for c in
        ["cal_before_rms_rad", "cal_fit_rms_rad", "cal_iterations", "cal_converged", "cal_err_h", "cal_err_gap_long"]
    {
        assert!(header.contains(&c), "{c} missing from {header:?}");
    }
    let col =
        |row: &[&str], name: &str| -> f64 { row[header.iter().position(|h| *h == name).unwrap()].parse().unwrap() };
    for line in lines {
        let row: Vec<&str> = line.split(',').collect();
        assert_eq!(row.len(), header.len(), "{line}");
        let (before, after) = (col(&row, "cal_before_rms_rad"), col(&row, "nlsq_rms_rad"));
        assert!(after < 0.25 * before, "held-out rms {after} after vs {before} before calibration");
        assert!(after < 6e-4, "held-out rms {after} rad above the estimator floor");
        assert!(col(&row, "cal_err_h").abs() < 15e-6, "h off by {} m", col(&row, "cal_err_h"));
        assert!(col(&row, "cal_err_gap_long").abs() < 10e-6, "gap off by {} m", col(&row, "cal_err_gap_long"));
    }
}
