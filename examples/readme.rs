//! The README's library example, verbatim: it builds against raptr as any other crate would
//! (`tests/readme.rs` checks that the two stay the same). Not meant to run: it names files
//! that the README's reader has, not this repository.

fn main() -> Result<(), raptr::Error> {
    // README: begin
    use raptr::{Estimator, InferOptions};

    let estimator = Estimator::load("model.safetensors", "calib.json")?; // once
    let maps = raptr::input::read_npz("frames.npz", estimator.model().config())?;
    let outcomes = estimator.infer(&maps.hor, &maps.ver, &InferOptions::default())?; // many times
    match &outcomes[0] {
        Ok(poses) => {
            for pose in poses {
                println!(
                    "{:.2}: {} at {:?} m",
                    pose.score, pose.joints[0].name, pose.joints[0].world
                );
            }
        }
        Err(e) => println!("sample 0 failed ({:?}): {e}", e.kind), // the other samples are unaffected
    }
    // README: end
    Ok(())
}
