//! Replays every input the fuzzers found crashing (committed in `tests/fuzz_regressions/
//! <target>/` after the fix), plus the seeds there, through the same code as the fuzz targets.

#[path = "common/fuzz_targets.rs"]
mod fuzz_targets;

use std::path::Path;

#[test]
fn every_committed_fuzz_input_is_an_error_not_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions");
    let mut replayed = 0;
    for target in fuzz_targets::TARGETS {
        let Ok(entries) = std::fs::read_dir(root.join(target)) else {
            continue;
        };
        for entry in entries {
            let path = entry.unwrap().path();
            let data = std::fs::read(&path).unwrap();
            let outcome = std::panic::catch_unwind(|| fuzz_targets::run(target, &data));
            assert!(outcome.is_ok(), "{target}: {} panics", path.display());
            replayed += 1;
        }
    }
    assert!(replayed > 0, "no fuzz input under {}", root.display());
}
