//! What the embedding examples share: their inputs from the command line, or the bundled ones.

use std::path::PathBuf;

/// `[WEIGHTS CALIB INPUT]` from the command line; without arguments the bundled demo model
/// (random weights: the poses mean nothing), the bundled calibration and the bundled MMVR
/// sample. `example` names the program in the usage message.
pub fn inputs(example: &str) -> anyhow::Result<(PathBuf, PathBuf, PathBuf)> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    match args.as_slice() {
        [w, c, i] => Ok((w.clone(), c.clone(), i.clone())),
        [] => Ok((
            root.join("weights/bundled/model.safetensors"),
            root.join("weights/fixtures/calib.json"),
            root.join("weights/bundled/sample-mmvr-00383.npz"),
        )),
        _ => anyhow::bail!("usage: {example} [WEIGHTS CALIB INPUT]"),
    }
}
