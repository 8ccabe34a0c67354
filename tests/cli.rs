//! The `suncal` binary end to end: outputs, round trips through files and pipes, bad input.

use std::io::Write;
use std::process::{Command, Output, Stdio};

/// Run the binary without `XDG_RUNTIME_DIR`, as on a headless node, whatever this process has
/// (CI exports one for the library's GPU tests): the CLI must keep Mesa quiet on its own.
fn suncal(args: &[&str], stdin: Option<&str>) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(args)
        .env_remove("XDG_RUNTIME_DIR")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut pipe = child.stdin.take().unwrap();
    pipe.write_all(stdin.unwrap_or("").as_bytes()).unwrap();
    drop(pipe);
    child.wait_with_output().unwrap()
}

/// A clean failure: non-zero exit, one line on stderr containing `needle`, no panic.
fn fails_cleanly(args: &[&str], stdin: Option<&str>, needle: &str) {
    let out = suncal(args, stdin);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded");
    assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: not one line: {err}");
    assert!(!err.contains("panicked") && !err.contains("internal error"), "{args:?}: {err}");
    assert!(err.contains(needle), "{args:?}: '{needle}' not in: {err}");
}

fn stdout(out: &Output) -> String {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone()).unwrap()
}

#[test]
fn fieldpoints_forward_inverse_round_trip_through_pipes() {
    let pts =
        stdout(&suncal(&["fieldpoints", "--points", "200", "--annuli", "6", "--fov-deg", "70", "--out", "-"], None));
    let mut lines = pts.lines();
    assert_eq!(lines.next(), Some("id,s0x,s0y,s0z,zeta_deg,azimuth_deg"));
    assert_eq!(pts.lines().count(), 201);
    let fwd = stdout(&suncal(&["forward", "--sun", "-", "--out", "-"], Some(&pts)));
    assert!(fwd.starts_with("id,m_x1,m_x2,m_y1,m_y2,peaks,status\n"));
    assert!(fwd.lines().skip(1).all(|l| l.ends_with(",ok")), "{fwd}");
    let inv = stdout(&suncal(&["inverse", "--peaks", "-", "--out", "-"], Some(&fwd)));
    assert!(inv.starts_with("id,s0x,s0y,s0z,status\n"));
    for (a, b) in pts.lines().skip(1).zip(inv.lines().skip(1)) {
        let a: Vec<f64> = a.split(',').skip(1).take(3).map(|x| x.parse().unwrap()).collect();
        let b: Vec<f64> = b.split(',').skip(1).take(3).map(|x| x.parse().unwrap()).collect();
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-12, "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn forward_reports_statuses_per_row() {
    let input = "id,s0x,s0y,s0z\n0,0,0,1\n1,0,0,-1\n2,0.99,0,0.1\n";
    let out = stdout(&suncal(&["forward", "--sun", "-", "--out", "-"], Some(input)));
    let rows: Vec<&str> = out.lines().collect();
    assert!(rows[1].ends_with(",4,ok"), "{}", rows[1]);
    assert_eq!(rows[2], "1,,,,,0,behind_sensor");
    assert_eq!(rows[3], "2,,,,,0,out_of_fov");
}

#[test]
fn files_are_written_atomically_and_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let sun = dir.path().join("sun.csv");
    let out = dir.path().join("peaks.csv");
    std::fs::write(&sun, "id,s0x,s0y,s0z\n5,0.1,0.2,0.97\n").unwrap();
    let o = suncal(&["forward", "--sun", sun.to_str().unwrap(), "--out", out.to_str().unwrap()], None);
    assert!(o.status.success());
    assert!(std::fs::read_to_string(&out).unwrap().starts_with("id,m_x1"));
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2, "temporary file left behind");
}

#[test]
fn bad_input_is_one_clean_line() {
    let fwd = ["forward", "--sun", "-", "--out", "-"];
    fails_cleanly(&fwd, Some("id,s0x,s0y\n0,0,0\n"), "missing column `s0z`");
    fails_cleanly(&fwd, Some("id,s0x,s0y,s0z\n0,0,0,1\n1,0,abc,1\n"), "row 2 (line 3), column `s0y`");
    fails_cleanly(&fwd, Some("id,s0x,s0y,s0z\n0,NaN,0,1\n"), "not a finite number");
    fails_cleanly(&fwd, Some("id,s0x,s0y,s0z\n0,0,0\n"), "<stdin>");
    fails_cleanly(&fwd, Some(""), "empty");
    fails_cleanly(&fwd, Some("id,s0x,s0y,s0z\nx,0,0,1\n"), "column `id`");
    fails_cleanly(&["forward", "--sun", "/nonexistent/sun.csv", "--out", "-"], None, "/nonexistent/sun.csv");
    fails_cleanly(&["inverse", "--peaks", "-", "--out", "-"], Some("id,m_x1,m_x2,m_y1\n"), "missing column `m_y2`");
    fails_cleanly(
        &["fieldpoints", "--points", "0", "--annuli", "3", "--fov-deg", "70", "--out", "-"],
        None,
        "--points",
    );
    fails_cleanly(
        &["fieldpoints", "--points", "10", "--annuli", "3", "--fov-deg", "95", "--out", "-"],
        None,
        "--fov-deg",
    );
    // The folders an output names are made; under /proc they cannot be, even by root (CI).
    fails_cleanly(
        &["forward", "--sun", "-", "--out", "/proc/nonexistent/dir/out.csv"],
        Some("id,s0x,s0y,s0z\n0,0,0,1\n"),
        "/proc/nonexistent/dir/out.csv",
    );
}

#[test]
fn bad_sensor_files_name_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let good = include_str!("../assets/ss411.toml");
    for (name, text, needle) in [
        ("unknown.toml", format!("{good}\n[slits2]\nx = 1\n"), "unknown field `slits2`"),
        ("missing.toml", good.replace("n_glass = 1.51", ""), "missing field `n_glass`"),
        ("thin.toml", good.replace("h = 4.0e-3", "h = -4.0e-3"), "key `h`"),
        ("psi.toml", good.replace("psi = 0.7853981633974483", "psi = 1.5708"), "key `psi`"),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        fails_cleanly(&["forward", "--sensor", p.to_str().unwrap(), "--sun", "-", "--out", "-"], Some(""), needle);
        fails_cleanly(&["forward", "--sensor", p.to_str().unwrap(), "--sun", "-", "--out", "-"], Some(""), name);
    }
}

#[test]
fn platform_commands_are_written() {
    let dir = tempfile::tempdir().unwrap();
    let cmd = dir.path().join("cmd.csv");
    let args = ["fieldpoints", "--points", "20", "--annuli", "2", "--fov-deg", "60", "--out", "-", "--platform-out"];
    let mut args = args.to_vec();
    args.push(cmd.to_str().unwrap());
    assert!(suncal(&args, None).status.success());
    let text = std::fs::read_to_string(&cmd).unwrap();
    assert!(text.starts_with("id,a1_deg,a2_deg,a3_deg\n0,"));
    assert_eq!(text.lines().count(), 21);
}

#[test]
fn demo_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = stdout(&suncal(&["demo", "--backend", "cpu", "--out", dir.path().to_str().unwrap()], None));
    assert!(out.contains("round trip") && out.contains("calibration"), "{out}");
    assert!(dir.path().join("calibrated.toml").exists());
}

#[test]
fn render_calibrate_width_fit_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let truth = include_str!("../assets/ss411.toml")
        .replace("h = 4.0e-3 ", "h = 4.05e-3 ")
        .replace("gap_long = 0.0 ", "gap_long = 30e-6 ");
    std::fs::write(d("truth.toml"), truth).unwrap();
    let r = suncal(
        &[
            "render",
            "--sensor",
            &d("truth.toml"),
            "--points",
            "300",
            "--annuli",
            "8",
            "--fov-deg",
            "68",
            "--seed",
            "4",
            "--backend",
            "cpu",
            "--out",
            &d("set"),
        ],
        None,
    );
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    for f in ["frames.npy", "frames_ideal.npy", "truth.csv", "manifest.json"] {
        assert!(dir.path().join("set").join(f).exists(), "{f}");
    }
    let c = suncal(
        &[
            "calibrate",
            "--dataset",
            &d("set"),
            "--sensor",
            "assets/ss411.toml",
            "--params",
            "rho_x,rho_y,h,gap_long",
            "--solver",
            "gauss-newton",
            "--backend",
            "cpu",
            "--out",
            &d("cal.toml"),
            "--report",
            &d("report"),
        ],
        None,
    );
    assert!(c.status.success(), "{}", String::from_utf8_lossy(&c.stderr));
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("report/report.json")).unwrap()).unwrap();
    let (before, after) =
        (rep["mean_error_rad_before"].as_f64().unwrap(), rep["mean_error_rad_after"].as_f64().unwrap());
    assert!(after < 0.1 * before, "{before} -> {after}");
    let h = &rep["parameters"]["h"];
    assert!((h["value"].as_f64().unwrap() - 4.05e-3).abs() < 5e-6, "{h}");
    assert!(h["std_error"].as_f64().unwrap() > 0.0);
    assert!(dir.path().join("report/fov_error_after.png").exists());
    // The calibrated file is a sensor file every command accepts.
    let f =
        suncal(&["forward", "--sensor", &d("cal.toml"), "--sun", "-", "--out", "-"], Some("id,s0x,s0y,s0z\n0,0,0,1\n"));
    assert!(f.status.success(), "{}", String::from_utf8_lossy(&f.stderr));
    let w = suncal(&["width-fit", "--dataset", &d("set"), "--out", &d("width.toml")], None);
    assert!(w.status.success(), "{}", String::from_utf8_lossy(&w.stderr));
    assert!(dir.path().join("width.png").exists());
    let e = suncal(
        &[
            "estimate",
            "--dataset",
            &d("set"),
            "--algorithm",
            "nlsq",
            "--width-model",
            &d("width.toml"),
            "--backend",
            "cpu",
            "--out",
            &d("est.csv"),
        ],
        None,
    );
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    fails_cleanly(
        &["calibrate", "--dataset", &d("set"), "--params", "rho_x,hh", "--out", &d("x.toml"), "--report", &d("x.json")],
        None,
        "`hh`",
    );
}

#[test]
fn precision_writes_summary_and_rejects_bad_centres() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p");
    let args = [
        "precision",
        "--center-deg",
        "10,30",
        "--repeats",
        "30",
        "--rings",
        "0.005/0.05,0.05/0.3",
        "--controls",
        "10",
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
    ];
    let r = suncal(&args, None);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for k in ["motion_limit_rad", "confidence", "false_alarm_rate", "nrms_min_offset_rad"] {
        assert!(s.get(k).is_some(), "summary.json lacks {k}");
    }
    for f in ["rings.csv", "motion_confidence.png", "rms.png", "nrms.png"] {
        assert!(out.join(f).exists(), "{f}");
    }
    let o = out.to_str().unwrap();
    fails_cleanly(&["precision", "--center-deg", "85,0", "--out", o], None, "--center-deg");
    fails_cleanly(&["precision", "--center-deg", "10,0", "--repeats", "0", "--out", o], None, "--repeats");
    fails_cleanly(&["precision", "--center-deg", "ten", "--out", o], None, "--center-deg");
}

#[test]
fn existing_outputs_need_force_and_two_outputs_need_two_paths() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pts.csv");
    let o = out.to_str().unwrap();
    let args = ["fieldpoints", "--points", "20", "--annuli", "2", "--fov-deg", "60", "--out", o];
    assert!(suncal(&args, None).status.success());
    std::fs::write(&out, "mine").unwrap();
    fails_cleanly(&args, None, "already exists (use --force");
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "mine", "a refused run must not touch the file");
    let mut forced = vec!["--force"];
    forced.extend(args);
    assert!(suncal(&forced, None).status.success());
    assert!(std::fs::read_to_string(&out).unwrap().starts_with("id,"));
    // One path for two outputs is refused before any work.
    let p = dir.path().join("both.csv");
    let p = p.to_str().unwrap();
    fails_cleanly(
        &["fieldpoints", "--points", "20", "--annuli", "2", "--fov-deg", "60", "--out", p, "--platform-out", p],
        None,
        "same path",
    );
}

#[test]
fn an_outputs_folders_are_made_and_a_file_in_their_way_is_refused_first() {
    let dir = tempfile::tempdir().unwrap();
    let nested = dir.path().join("runs/a/pts.csv");
    let args = ["fieldpoints", "--points", "20", "--annuli", "2", "--fov-deg", "60", "--out"];
    assert!(suncal(&[&args[..], &[nested.to_str().unwrap()]].concat(), None).status.success());
    assert!(std::fs::read_to_string(&nested).unwrap().starts_with("id,"));
    // A file where a folder must be: refused before any work, naming the output and the file.
    std::fs::write(dir.path().join("plain"), "mine").unwrap();
    let blocked = dir.path().join("plain/sub/pts.csv");
    fails_cleanly(&[&args[..], &[blocked.to_str().unwrap()]].concat(), None, "plain is not a directory");
    assert_eq!(std::fs::read_to_string(dir.path().join("plain")).unwrap(), "mine");
}

#[test]
fn a_closed_pipe_ends_quietly() {
    // `suncal fieldpoints ... --out - | head -1`: the reader goes away after one line.
    let mut child = Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(["fieldpoints", "--points", "200000", "--annuli", "100", "--fov-deg", "60", "--out", "-"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = [0u8; 16];
    std::io::Read::read_exact(child.stdout.as_mut().unwrap(), &mut first).unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}: {err}", out.status);
    assert!(err.trim().is_empty(), "{err}");
    assert!(first.starts_with(b"id,"));
}

#[test]
fn logs_on_stderr_results_on_stdout_and_one_backend_line() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let r = suncal(
        &[
            "render",
            "--points",
            "40",
            "--annuli",
            "3",
            "--fov-deg",
            "60",
            "--seed",
            "1",
            "--out",
            set.to_str().unwrap(),
        ],
        None,
    );
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{err}");
    assert!(r.stdout.is_empty(), "render prints no results");
    assert_eq!(err.matches("suncal: backend").count(), 1, "the engine choice is logged once: {err}");
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
    // Not a terminal: progress as log lines with count, rate and ETA.
    assert!(err.contains("rendering 40/40 (100%)") && err.contains("/s,"), "{err}");
    if !err.contains("backend gpu") {
        assert!(err.contains("backend cpu (auto"), "auto takes no software adapter: {err}");
    }
    let csv = dir.path().join("est.csv");
    let e = suncal(
        &["estimate", "--dataset", set.to_str().unwrap(), "--algorithm", "centroid", "--out", csv.to_str().unwrap()],
        None,
    );
    let summary = stdout(&e);
    assert!(summary.contains("centroid") && summary.contains("mrad"), "the accuracy summary is a result: {summary}");
    // A rendered set holds its true sensor: calibrating from it needs the nominal one named.
    fails_cleanly(
        &[
            "calibrate",
            "--dataset",
            set.to_str().unwrap(),
            "--params",
            "h",
            "--out",
            dir.path().join("c.toml").to_str().unwrap(),
            "--report",
            dir.path().join("rep").to_str().unwrap(),
        ],
        None,
        "--sensor",
    );
}

#[test]
fn sizes_beyond_memory_are_errors_not_aborts() {
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("x");
    let o = o.to_str().unwrap();
    fails_cleanly(
        &["fieldpoints", "--points", "100000000000", "--annuli", "3", "--fov-deg", "60", "--out", "-"],
        None,
        "--points",
    );
    fails_cleanly(
        &["fieldpoints", "--points", "10", "--annuli", "1000000000", "--fov-deg", "60", "--out", "-"],
        None,
        "annuli",
    );
    fails_cleanly(
        &[
            "render",
            "--points",
            "1000",
            "--annuli",
            "5",
            "--fov-deg",
            "60",
            "--repeats",
            "4000000000",
            "--seed",
            "1",
            "--out",
            o,
        ],
        None,
        "--repeats",
    );
    fails_cleanly(&["precision", "--center-deg", "10,0", "--rings", "1e-9/1", "--out", o], None, "--rings");
    fails_cleanly(&["ekf", "--sensor", "generic", "--seed", "1", "--dt", "1e-7", "--out", o], None, "steps");
    fails_cleanly(&["ekf", "--sensor", "generic", "--seed", "1", "--runs", "10000000", "--out", o], None, "--runs");
    fails_cleanly(&["bench", "--n", "1000000000000"], None, "--n");
    let text = include_str!("../assets/ss411.toml").replace("pixels = 256", "pixels = 1000000000");
    let s = dir.path().join("big.toml");
    std::fs::write(&s, text).unwrap();
    fails_cleanly(
        &["forward", "--sensor", s.to_str().unwrap(), "--sun", "-", "--out", "-"],
        Some("id,s0x,s0y,s0z\n"),
        "pixels",
    );
    assert!(!std::path::Path::new(o).exists(), "a refused run writes nothing");
}

#[test]
fn scaled_sun_vectors_keep_their_answer() {
    let unit = stdout(&suncal(&["forward", "--sun", "-", "--out", "-"], Some("id,s0x,s0y,s0z\n0,0.1,0.2,0.97\n")));
    for k in ["1e200", "1e-170"] {
        let v: f64 = k.parse().unwrap();
        let input = format!("id,s0x,s0y,s0z\n0,{:e},{:e},{:e}\n", 0.1 * v, 0.2 * v, 0.97 * v);
        let scaled = stdout(&suncal(&["forward", "--sun", "-", "--out", "-"], Some(&input)));
        let row = |t: &str| t.lines().nth(1).unwrap().split(',').map(str::to_string).collect::<Vec<_>>();
        let (a, b) = (row(&unit), row(&scaled));
        assert_eq!(b[6], "ok", "{k}: {scaled}");
        for c in 1..5 {
            let (x, y): (f64, f64) = (a[c].parse().unwrap(), b[c].parse().unwrap());
            assert!((x - y).abs() < 1e-9, "{k}: column {c}: {x} vs {y}");
        }
    }
}

#[test]
#[cfg(unix)]
fn sigterm_removes_the_runs_temporaries() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let child = Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(["render", "--points", "60000", "--annuli", "60", "--fov-deg", "60", "--seed", "1", "--backend", "cpu"])
        .arg("--out")
        .arg(&set)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until the hidden dataset directory exists, then interrupt as Slurm's time limit does.
    let hidden = |d: &std::path::Path| {
        std::fs::read_dir(d)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with(".set."))
            .count()
    };
    let t0 = std::time::Instant::now();
    while hidden(dir.path()) == 0 && t0.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    let killed = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(killed.success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(128 + 15), "{err}");
    assert!(err.contains("interrupted by signal 15"), "{err}");
    assert_eq!(hidden(dir.path()), 0, "temporaries or lock left behind");
    assert!(!set.exists(), "an interrupted render leaves no dataset");
}

/// Runs without XDG_RUNTIME_DIR share one private runtime directory per user in the temp
/// directory (they do not leave one per run behind), and one that others may enter is not used.
#[cfg(unix)]
#[test]
fn the_runtime_directory_is_one_per_user_and_private() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().unwrap();
    let run = || {
        let mut child = Command::new(env!("CARGO_BIN_EXE_suncal"))
            .args(["forward", "--sun", "-", "--out", "-"])
            .env_remove("XDG_RUNTIME_DIR")
            .env("TMPDIR", tmp.path())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(b"id,s0x,s0y,s0z\n0,0.1,0.2,0.97\n").unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    for _ in 0..3 {
        run();
    }
    let names: Vec<String> =
        std::fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names.len(), 1, "{names:?}");
    assert!(names[0].starts_with("suncal-runtime-"), "{names:?}");
    let dir = tmp.path().join(&names[0]);
    assert_eq!(std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777, 0o700);
    // Opened up by someone: left alone (not re-permissioned, not used, nothing added beside it).
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    run();
    assert_eq!(std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777, 0o755);
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
}

/// `bench calibrate` on a few observations: the scalar loop, the lanes on every instruction set
/// this CPU has and the pool, each timed, for the cost and for the residuals; the cost's lanes
/// within 2 ulp of the scalar loop (the polynomial `atan2`), the residuals' bit for bit; a count
/// past its limit is refused.
#[test]
fn bench_calibrate_times_the_cost_and_residuals_on_every_path() {
    let out = suncal(&["bench", "calibrate", "--n", "100"], None);
    let text = stdout(&out);
    for part in ["cpu f64 scalar loop (1 thread)", "cpu f64 lanes of 16, sse2 (1 thread)", "cpu f64 lanes, pool ("] {
        assert!(text.contains(part), "{part} missing:\n{text}");
    }
    assert_eq!(text.matches("us/evaluation").count(), text.lines().filter(|l| l.contains("cpu f64")).count());
    let at = text.find("worst ").unwrap_or_else(|| panic!("no worst ulp line:\n{text}")) + "worst ".len();
    let worst: f64 = text[at..].split_whitespace().next().and_then(|v| v.parse().ok()).expect("a number of ulps");
    assert!(worst <= 2.0, "lanes {worst} ulp from the scalar loop:\n{text}");
    // The residuals' section: its own rows, and the lanes give the scalar loop's bits.
    let residuals =
        text.split("calibration residuals").nth(1).unwrap_or_else(|| panic!("no residuals section:\n{text}"));
    assert!(residuals.matches("us/evaluation").count() >= 3, "residual rows missing:\n{text}");
    assert!(residuals.contains("lanes against the scalar loop: 0 components of different bits"), "{text}");
    fails_cleanly(&["bench", "calibrate", "--n", "2000000"], None, "--n");
}

/// A noisy set without its ideal frames (deleted to save space) still estimates, with a note; a
/// set whose noisy frames are gone is refused rather than read as its ideal frames.
#[test]
fn a_set_needs_the_frames_it_reads_and_only_those() {
    let dir = tempfile::tempdir().unwrap();
    let set = dir.path().join("set");
    let (set_s, out) = (set.to_str().unwrap(), dir.path().join("e.csv"));
    let render = ["render", "--points", "40", "--annuli", "3", "--fov-deg", "40", "--seed", "2", "--out", set_s];
    stdout(&suncal(&render, None));
    let ideal = std::fs::read(set.join("frames_ideal.npy")).unwrap();
    std::fs::remove_file(set.join("frames_ideal.npy")).unwrap();
    let out_s = out.to_str().unwrap();
    let estimate =
        ["--force", "estimate", "--backend", "cpu", "--algorithm", "centroid", "--dataset", set_s, "--out", out_s];
    let r = suncal(&estimate, None);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{err}");
    assert!(err.contains("names frames_ideal.npy, which is not in") && err.contains("(not read here)"), "{err}");
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 41);
    std::fs::write(set.join("frames_ideal.npy"), ideal).unwrap();
    std::fs::remove_file(set.join("frames.npy")).unwrap();
    fails_cleanly(&estimate, None, "names frames.npy as the frames");
    // The frames file named in place of its set: the message names the set.
    let file = set.join("frames_ideal.npy");
    let named = ["estimate", "--backend", "cpu", "--algorithm", "centroid", "--dataset", file.to_str().unwrap()];
    fails_cleanly(&[&named[..], &["--out", out_s]].concat(), None, &format!("(the set is {set_s})"));
}

/// `bench numpy` checks what it will read before it times anything: a missing script, an
/// interpreter that cannot run or has no numpy, an `--n` it would not use, each one line naming
/// the flag.
#[test]
fn bench_numpy_names_a_missing_input_before_timing() {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/bench/numpy_ref.py");
    fails_cleanly(&["bench", "numpy", "--numpy", "/nonexistent/numpy_ref.py"], None, "no numpy script /nonexistent/");
    // --n sizes the set it renders without --dataset: with one, or without estimators, a mistake.
    fails_cleanly(&["bench", "numpy", "--dataset", "/tmp", "--n", "500"], None, "--n is the size of the set");
    fails_cleanly(&["bench", "numpy", "--parts", "calibrate", "--n", "500"], None, "--n is the size of the set");
    fails_cleanly(&["bench", "numpy", "--n", "2000000"], None, "at most 1000000 (got 2000000)");
    fails_cleanly(
        &["bench", "numpy", "--numpy", script, "--python", "/nonexistent/python3"],
        None,
        "cannot run --python /nonexistent/python3",
    );
    fails_cleanly(&["bench", "numpy", "--numpy", script, "--python", "false"], None, "cannot import numpy");
}

/// `bench image` on two frames: the CPU twins' three lines, and on an adapter the GPU's, whose
/// Jacobian step (renders and stage together) must give the twins' normal equations.
#[test]
fn bench_image_gives_the_jacobian_step_of_every_backend() {
    let out = suncal(&["bench", "image", "--n", "2"], None);
    let text = stdout(&out);
    for part in ["derivative renders", "stage image_normal", "the whole step"] {
        assert!(text.contains("cpu twins (rayon, ") && text.contains(part), "{part} missing:\n{text}");
    }
    fails_cleanly(&["bench", "image", "--n", "1000000"], None, "--n");
    if text.contains("gpu: unavailable") {
        let required = std::env::var("SUNCAL_REQUIRE_GPU").is_ok_and(|v| v == "1");
        assert!(!required, "SUNCAL_REQUIRE_GPU=1 but bench image found no GPU:\n{text}");
        eprintln!("no GPU adapter, skipping the GPU half of bench_image_gives_the_jacobian_step_of_every_backend");
        return;
    }
    let number_after = |key: &str| -> f64 {
        let at = text.find(key).unwrap_or_else(|| panic!("'{key}' missing:\n{text}")) + key.len();
        text[at..].split_whitespace().next().unwrap().trim_end_matches(',').parse().unwrap()
    };
    // f32 renders of two implementations: the frames agree to about 1e-8 of full scale, the
    // derivative frames (differences over a 1e-2 step) to about 1e-6 of themselves.
    assert!(number_after("max |d JtJ|") < 1e-4, "{text}");
    assert!(number_after("|d Jtr|") < 1e-3, "{text}");
}
