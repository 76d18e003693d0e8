#![no_main]
//! Fuzz target `raptr_config`: see `tests/common/fuzz_targets.rs`.

#[path = "../../tests/common/fuzz_targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::run("raptr_config", data));
