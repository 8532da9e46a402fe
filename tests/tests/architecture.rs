//! docs/ARCHITECTURE.md is a true map of the code: its `deps` block lists the
//! dependencies between workspace crates exactly as `cargo metadata` reports
//! them, every workspace crate has its section, and every crate directory,
//! module and file the page names exists.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde_json::Value;
use system_tests::{cargo_as_from_a_shell, workspace_root};

fn page() -> String {
    std::fs::read_to_string(workspace_root().join("docs/ARCHITECTURE.md"))
        .expect("docs/ARCHITECTURE.md")
}

/// Workspace crate -> (its directory, the workspace crates it depends on, normal and build).
fn metadata() -> BTreeMap<String, (PathBuf, BTreeSet<String>)> {
    let out = cargo_as_from_a_shell()
        .args(["metadata", "--format-version", "1", "--no-deps", "--locked"])
        .output()
        .expect("cargo metadata");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata JSON");
    let packages = m["packages"].as_array().expect("packages");
    let names: BTreeSet<String> = packages
        .iter()
        .filter_map(|p| p["name"].as_str().map(str::to_string))
        .collect();
    packages
        .iter()
        .map(|p| {
            let name = p["name"].as_str().unwrap_or_default().to_string();
            let dir = Path::new(p["manifest_path"].as_str().unwrap_or_default())
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_default();
            let deps = p["dependencies"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|d| d["kind"].is_null() || d["kind"] == "build")
                .filter_map(|d| d["name"].as_str())
                .filter(|d| names.contains(*d))
                .map(str::to_string)
                .collect();
            (name, (dir, deps))
        })
        .collect()
}

/// The page's ```deps block: `crate -> a, b` or `crate -> (none)`.
fn listed_arrows(page: &str) -> BTreeMap<String, BTreeSet<String>> {
    let block = page
        .split("```deps\n")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("docs/ARCHITECTURE.md has no ```deps block");
    let mut arrows = BTreeMap::new();
    for line in block.lines().filter(|l| !l.trim().is_empty()) {
        let (from, to) = line
            .split_once(" -> ")
            .unwrap_or_else(|| panic!("not `crate -> deps`: {line:?}"));
        let deps = if to.trim() == "(none)" {
            BTreeSet::new()
        } else {
            to.split(',').map(|d| d.trim().to_string()).collect()
        };
        assert!(
            arrows.insert(from.trim().to_string(), deps).is_none(),
            "{from} is listed twice"
        );
    }
    arrows
}

#[test]
fn the_dependency_arrows_are_what_cargo_reports() {
    let actual: BTreeMap<String, BTreeSet<String>> = metadata()
        .into_iter()
        .map(|(name, (_, deps))| (name, deps))
        .collect();
    let listed = listed_arrows(&page());
    let mut wrong = Vec::new();
    for (name, deps) in &actual {
        match listed.get(name) {
            None => wrong.push(format!("{name} is not listed (cargo: {deps:?})")),
            Some(l) if l != deps => wrong.push(format!("{name}: page {l:?}, cargo {deps:?}")),
            Some(_) => {}
        }
    }
    for name in listed.keys().filter(|n| !actual.contains_key(*n)) {
        wrong.push(format!("{name} is listed but is not a workspace crate"));
    }
    assert!(
        wrong.is_empty(),
        "docs/ARCHITECTURE.md's deps block:\n{}",
        wrong.join("\n")
    );
}

/// The code map's sections: "### `DIR` (package)" or "### `DIR`" (package = dir name).
fn sections(page: &str) -> Vec<(String, Option<String>, String)> {
    let code_map = page
        .split("\n## Code map\n")
        .nth(1)
        .and_then(|rest| rest.split("\n## ").next())
        .expect("docs/ARCHITECTURE.md has no ## Code map");
    code_map
        .split("\n### ")
        .skip(1)
        .map(|sec| {
            let (head, body) = sec.split_once('\n').unwrap_or((sec, ""));
            let dir = head.split('`').nth(1).unwrap_or_default();
            let package = head
                .split_once('(')
                .and_then(|(_, p)| p.split_once(')'))
                .map(|(p, _)| p.to_string());
            (
                dir.trim_end_matches('/').to_string(),
                package,
                body.to_string(),
            )
        })
        .collect()
}

#[test]
fn every_crate_has_a_section_and_every_section_a_crate() {
    let crates = metadata();
    let root = workspace_root();
    let secs = sections(&page());
    let mut wrong = Vec::new();
    for (dir, package, _) in &secs {
        let path = root.join(dir);
        let package = package
            .clone()
            .unwrap_or_else(|| dir.rsplit('/').next().unwrap_or_default().to_string());
        match crates.get(&package) {
            None => wrong.push(format!("section `{dir}` ({package}): no such crate")),
            Some((actual, _)) if *actual != path => wrong.push(format!(
                "section `{dir}` ({package}): the crate is at {}",
                actual.display()
            )),
            Some(_) => {}
        }
    }
    for (name, (dir, _)) in &crates {
        let rel = dir.strip_prefix(&root).unwrap_or(dir).display().to_string();
        if !secs.iter().any(|(d, _, _)| *d == rel) {
            wrong.push(format!(
                "crate {name} ({rel}) has no section in the code map"
            ));
        }
    }
    assert!(
        wrong.is_empty(),
        "docs/ARCHITECTURE.md:\n{}",
        wrong.join("\n")
    );
}

/// Where a name the page gives in a crate's section may live.
fn candidates(root: &Path, dir: &str, name: &str) -> Vec<PathBuf> {
    let krate = root.join(dir);
    let mut c = vec![krate.join(name), krate.join("src").join(name)];
    if !name.contains('.') {
        let stem = name.trim_end_matches('/');
        c.push(krate.join("src").join(format!("{stem}.rs")));
        c.push(krate.join("src").join(stem).join("mod.rs"));
    }
    c
}

/// Backticked names in `text` that are files (a file extension of ours; not
/// URLs, absolute paths or patterns).
fn file_names(text: &str) -> Vec<String> {
    const EXT: [&str; 8] = [
        ".rs", ".md", ".toml", ".sh", ".py", ".png", ".json", ".service",
    ];
    text.split('`')
        .skip(1)
        .step_by(2)
        .filter(|t| !t.starts_with('/') && !t.contains(' ') && !t.contains('*'))
        .filter(|t| EXT.iter().any(|e| t.ends_with(e)))
        .map(str::to_string)
        .collect()
}

/// Files the product writes (named on the page as outputs), not files of the tree.
const OUTPUTS: [&str; 3] = ["summary.json", "campaign.json", "campaign.csv"];

/// Every file of the tree, as a path from the workspace root ('/'-separated).
fn tree_files(root: &Path) -> Vec<String> {
    let mut files = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let path = entry.path();
            let name = entry.file_name();
            if name == "target" || name.to_string_lossy().starts_with('.') {
                continue;
            }
            if path.is_dir() {
                stack.push(path);
            } else if let Ok(rel) = path.strip_prefix(root) {
                files.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
    }
    files
}

#[test]
fn every_module_and_file_the_page_names_exists() {
    let root = workspace_root();
    let page = page();
    let files = tree_files(&root);
    let mut missing = Vec::new();
    for (dir, _, body) in sections(&page) {
        // A bullet that starts with a backticked name is a module of the crate.
        for line in body.lines() {
            let Some(rest) = line.trim_start().strip_prefix("- `") else {
                continue;
            };
            let Some((name, _)) = rest.split_once('`') else {
                continue;
            };
            if !candidates(&root, &dir, name).iter().any(|p| p.exists()) {
                missing.push(format!("module `{name}` of `{dir}`"));
            }
        }
    }
    // A file name: a file of the tree whose path is or ends with it.
    for name in file_names(&page) {
        let found = files
            .iter()
            .any(|f| *f == name || f.ends_with(&format!("/{name}")));
        if !found && !OUTPUTS.contains(&name.as_str()) {
            missing.push(format!("file `{name}`"));
        }
    }
    missing.sort();
    missing.dedup();
    assert!(
        missing.is_empty(),
        "docs/ARCHITECTURE.md names what the tree does not have:\n{}",
        missing.join("\n")
    );
}

/// The top-level modules of a crate's `src/` (files and directories, not the root).
fn top_modules(src: &Path) -> BTreeSet<String> {
    std::fs::read_dir(src)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let stem = name.strip_suffix(".rs").unwrap_or(&name).to_string();
            (stem != "lib" && stem != "main" && (e.path().is_dir() || name.ends_with(".rs")))
                .then_some(stem)
        })
        .collect()
}

/// The top-level modules `text` names through `crate::` paths (`crate::a::b`,
/// `crate::{a, b::c}`), of the ones in `modules`.
fn crate_refs(text: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let ident = |s: &str| -> String {
        s.trim_start()
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect()
    };
    let mut refs = BTreeSet::new();
    for part in text.split("crate::").skip(1) {
        if let Some(group) = part.strip_prefix('{') {
            let group = group.split('}').next().unwrap_or_default();
            // Top-level names of the group: the first identifier of each item.
            let mut depth = 0;
            let mut item = String::new();
            for c in group.chars().chain(std::iter::once(',')) {
                match c {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        refs.insert(ident(&item));
                        item.clear();
                        continue;
                    }
                    _ => {}
                }
                if depth == 0 {
                    item.push(c);
                }
            }
        } else {
            refs.insert(ident(part));
        }
    }
    refs.retain(|r| modules.contains(r));
    refs
}

/// Module -> the other top-level modules its production code (before `#[cfg(test)]`,
/// comments left out) refers to.
fn module_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let modules = top_modules(src);
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let path = entry.path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = path.strip_prefix(src).unwrap_or(&path);
            let first = rel
                .components()
                .next()
                .map(|c| c.as_os_str().to_string_lossy().to_string())
                .unwrap_or_default();
            let top = first.strip_suffix(".rs").unwrap_or(&first).to_string();
            if !modules.contains(&top) {
                continue;
            }
            let mut text = std::fs::read_to_string(&path).unwrap_or_default();
            if path.parent() == Some(src) {
                // In a top-level module, `super::` is the crate root.
                text = text.replace("super::", "crate::");
            }
            // Production code: before the tests, without comments (doc links name
            // modules without importing them).
            let production: String = text
                .split("#[cfg(test)]")
                .next()
                .unwrap_or_default()
                .lines()
                .filter(|l| !l.trim_start().starts_with("//"))
                .collect::<Vec<_>>()
                .join("\n");
            let refs = crate_refs(&production, &modules);
            graph
                .entry(top.clone())
                .or_default()
                .extend(refs.into_iter().filter(|r| *r != top));
        }
    }
    graph
}

/// The circles of `graph`: its strongly connected components of more than one module.
fn circles(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<BTreeSet<String>> {
    let reach = |from: &String| -> BTreeSet<String> {
        let mut seen = BTreeSet::new();
        let mut todo = vec![from.clone()];
        while let Some(m) = todo.pop() {
            for n in graph.get(&m).into_iter().flatten() {
                if seen.insert(n.clone()) {
                    todo.push(n.clone());
                }
            }
        }
        seen
    };
    let reached: BTreeMap<&String, BTreeSet<String>> =
        graph.keys().map(|m| (m, reach(m))).collect();
    let mut found: Vec<BTreeSet<String>> = Vec::new();
    for (m, r) in &reached {
        let circle: BTreeSet<String> = r
            .iter()
            .filter(|n| reached.get(n).is_some_and(|back| back.contains(*m)))
            .cloned()
            .chain(std::iter::once((*m).clone()))
            .collect();
        if circle.len() > 1 && !found.contains(&circle) {
            found.push(circle);
        }
    }
    found
}

#[test]
fn no_crate_has_an_import_circle_between_its_modules() {
    let root = workspace_root();
    let mut found = Vec::new();
    for (name, (dir, _)) in metadata() {
        let src = dir.join("src");
        if !src.is_dir() {
            continue;
        }
        let graph = module_graph(&src);
        for circle in circles(&graph) {
            let arrows: Vec<String> = circle
                .iter()
                .map(|m| {
                    let to: Vec<&String> =
                        graph[m].iter().filter(|n| circle.contains(*n)).collect();
                    format!("{m} -> {to:?}")
                })
                .collect();
            found.push(format!(
                "{name} ({}): {}",
                dir.strip_prefix(&root).unwrap_or(&dir).display(),
                arrows.join("; ")
            ));
        }
    }
    assert!(
        found.is_empty(),
        "import circles between modules (each module's `crate::` paths):\n{}",
        found.join("\n")
    );
}

#[test]
fn the_circle_finder_finds_a_circle() {
    let modules: BTreeSet<String> = ["a", "b", "c", "d"].map(String::from).into();
    let mut graph = BTreeMap::new();
    graph.insert(
        "a".to_string(),
        crate_refs("use crate::{b::X, d};\nfn f() { crate::c::g() }", &modules),
    );
    graph.insert(
        "b".to_string(),
        crate_refs("use crate::c::{self, Y};", &modules),
    );
    graph.insert("c".to_string(), crate_refs("use crate::a;", &modules));
    graph.insert("d".to_string(), crate_refs("use crate::zz::Q;", &modules));
    assert_eq!(graph["a"], ["b", "c", "d"].map(String::from).into());
    assert_eq!(
        circles(&graph),
        vec![["a", "b", "c"].map(String::from).into()]
    );
}
