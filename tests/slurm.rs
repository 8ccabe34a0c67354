//! The shipped Slurm scripts on a real scheduler: a single-node Slurm on localhost
//! (`examples/slurm/local-cluster.sh`: munged, slurmctld, slurmd, no accounting), a 4-task
//! sweep array plus the merge job submitted by `examples/slurm/submit.sh`, and the merged
//! result compared with an unsharded run. Without Slurm installed the test skips with a printed
//! reason, except where `SUNCAL_REQUIRE_SLURM` is set (CI), where it fails.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Stops the daemons the test started, whatever happens.
struct Cluster(PathBuf);

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(repo().join("examples/slurm/local-cluster.sh")).arg("stop").arg(&self.0).status();
    }
}

fn sh(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn missing() -> Option<String> {
    for b in ["slurmctld", "slurmd", "sbatch", "squeue", "munged"] {
        let found = std::env::var_os("PATH")
            .map(|p| std::env::split_paths(&p).chain([PathBuf::from("/usr/sbin")]).any(|d| d.join(b).is_file()))
            .unwrap_or(false);
        if !found {
            return Some(format!("`{b}` is not installed (apt-get install slurmctld slurmd slurm-client munge)"));
        }
    }
    // slurmd must run jobs as their user.
    let uid = sh(Command::new("id").arg("-u"));
    if uid.trim() != "0" {
        return Some("the single-node Slurm needs root".into());
    }
    None
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool, log: &Path) {
    let t0 = Instant::now();
    while !done() {
        if t0.elapsed() > limit {
            let logs = ["slurmctld.log", "slurmd.log"]
                .map(|f| std::fs::read_to_string(log.join(f)).unwrap_or_default())
                .join("\n");
            panic!("{what}: not done after {limit:?}; Slurm logs:\n{}", &logs[logs.len().saturating_sub(4000)..]);
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

#[test]
fn a_sweep_runs_as_a_slurm_job_array_and_merges_to_the_unsharded_result() {
    if let Some(why) = missing() {
        assert!(std::env::var_os("SUNCAL_REQUIRE_SLURM").is_none(), "SUNCAL_REQUIRE_SLURM is set but {why}");
        eprintln!("skipping the Slurm test: {why}");
        return;
    }
    let t = tempfile::tempdir().unwrap();
    let conf = t.path().join("cluster");
    let cluster = Cluster(conf.clone());
    sh(Command::new(repo().join("examples/slurm/local-cluster.sh")).arg("start").arg(&conf));
    let slurm_conf = conf.join("slurm.conf");
    let spec = t.path().join("spec.toml");
    std::fs::write(
        &spec,
        "seed = 11\ndesign = \"random\"\ndraws = 8\n[points]\ncount = 30\nannuli = 2\nfov_deg = 50\n\
         [run]\nalgorithms = [\"centroid\", \"nlsq\"]\n\
         [[vary]]\nkey = \"n_glass\"\ndist = \"uniform\"\nlow = 1.45\nhigh = 1.55\n",
    )
    .unwrap();
    let out = t.path().join("runs");
    let bin = env!("CARGO_BIN_EXE_suncal");
    let ids = sh(Command::new(repo().join("examples/slurm/submit.sh"))
        .arg(&spec)
        .arg(&out)
        .arg("4")
        .arg("--cpus-per-task=1")
        .env("SLURM_CONF", &slurm_conf)
        .env("SUNCAL", bin)
        .env("BACKEND", "cpu"));
    let ids: Vec<&str> = ids.split_whitespace().collect();
    assert_eq!(ids.len(), 2, "submit.sh printed {ids:?}");
    let log = conf.join("log");
    wait_for(
        "the array and the merge job",
        Duration::from_secs(600),
        || sh(Command::new("squeue").args(["-h", "-o", "%i"]).env("SLURM_CONF", &slurm_conf)).trim().is_empty(),
        &log,
    );
    let merged = out.join("merged");
    let logs: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".log"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap_or_default())
        .collect();
    assert!(merged.join("results.csv").is_file(), "no merged result; job logs:\n{}", logs.join("\n---\n"));
    for k in 1..=4 {
        assert!(out.join(format!("shard-{k}/results.csv")).is_file(), "shard {k} missing");
    }
    let whole = t.path().join("whole");
    sh(Command::new(bin).args(["sweep", "--backend", "cpu", "--spec"]).arg(&spec).arg("--out").arg(&whole));
    for f in ["results.csv", "sensitivity.csv"] {
        assert!(
            std::fs::read(merged.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "{f}: Slurm merge differs from the unsharded run"
        );
    }
    let pids: Vec<String> = ["slurmctld.pid", "slurmd.pid"]
        .iter()
        .map(|f| std::fs::read_to_string(conf.join(f)).unwrap().trim().to_string())
        .collect();
    drop(cluster);
    wait_for(
        "stopping the daemons",
        Duration::from_secs(30),
        // Gone, or a zombie waiting for a container's init to reap it.
        || {
            pids.iter()
                .all(|p| std::fs::read_to_string(format!("/proc/{p}/stat")).map_or(true, |st| st.contains(") Z ")))
        },
        &log,
    );
}
