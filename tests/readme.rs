//! The README's library example is `examples/readme.rs` (which `cargo test` builds), word for
//! word.

use std::path::Path;

#[test]
fn the_readme_library_example_is_the_one_that_builds() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let section = readme
        .split("## Library")
        .nth(1)
        .expect("a Library section");
    let block = section
        .split("```rust\n")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .expect("a rust code block");
    let example = std::fs::read_to_string(root.join("examples/readme.rs")).unwrap();
    let body = example
        .split("// README: begin\n")
        .nth(1)
        .and_then(|b| b.split("    // README: end").next())
        .expect("the markers");
    let unindented: String = body
        .lines()
        .map(|l| format!("{}\n", l.strip_prefix("    ").unwrap_or(l)))
        .collect();
    assert_eq!(unindented, block, "README.md and examples/readme.rs differ");
}
