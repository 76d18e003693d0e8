#![no_main]
//! Fuzz target `datasets`: see `tests/common/fuzz_targets.rs`.

#[path = "../../tests/common/fuzz_targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("datasets", data));
