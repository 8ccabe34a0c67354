//! `suncal calibrate` writes every frame's error vector after calibration (`errors.csv`), and
//! `suncal ekf --sensor errors.csv` flies it as the calibrated sensor's bias map (issue 12).

use std::process::{Command, Output};

fn suncal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_suncal")).args(args).output().unwrap()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone()).unwrap()
}

#[test]
fn error_vectors_match_the_report_and_load_as_an_ekf_bias_map() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    // A sensor off nominal in h and the long gap; calibrated in rho and h only, so the gap's
    // error stays in the residual map.
    let truth = include_str!("../assets/ss411.toml")
        .replace("h = 4.0e-3 ", "h = 4.04e-3 ")
        .replace("gap_long = 0.0 ", "gap_long = 25e-6 ");
    std::fs::write(d("truth.toml"), truth).unwrap();
    let r = ["render", "--sensor", &d("truth.toml"), "--points", "150", "--annuli", "5", "--fov-deg", "60"];
    ok(&suncal(&[&r[..], &["--seed", "4", "--backend", "cpu", "--out", &d("set")]].concat()));
    let c = ["calibrate", "--dataset", &d("set"), "--sensor", "assets/ss411.toml", "--params", "rho_x,rho_y,h"];
    let table = ok(&suncal(&[&c[..], &["--backend", "cpu", "--out", &d("cal.toml"), "--report", &d("rep")]].concat()));
    // Without --report: the same fit, sensor file and table, and nothing else written.
    let bare = ok(&suncal(&[&c[..], &["--backend", "cpu", "--out", &d("bare/cal.toml")]].concat()));
    assert_eq!(bare, table);
    assert_eq!(std::fs::read_to_string(d("bare/cal.toml")).unwrap(), std::fs::read_to_string(d("cal.toml")).unwrap());
    let written: Vec<_> = std::fs::read_dir(d("bare")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(written, ["cal.toml"]);
    let rep: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("rep/report.json")).unwrap()).unwrap();
    // Without the peak-noise model: the same fit and sensor file, the residual-scaled standard
    // errors alone, no chi2 line, and a report that says there was no noise model.
    let nn = ["--backend", "cpu", "--no-noise-check", "--out", &d("nn/cal.toml"), "--report", &d("nn/rep")];
    let lean = ok(&suncal(&[&c[..], &nn[..]].concat()));
    assert_eq!(std::fs::read_to_string(d("nn/cal.toml")).unwrap(), std::fs::read_to_string(d("cal.toml")).unwrap());
    assert!(table.contains("chi2/dof") && !lean.contains("chi2/dof"), "{lean}");
    let rows = |t: &str| -> Vec<Vec<String>> {
        let from = t.lines().position(|l| l.contains("std error (noise model)")).unwrap() + 1;
        t.lines().skip(from).map(|l| l.split_whitespace().map(String::from).collect()).collect()
    };
    let (full, lean_rows) = (rows(&table), rows(&lean));
    assert_eq!(full.len(), 3);
    for (f, l) in full.iter().zip(&lean_rows) {
        assert_eq!((&f[..3], l.len(), l[3].as_str()), (&l[..3], 4, "-"), "{f:?} {l:?}");
        assert_ne!(f[3], "-");
    }
    let lean_rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("nn/rep/report.json")).unwrap()).unwrap();
    assert!(rep["residuals"]["noise_model"].is_string(), "{}", rep["residuals"]);
    assert!(lean_rep["residuals"]["noise_model"].is_null(), "{}", lean_rep["residuals"]);
    let refused = suncal(&[&c[..], &["--domain", "image", "--no-noise-check", "--out", &d("img.toml")]].concat());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.trim().lines().count() == 1 && err.contains("--no-noise-check"), "{err}");

    let text = std::fs::read_to_string(d("rep/errors.csv")).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap_or_else(|| panic!("column {n}"));
    let (mut sum_after, mut rows, mut sum_e) = (0.0, 0usize, 0.0);
    for l in lines {
        let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
        let e = [v[col("ex")], v[col("ey")], v[col("ez")]];
        let s = [v[col("s0x")], v[col("s0y")], v[col("s0z")]];
        let (en, after) = ((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt(), v[col("angle_after_rad")]);
        // The chord of two unit vectors: |s_est - s_true| = 2 sin(angle / 2).
        assert!((en - 2.0 * (after / 2.0).sin()).abs() < 1e-9 * en.max(1e-9), "{l}");
        assert!(((s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt() - 1.0).abs() < 1e-9);
        assert!(v[col("angle_before_rad")] > 0.0);
        sum_after += after;
        sum_e += en;
        rows += 1;
    }
    let failed = rep["after"]["failed"].as_u64().unwrap_or(0) as usize;
    assert_eq!(rows + failed, rep["frames_used"].as_u64().unwrap() as usize);
    // The report's after-mean comes from the calibration's own statistics, the CSV from its rows.
    let mean_after = rep["mean_error_rad_after"].as_f64().unwrap();
    assert!((sum_after / rows as f64 / mean_after - 1.0).abs() < 1e-6, "{} {mean_after}", sum_after / rows as f64);

    // The EKF reads it as a bias map: its mean over the field of view is of the frames' size.
    let e = ["ekf", "--sensor", &d("rep/errors.csv"), "--duration", "6", "--settle", "2", "--runs", "1"];
    ok(&suncal(&[&e[..], &["--seed", "1", "--out", &d("ekf")]].concat()));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("ekf/summary.json")).unwrap()).unwrap();
    let map_mean = s["setup"]["sensors"][0]["bias_map"]["mean_bias_rad"].as_f64().unwrap();
    let csv_mean = sum_e / rows as f64;
    assert!(map_mean > 0.3 * csv_mean && map_mean < 3.0 * csv_mean, "map {map_mean:e} frames {csv_mean:e}");
}
