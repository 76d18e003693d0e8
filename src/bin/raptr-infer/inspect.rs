//! `raptr-infer inspect WEIGHTS`: what a weight file holds and how raptr reads it.

use std::fmt::Write as _;
use std::path::Path;

use raptr::Model;

use crate::args::InspectArgs;
use crate::failure::Failure;
use crate::load::load_weights;
use crate::output::write_atomic;

/// Prints the config, every tensor (shape; for ONNX, the initializer and transform it came
/// from), the initializers that map to nothing, and whether the model loads (exit 2 if not,
/// with every problem).
pub fn inspect(args: InspectArgs) -> Result<(), Failure> {
    let (weights, info) = load_weights(Some(&args.weights), args.onnx_config.as_deref())?;
    let mut out = String::new();
    let w = &mut out;
    let _ = writeln!(w, "file: {}\nsha256: {}", info.path, info.sha256);
    let _ = writeln!(w, "stored dtypes: {}", info.dtypes.join(", "));
    if let Some(exporter) = &weights.exporter {
        let _ = writeln!(w, "exported by: {exporter}");
    }
    let config = serde_json::to_string_pretty(&weights.config).expect("a config serialises");
    let _ = writeln!(w, "config: {config}");
    let mut names: Vec<&String> = weights.tensors.keys().collect();
    names.sort();
    let _ = writeln!(w, "tensors ({}):", names.len());
    for name in names {
        let dims = weights.tensors[name].dims().to_vec();
        match weights.sources.get(name) {
            Some(source) => {
                let _ = writeln!(w, "  {name} {dims:?} <- {source}");
            }
            None => {
                let _ = writeln!(w, "  {name} {dims:?}");
            }
        }
    }
    if !weights.unmapped_initializers.is_empty() {
        let _ = writeln!(
            w,
            "initializers that map to no tensor (folded constants, normalisation constants): {}",
            weights.unmapped_initializers.join(", ")
        );
    }
    let print = |text: &str| {
        write_atomic(Path::new("-"), |w| Ok(w.write_all(text.as_bytes())?))
            .map_err(Failure::bad_input)
    };
    print(&out)?;
    Model::from_weights(weights)?;
    print("loads: yes\n")
}
