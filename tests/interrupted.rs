//! After a signal's clean-up (`io::temps::remove_all`) nothing is made again: an atomic file
//! meant for a dataset directory that the clean-up removed must not recreate that directory.
//! One test in its own binary, because the clean-up closes the whole process to new temporaries.

use suncal::io::{temps, AtomicFile};

#[test]
fn after_the_clean_up_no_output_makes_its_folders_again() {
    let t = tempfile::tempdir().unwrap();
    // A render's dataset directory, begun and tracked, with a frame file in it.
    let set = t.path().join(".set.tmp-1");
    temps::create_tracked(&set, || std::fs::create_dir(&set)).unwrap();
    std::fs::write(set.join("frames.npy"), b"frames").unwrap();
    // The signal's clean-up.
    assert_eq!(temps::remove_all(), 1);
    assert!(!set.exists());
    // The main thread, not yet stopped by the exit, goes on to write truth.csv into the set.
    let truth = set.join("truth.csv");
    let err = AtomicFile::create(truth.to_str().unwrap()).err().expect("refused once interrupted");
    assert!(err.to_string().contains("being interrupted"), "{err}");
    assert!(!set.exists(), "the removed dataset directory was made again");
    assert_eq!(std::fs::read_dir(t.path()).unwrap().count(), 0);
}
