#![no_main]
//! Fuzz target `json_files`: see `tests/common/fuzz_targets.rs`.

#[path = "../../tests/common/fuzz_targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("json_files", data));
