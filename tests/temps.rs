//! A signal's clean-up of the run's temporaries (`io::temps::remove_all`) against threads that
//! go on writing: in its own test binary, since the clean-up closes the process' list for good.

use std::time::{Duration, Instant};
use suncal::io::temps;

#[test]
fn clean_up_removes_a_directory_written_into_and_refuses_new_temporaries() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join(".set.tmp-1");
    temps::create_tracked(&dir, || std::fs::create_dir(&dir)).unwrap();
    // A writer that goes on creating and renaming files inside the directory, as a run's
    // other threads do until the process exits.
    let writer = {
        let dir = dir.clone();
        std::thread::spawn(move || {
            let (t0, mut made) = (Instant::now(), 0);
            while t0.elapsed() < Duration::from_millis(300) {
                let a = dir.join(format!(".part{made}.tmp"));
                if std::fs::write(&a, b"rows").is_ok() && std::fs::rename(&a, dir.join(format!("part{made}"))).is_ok() {
                    made += 1;
                }
            }
            made
        })
    };
    std::thread::sleep(Duration::from_millis(20));
    let removed = temps::remove_all();
    let made = writer.join().unwrap();
    assert!(made > 0, "the writer made no file before the clean-up");
    assert_eq!(removed, 1, "the tracked directory is removed");
    assert!(!dir.exists(), "the directory survived its writer");
    // The list is closed: what a thread would make now is refused, not left behind.
    let late = t.path().join(".late.tmp-1");
    let err = temps::create_tracked(&late, || std::fs::write(&late, b"x")).unwrap_err();
    assert_eq!(err.kind(), std::io::ErrorKind::Interrupted);
    assert!(!late.exists());
    // Nor does a file meant for the removed directory (a render's main thread writing truth.csv)
    // make that directory again on its way.
    let truth = dir.join("truth.csv");
    let err = suncal::io::AtomicFile::create(truth.to_str().unwrap()).err().expect("refused once interrupted");
    assert!(err.to_string().contains("being interrupted"), "{err}");
    assert!(!dir.exists(), "the removed directory was made again");
}
