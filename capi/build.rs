//! The shared library's SONAME, and `raptr.pc` (pkg-config) beside the built libraries.

use std::path::PathBuf;

fn main() {
    let major = env!("CARGO_PKG_VERSION_MAJOR");
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libraptr.so.{major}");
    }
    // OUT_DIR is target/<profile>/build/<crate>-<hash>/out: the libraries are three levels up.
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let Some(lib_dir) = out.ancestors().nth(3) else {
        return;
    };
    let include = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../include");
    let include = include.canonicalize().unwrap_or(include);
    let pc = format!(
        "prefix={}\nincludedir={}\n\nName: raptr\nDescription: {}\nVersion: {}\n\
         Libs: -L${{prefix}} -lraptr\nLibs.private: -lpthread -ldl -lm\nCflags: -I${{includedir}}\n",
        lib_dir.display(),
        include.display(),
        env!("CARGO_PKG_DESCRIPTION"),
        env!("CARGO_PKG_VERSION"),
    );
    // A failure to write it only loses the .pc file, never the build.
    let _ = std::fs::write(lib_dir.join("raptr.pc"), pc);
    println!("cargo:rerun-if-changed=build.rs");
}
