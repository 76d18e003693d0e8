//! The front page's examples stay true: its Rust example is a doc test of the library
//! (`src/lib.rs`), and its C example is `examples/c/readme.c` word for word, which `.ci/run`
//! builds and runs.

use std::path::Path;

#[test]
fn the_readme_c_example_is_the_one_that_builds() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let block = readme
        .split("## C ABI")
        .nth(1)
        .and_then(|section| section.split("```c\n").nth(1))
        .and_then(|b| b.split("```").next())
        .expect("a C code block in the C ABI section");
    let example = std::fs::read_to_string(root.join("examples/c/readme.c")).unwrap();
    assert_eq!(block, example, "README.md and examples/c/readme.c differ");
}

#[test]
fn the_front_page_stays_a_front_page() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    assert!(
        readme.len() < 12 * 1024,
        "README.md is {} bytes",
        readme.len()
    );
    // Every page it links to exists.
    for link in readme.split("](").skip(1) {
        let target = link.split([')', '#']).next().unwrap();
        if !target.starts_with("http") {
            assert!(root.join(target).exists(), "README links to {target}");
        }
    }
}

/// README dated its figures by the round of work that produced them (by ordinal): the front
/// page and the guide state figures by date, commit, CPU and command.
#[test]
fn figures_are_dated_by_date_and_commit_not_by_rounds_of_work() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut pages = vec![root.join("README.md")];
    for entry in std::fs::read_dir(root.join("docs")).unwrap() {
        pages.push(entry.unwrap().path());
    }
    for page in pages {
        let text = std::fs::read_to_string(&page).unwrap().to_lowercase();
        // The word is assembled, so that this file does not carry it.
        let session = ["ses", "sion"].concat();
        for word in [session.as_str(), "round of work"] {
            assert!(
                !text.contains(word),
                "{} speaks of a {word}",
                page.display()
            );
        }
    }
}

/// The front page's C example compiles against the committed header (`.ci/run` also links it
/// against the library and runs it): `cc` checks it here, the compiler every build of raptr
/// needs for its C dependencies.
#[test]
fn the_readme_c_example_compiles_against_the_header() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new("cc")
        .args([
            "-std=c11",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-fsyntax-only",
            "-Iinclude",
        ])
        .arg("examples/c/readme.c")
        .current_dir(root)
        .output()
        .expect("cc runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
