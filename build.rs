//! Build script: makes cargo fetch protoc-bin-vendored before anything compiles, so that
//! `tools/protoc` (candle-onnx's PROTOC, see .cargo/config.toml) finds its binary.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if let Err(e) = protoc_bin_vendored::protoc_bin_path() {
        println!("cargo:warning=protoc-bin-vendored has no protoc for this platform ({e}); ONNX import needs a protoc on PATH");
    }
}
