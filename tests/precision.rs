//! The thesis settings of `suncal precision`: the calibration-bias setting (`--estimate-sensor`),
//! the precision map's fresh noise per centre and its failed centres, Figs 4.2/4.3, and the
//! sensor presets those options take by name. Numbers are printed (`--nocapture`).

use suncal::engine::Engine;
use suncal::estimate::Algorithm;
use suncal::precision::{error_points, map_seed, parse_rings, precision_map, run_test, PrecisionConfig};
use suncal::progress::Silent;
use suncal::render::run::Renderer;
use suncal::render::RenderOptions;
use suncal::sensor::load_sensor;
use suncal::Sensor;

/// A small test: 24 reference images, four rings out to 0.04 deg of 12 points, no controls.
fn small(center_deg: (f64, f64), seed: u64) -> PrecisionConfig {
    PrecisionConfig {
        center: (center_deg.0.to_radians(), center_deg.1.to_radians()),
        repeats: 24,
        rings: parse_rings("0.01/0.04").unwrap(),
        ring_points: 12,
        controls: 0,
        confidence: 0.95,
        platform_sigma: 0.0,
        seed,
    }
}

/// A sensor as calibration leaves it wrong: 1 % thicker glass, a 0.2 deg array angle error.
fn true_sensor() -> Sensor {
    let mut s = Sensor::ss411();
    s.h *= 1.01;
    s.psi += 0.2f64.to_radians();
    s
}

#[test]
fn estimating_with_the_wrong_sensor_adds_a_bias_that_bias_removal_takes_out() {
    let (truth, nominal) = (true_sensor(), Sensor::ss411());
    let cfg = small((25.0, 30.0), 4);
    let same = run_test(&truth, &truth, &cfg, Algorithm::Nlsq, &Engine::Cpu).unwrap();
    let wrong = run_test(&truth, &nominal, &cfg, Algorithm::Nlsq, &Engine::Cpu).unwrap();
    let (a, b) = (same.summary.rings.last().unwrap(), wrong.summary.rings.last().unwrap());
    eprintln!(
        "ring {:.2e} rad: matched sensor raw {:.3e} / corrected {:.3e} rad; nominal sensor raw {:.3e} / corrected {:.3e} rad",
        a.offset_rad, a.rms_raw_rad, a.rms_rad, b.rms_raw_rad, b.rms_rad
    );
    // The wrong sensor's estimates are biased far beyond the noise ...
    assert!(b.rms_raw_rad > 10.0 * a.rms_raw_rad, "raw rms {} (nominal) vs {} (matched)", b.rms_raw_rad, a.rms_raw_rad);
    // ... by a bias nearly constant over a small ring, which the best rotation removes.
    assert!(b.rms_rad < 2.0 * a.rms_rad + 2e-5, "corrected rms {} (nominal) vs {} (matched)", b.rms_rad, a.rms_rad);
    // The same frames: the bias is in the estimator, not the rendering.
    assert_eq!(same.set.truth, wrong.set.truth);
    // Figs 4.2/4.3's points agree with the ring statistics.
    let pts = error_points(&cfg, &wrong.set, &wrong.est);
    let last = cfg.rings.len() - 1;
    let ring: Vec<_> = pts.iter().filter(|p| p.ring == last).collect();
    assert_eq!(ring.len(), b.n);
    let rms = |f: &dyn Fn(&suncal::precision::ErrorPoint) -> [f64; 2]| {
        (ring.iter().map(|p| f(p)[0].powi(2) + f(p)[1].powi(2)).sum::<f64>() / ring.len() as f64).sqrt()
    };
    assert!((rms(&|p| p.before) / b.rms_raw_rad - 1.0).abs() < 1e-3, "{} vs {}", rms(&|p| p.before), b.rms_raw_rad);
    assert!((rms(&|p| p.after) / b.rms_rad - 1.0).abs() < 1e-2, "{} vs {}", rms(&|p| p.after), b.rms_rad);
    // A sensor of another pixel count cannot estimate these frames.
    let mut half = Sensor::ss411();
    half.pixels = 128;
    let e = run_test(&truth, &half, &cfg, Algorithm::Nlsq, &Engine::Cpu).unwrap_err();
    assert!(e.to_string().contains("--estimate-sensor"), "{e}");
}

#[test]
fn every_map_centre_draws_fresh_noise() {
    let s = Sensor::ss411();
    let base = small((0.0, 0.0), 9);
    let cells = precision_map(&s, &s, &base, Algorithm::Nlsq, &Engine::Cpu, 3, 3, &Silent).unwrap();
    // A 3x3 grid over +-66.5 deg: the corners lie outside the field of view, five centres remain.
    assert_eq!(cells.len(), 5);
    let mut seeds: Vec<u64> = cells.iter().map(|c| c.seed).collect();
    seeds.sort();
    seeds.dedup();
    assert_eq!(seeds.len(), cells.len(), "two centres share their draws");
    assert!(!seeds.contains(&base.seed), "a centre reuses the base test's draws");
    // Each cell is the test at its centre with its own seed (so its draws are its own) ...
    let c = &cells[2];
    assert_eq!(c.seed, map_seed(base.seed, 4));
    let cfg = PrecisionConfig { center: (0.0, 0.0), seed: c.seed, ..base.clone() };
    let alone = run_test(&s, &s, &cfg, Algorithm::Nlsq, &Engine::Cpu).unwrap().summary;
    assert_eq!(c.result, Ok((alone.motion_limit_interp_rad, alone.rings[3].rms_rad)));
    // ... and another seed's noise is another noise: the same frame under two cells' seeds.
    let frame = |seed| Renderer::new(&s, RenderOptions::default(), seed).render_cpu(0, &[[0.0, 0.0, 1.0]]).counts;
    assert_ne!(frame(cells[0].seed), frame(cells[1].seed));
}

#[test]
fn failed_map_centres_are_kept_with_their_reason() {
    // An estimator that believes a 30 deg field of view: every frame of the outer centres (66.5
    // deg off boresight) comes out `out_of_fov`, so their tests have no estimates.
    let s = Sensor::ss411();
    let mut narrow = s.clone();
    narrow.field.fov_half_angle_deg = 30.0;
    let base = small((0.0, 0.0), 2);
    let cells = precision_map(&s, &narrow, &base, Algorithm::Nlsq, &Engine::Cpu, 3, 0, &Silent).unwrap();
    assert_eq!(cells.len(), 5, "a failed centre was dropped");
    let failed: Vec<_> = cells.iter().filter(|c| c.result.is_err()).collect();
    eprintln!("failed centres: {:?}", failed.iter().map(|c| (c.x_deg, c.y_deg, c.result.clone())).collect::<Vec<_>>());
    assert_eq!(failed.len(), 4, "the four outer centres must fail");
    for c in &failed {
        assert!(c.x_deg.hypot(c.y_deg) > 60.0);
        let e = c.result.as_ref().unwrap_err();
        assert!(e.contains("reference frames gave a sun vector"), "{e}");
    }
    assert!(cells.iter().any(|c| c.result.is_ok()), "the boresight centre failed too");
}

#[test]
fn precision_binary_reports_failed_centres_and_writes_the_error_figures() {
    let tmp = tempfile::tempdir().unwrap();
    // Estimated with a sensor that believes a 30 deg field of view: the outer centres fail.
    let narrow = tmp.path().join("narrow.toml");
    std::fs::write(
        &narrow,
        suncal::sensor::DEFAULT_SENSOR_TOML.replace("fov_half_angle_deg = 70.0", "fov_half_angle_deg = 30.0"),
    )
    .unwrap();
    let out = tmp.path().join("p");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(["precision", "--center-deg", "10,20", "--repeats", "12", "--rings", "0.01/0.03", "--ring-points", "8"])
        .args(["--controls", "0", "--backend", "cpu", "--map", "3", "--sensor", "ss256", "--estimate-sensor"])
        .arg(&narrow)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let (so, se) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{se}");
    assert!(so.contains("centre(s) failed"), "{so}");
    let csv = std::fs::read_to_string(out.join("map.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 5, "{csv}");
    for f in ["errors_before.png", "errors_after.png", "map_rms.png", "map_motion_limit.png"] {
        assert!(image::open(out.join(f)).is_ok(), "{f}");
    }
    let sum: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert!(!sum["map"]["failed"].as_array().unwrap().is_empty());
    assert_eq!(sum["estimate_sensor"], narrow.display().to_string());
    // A bad --estimate-sensor: one line naming the option, exit 1.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_suncal"))
        .args(["precision", "--center-deg", "10,20", "--estimate-sensor", "no_such.toml", "--out"])
        .arg(tmp.path().join("q"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1));
    assert!(e.trim().lines().count() == 1 && e.contains("--estimate-sensor") && e.contains("no_such.toml"), "{e}");
}

#[test]
fn presets_parse_and_differ_where_they_should() {
    let (a, b) = (Sensor::preset("ss411").unwrap(), Sensor::preset("ss256").unwrap());
    assert_eq!(a, Sensor::ss411());
    assert!(Sensor::preset("ss999").is_none());
    // One design (thesis §1 and Table 2.1 model both): the calibration model and the physics agree ...
    let strip = |s: &Sensor| {
        let mut s = s.clone();
        s.detector.serial_seed = 0;
        s
    };
    assert_eq!(strip(&a), strip(&b));
    // ... but they are two units: other serial seeds, other fixed patterns.
    assert_ne!(a.detector.serial_seed, b.detector.serial_seed);
    assert_ne!(suncal::render::gain_pattern(&a, false), suncal::render::gain_pattern(&b, false));
    assert_ne!(suncal::render::dark_pattern(&a, false), suncal::render::dark_pattern(&b, false));
    // Every number of the preset file says where it comes from.
    let text = suncal::sensor::PRESETS[1].1;
    for line in text.lines().filter(|l| l.contains('=') && !l.trim_start().starts_with('#')) {
        assert!(line.contains('#'), "ss256.toml: `{line}` cites nothing");
    }
    // By name wherever a sensor file is taken.
    assert_eq!(load_sensor(std::path::Path::new("ss256")).unwrap(), b);
}

#[test]
fn a_preset_name_that_is_also_a_file_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("ss256"), suncal::sensor::DEFAULT_SENSOR_TOML).unwrap();
    std::fs::write(tmp.path().join("sun.csv"), "id,s0x,s0y,s0z\n0,0.1,0.2,0.97\n").unwrap();
    let run = |sensor: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_suncal"))
            .current_dir(tmp.path())
            .args(["forward", "--sensor", sensor, "--sun", "sun.csv", "--out", "-"])
            .output()
            .unwrap()
    };
    let o = run("ss256");
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.trim().lines().count() == 1 && e.contains("./ss256"), "{e}");
    // The file by its path, and the other preset by its name.
    for ok in ["./ss256", "ss411"] {
        let o = run(ok);
        assert!(o.status.success(), "{ok}: {}", String::from_utf8_lossy(&o.stderr));
    }
}
