//! Replays every seed and crash file of every fuzz target on stable, without libFuzzer: the seeds
//! in `fuzz/corpus/<target>/`, what a run left in `fuzz/artifacts/<target>/`, and the regression
//! files kept in `crates/io/tests/corpus/<target>/`. A panic fails the test; each file must also
//! finish within 20 s.

use std::path::Path;
use std::time::{Duration, Instant};

#[test]
fn every_corpus_and_crash_file_replays_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut replayed = 0;
    for (name, run) in voxcast_fuzz::TARGETS {
        let dirs = [
            root.join("corpus").join(name),
            root.join("artifacts").join(name),
            root.join("../crates/io/tests/corpus").join(name),
        ];
        let mut count = 0;
        for dir in dirs.iter().filter(|d| d.is_dir()) {
            let mut files: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().map(|e| e.path()).collect();
            files.sort();
            for f in files.iter().filter(|f| f.is_file()) {
                let data = std::fs::read(f).unwrap();
                let t0 = Instant::now();
                run(&data);
                assert!(
                    t0.elapsed() < Duration::from_secs(20),
                    "{}: took {:?}",
                    f.display(),
                    t0.elapsed()
                );
                count += 1;
            }
        }
        assert!(count > 0, "target {name} has no corpus in fuzz/corpus/{name}");
        replayed += count;
    }
    eprintln!("replayed {replayed} files");
}
