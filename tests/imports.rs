//! No import circle anywhere in the workspace: within every folder of modules (the library,
//! the binary, the kernels, the C ABI and each of their module folders), the modules that
//! name one another (`crate::x`, `super::x`) form no cycle. Found by reading the sources.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every `.rs` file below `dir`.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(rust_files(&path));
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out
}

/// The names that follow `prefix` in `text` (comments left out), also inside a group:
/// `crate::{a, b::c}` names `a` and `b`.
fn named_after(text: &str, prefix: &str) -> BTreeSet<String> {
    let code: String = text
        .lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let ident = |s: &str| -> String {
        s.trim_start()
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect()
    };
    let mut names = BTreeSet::new();
    for (i, _) in code.match_indices(prefix) {
        let rest = &code[i + prefix.len()..];
        match rest.strip_prefix('{') {
            // A group's top-level items (nested groups stay with their item).
            Some(group) => {
                let mut depth = 0;
                let mut item = String::new();
                for c in group.chars() {
                    match c {
                        '{' => depth += 1,
                        '}' if depth == 0 => break,
                        '}' => depth -= 1,
                        ',' if depth == 0 => {
                            names.insert(ident(&item));
                            item.clear();
                            continue;
                        }
                        _ => {}
                    }
                    item.push(c);
                }
                names.insert(ident(&item));
            }
            None => {
                names.insert(ident(rest));
            }
        }
    }
    names.remove("");
    names
}

/// The module graph of the folder `dir` (whose modules are named `path_prefix` + name from
/// anywhere in the crate): each module (a file, or a subfolder with everything in it) and the
/// sibling modules it names.
fn graph(dir: &Path, path_prefix: &str) -> BTreeMap<String, BTreeSet<String>> {
    let mut files: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            files.entry(name).or_default().extend(rust_files(&path));
        } else if path.extension().is_some_and(|e| e == "rs")
            && !["mod", "lib", "main"].contains(&name.as_str())
        {
            files.entry(name).or_default().push(path);
        }
    }
    let names: BTreeSet<String> = files.keys().cloned().collect();
    files
        .iter()
        .map(|(module, paths)| {
            let mut uses = BTreeSet::new();
            for path in paths {
                let text = std::fs::read_to_string(path).unwrap();
                uses.extend(named_after(&text, path_prefix));
                if path.parent() == Some(dir) {
                    uses.extend(named_after(&text, "super::"));
                }
            }
            let siblings = uses
                .into_iter()
                .filter(|u| u != module && names.contains(u))
                .collect();
            (module.clone(), siblings)
        })
        .collect()
}

/// A cycle of `graph`, if it has one.
fn cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(start) = path.iter().position(|p| p == node) {
            return Some(path[start..].to_vec());
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_string());
        for next in graph.get(node).into_iter().flatten() {
            if let Some(c) = visit(next, graph, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(node.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|n| visit(n, graph, &mut Vec::new(), &mut done))
}

#[test]
fn no_module_folder_imports_in_a_circle() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let folders = [
        ("src", "crate::"),
        ("src/bin/raptr-infer", "crate::"),
        ("src/eval", "crate::eval::"),
        ("src/model", "crate::model::"),
        ("src/radar", "crate::radar::"),
        ("src/render", "crate::render::"),
        ("src/weights", "crate::weights::"),
        ("src/weights/onnx", "crate::weights::onnx::"),
        ("kernels/src", "crate::"),
        ("capi/src", "crate::"),
    ];
    for (folder, prefix) in folders {
        let mut g = graph(&root.join(folder), prefix);
        // The binary is its own crate: the library's folder does not hold it.
        g.remove("bin");
        assert!(
            g.len() > 1 || folder == "capi/src",
            "{folder}: no modules read"
        );
        if let Some(c) = cycle(&g) {
            panic!(
                "{folder}: the modules {} import one another in a circle",
                c.join(" -> ")
            );
        }
    }
}

/// The check finds a circle where there is one.
#[test]
fn a_circle_is_found() {
    let g: BTreeMap<String, BTreeSet<String>> = [
        ("a", vec!["b"]),
        ("b", vec!["c"]),
        ("c", vec!["a"]),
        ("d", vec![]),
    ]
    .into_iter()
    .map(|(k, v)| (k.into(), v.into_iter().map(String::from).collect()))
    .collect();
    assert_eq!(cycle(&g), Some(vec!["a".into(), "b".into(), "c".into()]));
    let text = "use crate::eval::metrics; // crate::ignored\nlet x = super::nn::Linear;\n\
                use crate::{dataset::Labels, report::{SampleEntry, Summary}};";
    assert_eq!(
        named_after(text, "crate::"),
        BTreeSet::from(["dataset".to_string(), "eval".into(), "report".into()])
    );
    assert_eq!(
        named_after(text, "super::"),
        BTreeSet::from(["nn".to_string()])
    );
}
