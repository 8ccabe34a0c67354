//! A hostile or careless user, one representative case of every class of issue 13: sizes beyond
//! memory, unbounded loops, wrong successes, data loss, concurrent writers, signals and kills,
//! leftovers. (The readers are fuzzed in tests/fuzz.rs.) Every failure must be one line naming
//! the flag, file, key or row, with exit code 1 — never a panic, an abort or a silent success.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn suncal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_suncal")).args(args).stdin(Stdio::null()).output().unwrap()
}

/// Exit 1, one `error:` line naming `needle`, no panic, within `limit`.
fn refused(args: &[&str], needle: &str) {
    let t0 = Instant::now();
    let out = suncal(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(t0.elapsed() < Duration::from_secs(20), "{args:?} took {:?}: an unbounded loop", t0.elapsed());
    assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert_eq!(errors.len(), 1, "{args:?}: {err}");
    assert!(!err.contains("panicked") && !err.contains("internal error") && !err.contains("memory allocation"));
    assert!(errors[0].contains(needle), "{args:?}: `{needle}` not in {err}");
}

fn ok(args: &[&str]) -> String {
    let out = suncal(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn sensor_with(dir: &Path, from: &str, to: &str) -> PathBuf {
    let text = suncal::sensor::DEFAULT_SENSOR_TOML.replacen(from, to, 1);
    assert_ne!(text, suncal::sensor::DEFAULT_SENSOR_TOML, "`{from}` not in the default sensor");
    let p = dir.join("hostile.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Hidden temporaries (`.NAME.tmp-PID`, `.NAME.old-PID`, locks) in `dir`.
fn hidden(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect()
}

#[test]
fn sizes_beyond_memory_and_unbounded_work_are_refused_up_front() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o");
    refused(
        &["render", "--points", "100000000000", "--annuli", "8", "--fov-deg", "60", "--seed", "1", "--out", s(&out)],
        "--points",
    );
    refused(
        &[
            "render",
            "--points",
            "1000",
            "--annuli",
            "8",
            "--fov-deg",
            "60",
            "--repeats",
            "4000000",
            "--seed",
            "1",
            "--out",
            s(&out),
        ],
        "frames",
    );
    let big = sensor_with(t.path(), "pixels = 256", "pixels = 1000000000");
    refused(
        &[
            "render",
            "--sensor",
            s(&big),
            "--points",
            "10",
            "--annuli",
            "1",
            "--fov-deg",
            "30",
            "--seed",
            "1",
            "--out",
            s(&out),
        ],
        "pixels",
    );
    refused(&["ekf", "--runs", "10000000", "--seed", "1", "--out", s(&out)], "runs");
    refused(&["bench", "forward", "--n", "1000000000000"], "--n");
    assert!(!out.exists());
}

#[test]
fn physically_absurd_or_broken_inputs_are_never_a_success() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("o.csv");
    // A metres/millimetres slip, a NaN in a section: named with key and unit.
    let slip = sensor_with(t.path(), "h = 4.0e-3 ", "h = 4.0e-6 ");
    refused(&["forward", "--sensor", s(&slip), "--sun", "-", "--out", s(&out)], "`h`");
    let nan = sensor_with(t.path(), "rx = 0.0", "rx = nan");
    refused(&["forward", "--sensor", s(&nan), "--sun", "-", "--out", s(&out)], "boresight.rx");
    // A CSV with a column twice, a zero sun vector: named with the row or column.
    let dup = t.path().join("dup.csv");
    std::fs::write(&dup, "id,s0x,s0y,s0z,s0x\n0,0,0,1,0\n").unwrap();
    refused(&["forward", "--sun", s(&dup), "--out", s(&out)], "duplicate column `s0x`");
    let zero = t.path().join("zero.csv");
    std::fs::write(&zero, "id,s0x,s0y,s0z\n0,0,0,1\n1,0,0,0\n").unwrap();
    refused(&["render", "--sun", s(&zero), "--seed", "1", "--out", s(&t.path().join("d"))], "row 2");
    // A sweep draw outside the physical ranges is rejected and counted, never run.
    let spec = t.path().join("s.toml");
    std::fs::write(
        &spec,
        "seed = 1\n[points]\ncount = 10\nannuli = 1\nfov_deg = 30\n[[vary]]\nkey = \"h\"\nvalues = [4e-6]\n",
    )
    .unwrap();
    let sweep = t.path().join("sw");
    ok(&["sweep", "--spec", s(&spec), "--out", s(&sweep), "--backend", "cpu"]);
    let csv = std::fs::read_to_string(sweep.join("results.csv")).unwrap();
    assert!(csv.lines().nth(1).unwrap().contains("non_physical"), "{csv}");
}

#[test]
fn outputs_never_destroy_what_they_do_not_own() {
    let t = tempfile::tempdir().unwrap();
    let mine = t.path().join("mine");
    std::fs::create_dir(&mine).unwrap();
    std::fs::write(mine.join("thesis.tex"), "years of work").unwrap();
    let render = |out: &str, extra: &[&str]| {
        let mut a = vec![
            "render",
            "--points",
            "20",
            "--annuli",
            "2",
            "--fov-deg",
            "40",
            "--seed",
            "1",
            "--backend",
            "cpu",
            "--out",
            out,
        ];
        a.extend_from_slice(extra);
        a.iter().map(|x| x.to_string()).collect::<Vec<String>>()
    };
    let args = render(s(&mine), &[]);
    let v: Vec<&str> = args.iter().map(|x| x.as_str()).collect();
    refused(&[&["--force"], &v[..]].concat(), "not a suncal dataset");
    refused(
        &[&["--force"], &render(".", &[]).iter().map(|x| x.as_str()).collect::<Vec<_>>()[..]].concat(),
        "may replace",
    );
    assert_eq!(std::fs::read_to_string(mine.join("thesis.tex")).unwrap(), "years of work");
    // An output through a symbolic link is refused even with --force.
    let link = t.path().join("link");
    std::os::unix::fs::symlink(&mine, &link).unwrap();
    let args = render(s(&link), &[]);
    refused(&[&["--force"], &args.iter().map(|x| x.as_str()).collect::<Vec<_>>()[..]].concat(), "symbolic link");
}

#[test]
fn kill_9_during_a_forced_replace_leaves_a_complete_dataset_and_stale_temporaries_go_on_request() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("set");
    let args = |seed: &str| -> Vec<String> {
        [
            "--force",
            "render",
            "--points",
            "3000",
            "--annuli",
            "10",
            "--fov-deg",
            "60",
            "--seed",
            seed,
            "--backend",
            "cpu",
            "--out",
            s(&out),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect()
    };
    ok(&args("1").iter().map(|x| x.as_str()).collect::<Vec<_>>());
    // Kill -9 at spread moments of a replacement: the name always holds a whole dataset (the
    // old one or the new one), never a half-written or missing one.
    for (k, ms) in [30u64, 200, 450, 800, 1300].into_iter().enumerate() {
        let mut child = Command::new(env!("CARGO_BIN_EXE_suncal"))
            .args(args(&(k + 2).to_string()))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(ms));
        let _ = child.kill();
        child.wait().unwrap();
        let ds = suncal::dataset::Dataset::load(&out, None)
            .unwrap_or_else(|e| panic!("after a kill at {ms} ms the dataset is broken: {e}"));
        assert_eq!(ds.frames.len(), 3000 * 256, "after a kill at {ms} ms");
    }
    // What the kills left is reported on the next run and removed with --remove-stale.
    let left = hidden(t.path());
    assert!(!left.is_empty(), "kill -9 mid-render leaves its temporary: the kills came too late to test anything");
    let err = ok(&args("9").iter().map(|x| x.as_str()).collect::<Vec<_>>());
    assert!(err.contains("--remove-stale"), "stale temporaries not reported: {left:?} / {err}");
    let mut a = args("9");
    a.insert(0, "--remove-stale".into());
    ok(&a.iter().map(|x| x.as_str()).collect::<Vec<_>>());
    assert!(hidden(t.path()).is_empty(), "left behind: {:?}", hidden(t.path()));
}

#[test]
fn concurrent_writers_to_one_output_fail_cleanly() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("set");
    let args = [
        "render",
        "--points",
        "6000",
        "--annuli",
        "12",
        "--fov-deg",
        "60",
        "--seed",
        "1",
        "--backend",
        "cpu",
        "--out",
        s(&out),
    ];
    let mut first = Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let lock = t.path().join(".set.lock");
    let t0 = Instant::now();
    while !lock.exists() && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(5));
    }
    refused(&[&["--force"], &args[..]].concat(), "being written by another suncal");
    assert!(first.wait().unwrap().success(), "the first writer must finish unharmed");
    assert!(suncal::dataset::Dataset::load(&out, None).is_ok());
}

#[test]
fn sigterm_and_sigint_leave_no_temporaries() {
    for sig in ["-TERM", "-INT"] {
        let t = tempfile::tempdir().unwrap();
        let out = t.path().join("set");
        let mut child = Command::new(env!("CARGO_BIN_EXE_suncal"))
            .args([
                "render",
                "--points",
                "6000",
                "--annuli",
                "12",
                "--fov-deg",
                "60",
                "--seed",
                "1",
                "--backend",
                "cpu",
                "--out",
                s(&out),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        while hidden(t.path()).is_empty() && t0.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(Command::new("kill").args([sig, &child.id().to_string()]).status().unwrap().success());
        let code = child.wait().unwrap().code();
        assert_eq!(code, Some(if sig == "-TERM" { 143 } else { 130 }), "{sig}");
        assert!(hidden(t.path()).is_empty(), "{sig} left {:?}", hidden(t.path()));
        assert!(!out.exists(), "{sig}: a half-rendered dataset appeared");
    }
}

/// `bench numpy` renders a set of hundreds of megabytes into the temp directory when given none;
/// a Ctrl-C (SIGINT to the whole process group, the bench and its render) leaves none of it.
#[cfg(unix)]
#[test]
fn an_interrupted_bench_leaves_no_scratch() {
    use std::os::unix::process::CommandExt as _;
    let t = tempfile::tempdir().unwrap();
    let scratch = |dir: &Path| -> Vec<String> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("suncal-bench-numpy-"))
            .collect()
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/numpy_ref.py");
    // `true -c "import numpy"` succeeds: the bench gets past its checks without a Python.
    let mut bench = Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(["bench", "numpy", "--python", "true", "--parts", "estimate", "--n", "100000", "--numpy", s(&script)])
        .env("TMPDIR", t.path())
        .process_group(0)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Until the render is writing its frames inside the bench's scratch directory (past making
    // its files: a render that makes one after the bench's clean-up makes its folders again).
    let t0 = Instant::now();
    let rendering = || {
        scratch(t.path()).iter().any(|d| {
            let dir = t.path().join(d);
            hidden(&dir)
                .iter()
                .any(|h| std::fs::metadata(dir.join(h).join("frames.npy")).is_ok_and(|m| m.len() > 1 << 20))
        })
    };
    while !rendering() && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(rendering(), "the bench never started its render: {:?}", scratch(t.path()));
    let group = format!("-{}", bench.id());
    assert!(Command::new("kill").args(["-INT", "--", &group]).status().unwrap().success());
    // The bench waits for its render to stop before it removes the scratch and exits.
    assert_eq!(bench.wait().unwrap().code(), Some(130));
    assert!(scratch(t.path()).is_empty(), "left {:?}", scratch(t.path()));
}

/// A signal to the bench alone (`kill PID`, as a job scheduler or a script may send it) stops its
/// running child too, before the bench removes its scratch: no process of the bench outlives
/// it, and nothing is written back into the removed directory.
#[cfg(target_os = "linux")]
#[test]
fn a_bench_signalled_alone_stops_its_child() {
    let t = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/numpy_ref.py");
    let mut bench = Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(["bench", "numpy", "--python", "true", "--parts", "estimate", "--n", "100000", "--numpy", s(&script)])
        .env("TMPDIR", t.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Processes whose command line names the bench's temp directory: its render.
    let tmp = t.path().to_string_lossy().into_owned();
    let children = || -> Vec<String> {
        std::fs::read_dir("/proc")
            .unwrap()
            .filter_map(|e| std::fs::read(e.ok()?.path().join("cmdline")).ok())
            .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
            .filter(|c| c.contains(&tmp) && c.contains(" render "))
            .collect()
    };
    let t0 = Instant::now();
    while children().is_empty() && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(!children().is_empty(), "the bench never started its render");
    assert!(Command::new("kill").args(["-TERM", &bench.id().to_string()]).status().unwrap().success());
    assert_eq!(bench.wait().unwrap().code(), Some(143));
    assert_eq!(children(), Vec::<String>::new(), "outlived the bench");
    let left: Vec<_> = std::fs::read_dir(t.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("suncal-bench-numpy-"))
        .collect();
    assert!(left.is_empty(), "left {left:?}");
}

#[test]
fn a_dataset_larger_than_memory_is_an_error_not_a_kill() {
    let Some(avail) = suncal::io::available_memory() else {
        eprintln!("skipping: no /proc/meminfo here");
        return;
    };
    // A sparse frames.npy whose header and length claim 4x the available memory of u16 frames:
    // costs no disk, and reading it must stop before allocating.
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("frames.npy");
    let rows = (4 * avail / 512).max(1) as usize;
    let mut bytes = suncal::dataset::npy::npy_header(suncal::dataset::npy::Dtype::U16, rows, 256);
    let header = bytes.len() as u64;
    bytes.truncate(header as usize);
    std::fs::write(&p, &bytes).unwrap();
    std::fs::OpenOptions::new().write(true).open(&p).unwrap().set_len(header + rows as u64 * 512).unwrap();
    let Err(e) = suncal::dataset::npy::read_npy(&p) else { panic!("a file beyond memory was read") };
    let e = e.to_string();
    assert!(e.contains("memory available") && e.contains("frames.npy"), "{e}");
}
