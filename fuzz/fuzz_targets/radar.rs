#![no_main]
//! Fuzz target `radar`: see `tests/common/fuzz_targets.rs`.

#[path = "../../tests/common/fuzz_targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("radar", data));
