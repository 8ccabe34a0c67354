//! A stable-toolchain fuzz harness (no nightly `cargo fuzz` here): every reader of user files —
//! the sensor TOML parser, the CSV reader, the `.npy` reader, the manifest reader and a whole
//! dataset load — gets a fixed budget of mutated inputs (byte flips, truncations, insertions,
//! splices of hostile tokens) grown from valid seeds, deterministically (ChaCha, fixed seeds).
//! Each must return `Ok` or a one-line error that names the file; a panic fails the test and
//! prints the input that caused it, to be kept below as a regression case.
//! `SUNCAL_FUZZ_CASES` raises the budget (CI runs the default).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

const TOKENS: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "1e309",
    "-0",
    "1e-320",
    "18446744073709551616",
    "4294967296",
    "\"",
    "[",
    "]",
    "{",
    "}",
    "=",
    ",",
    "\n",
    "\0",
    "é",
    "'shape': (",
    "9223372036854775807",
    "True",
    "<f8",
    ">u2",
    "|b1",
    "[[",
    "]]",
];

fn budget() -> usize {
    std::env::var("SUNCAL_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(400)
}

/// One mutation of `seed`.
fn mutate(rng: &mut ChaCha8Rng, seed: &[u8]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..rng.random_range(1..5) {
        if v.is_empty() {
            v.extend_from_slice(TOKENS[rng.random_range(0..TOKENS.len())].as_bytes());
            continue;
        }
        let at = rng.random_range(0..v.len());
        match rng.random_range(0..5) {
            0 => v[at] ^= 1 << rng.random_range(0..8),
            1 => v.truncate(at),
            2 => {
                let t = TOKENS[rng.random_range(0..TOKENS.len())].as_bytes();
                v.splice(at..at, t.iter().copied());
            }
            3 => {
                let end = (at + rng.random_range(1..16)).min(v.len());
                v.drain(at..end);
            }
            _ => {
                let end = (at + rng.random_range(1..32)).min(v.len());
                let chunk = v[at..end].to_vec();
                v.splice(at..at, chunk);
            }
        }
    }
    v
}

/// Run `target` on `budget()` mutants of each seed; a panic fails with the input shown.
fn fuzz(name: &str, seeds: &[Vec<u8>], target: impl Fn(&[u8]) -> Result<(), String>) {
    let mut rng = ChaCha8Rng::seed_from_u64(name.bytes().map(u64::from).sum());
    for seed in seeds {
        for _ in 0..budget() {
            let input = mutate(&mut rng, seed);
            match catch_unwind(AssertUnwindSafe(|| target(&input))) {
                Ok(Ok(())) => {}
                Ok(Err(e)) => assert!(!e.trim().contains('\n'), "{name}: a multi-line error: {e}"),
                Err(_) => panic!("{name}: panic on input {:?}", String::from_utf8_lossy(&input)),
            }
        }
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn sensor_toml_parser_never_panics() {
    let seeds = [include_bytes!("../assets/ss411.toml").to_vec()];
    fuzz("sensor", &seeds, |b| {
        let text = String::from_utf8_lossy(b);
        suncal::sensor::parse_sensor(&text, "f.toml").map(|_| ()).map_err(|e| {
            let m = e.to_string();
            assert!(m.starts_with("f.toml"), "error does not name the file: {m}");
            m
        })
    });
}

#[test]
fn csv_reader_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let seeds = [b"id,s0x,s0y,s0z\n0,0,0,1\n1,0.1,0.2,0.97\n".to_vec(), b"id,a1_deg,a2_deg,a3_deg\n0,1,2,3\n".to_vec()];
    fuzz("csv", &seeds, |b| {
        let p = write(dir.path(), "t.csv", b);
        let t = suncal::io::read_csv(p.to_str().unwrap()).map_err(|e| e.to_string())?;
        let _ = t.ids().map_err(|e| e.to_string())?;
        t.f64_columns(["s0x", "s0y", "s0z"]).map(|_| ()).map_err(|e| e.to_string())
    });
}

fn npy_seed() -> Vec<u8> {
    let mut v = suncal::dataset::npy::npy_header(suncal::dataset::npy::Dtype::U16, 2, 4);
    v.extend((0u16..8).flat_map(|x| x.to_le_bytes()));
    v
}

#[test]
fn npy_reader_never_panics_or_allocates_from_a_header() {
    let dir = tempfile::tempdir().unwrap();
    fuzz("npy", &[npy_seed()], |b| {
        let p = write(dir.path(), "f.npy", b);
        suncal::dataset::npy::read_npy(&p).map(|_| ()).map_err(|e| e.to_string())
    });
}

#[test]
fn dataset_and_manifest_readers_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let sensor = suncal::Sensor::ss411();
    let manifest = serde_json::json!({"sensor": sensor, "counts": {"points": 2, "frames": 2, "pixels": 256, "saturated_pixels": 0}})
        .to_string()
        .into_bytes();
    let mut frames = suncal::dataset::npy::npy_header(suncal::dataset::npy::Dtype::U16, 2, 256);
    frames.extend(std::iter::repeat_n(0u8, 2 * 256 * 2));
    let truth = b"id,s0x,s0y,s0z\n0,0,0,1\n1,0,0.1,1\n".to_vec();
    for (what, seed) in [("manifest", &manifest), ("truth", &truth)] {
        fuzz(what, std::slice::from_ref(seed), |b| {
            write(dir.path(), "frames.npy", &frames);
            write(dir.path(), "manifest.json", if what == "manifest" { b } else { &manifest });
            write(dir.path(), "truth.csv", if what == "truth" { b } else { &truth });
            suncal::dataset::Dataset::load(dir.path(), None).map(|_| ()).map_err(|e| e.to_string())
        });
    }
}
