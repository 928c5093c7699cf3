//! The runtime's module layering: every `crate::` path in runtime/src names a module of the
//! same layer or a lower one, and no two modules name each other, directly or round a
//! circle.
//!
//! The layers, lowest first: `plumbing` (clock, pacing, pinning, transport), `accounting`
//! (what a run measured and its report), `qualification` (what the machine does to a
//! spinning thread), `loops` (the serve loops and what only they use), `cli` (the
//! command-line faces of the loops' configs). The `rally` launcher (src/bin) is above them
//! all and links the library from outside.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layers, lowest first.
const LAYERS: [&str; 5] = ["plumbing", "accounting", "qualification", "loops", "cli"];

fn rank(layer: &str) -> Option<usize> {
    LAYERS.iter().position(|l| *l == layer)
}

/// A module of the library: its layer and its name within the layer (`None` for the
/// layer's own mod.rs).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Module {
    layer: String,
    name: Option<String>,
}

impl std::fmt::Display for Module {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.name {
            Some(name) => write!(f, "{}::{name}", self.layer),
            None => write!(f, "{}", self.layer),
        }
    }
}

/// The text of `source` with `//` comments (and so doc comments) removed.
fn code_of(source: &str) -> String {
    source
        .lines()
        .map(|line| match line.find("//") {
            Some(at) => &line[..at],
            None => line,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The modules `source` names through `crate::` paths. A path that starts with a brace
/// (`crate::{a, b}`) is refused, so that every import names its module plainly.
fn imports_of(source: &str) -> Result<BTreeSet<Module>, String> {
    let code = code_of(source);
    let mut modules = BTreeSet::new();
    for (at, _) in code.match_indices("crate::") {
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue; // e.g. `rally_runtime::` is no `crate::`.
        }
        let rest = &code[at + "crate::".len()..];
        if rest.starts_with('{') {
            return Err(format!(
                "a grouped import `crate::{{..}}` at {:?}: name each module",
                &rest[..rest.len().min(40)]
            ));
        }
        let mut segments = rest.split("::").map(|s| {
            s.split(|c: char| !(c.is_alphanumeric() || c == '_'))
                .next()
                .unwrap_or("")
        });
        let layer = segments.next().unwrap_or_default().to_string();
        if rank(&layer).is_none() {
            continue; // An item of the crate root (a re-export).
        }
        let name = segments
            .next()
            .filter(|s| !s.is_empty() && s.chars().next().is_some_and(|c| c.is_lowercase()))
            .map(str::to_string);
        modules.insert(Module { layer, name });
    }
    Ok(modules)
}

/// The module a file under runtime/src is (`None` for lib.rs and the binaries).
fn module_of(relative: &Path) -> Option<Module> {
    let parts: Vec<String> = relative
        .iter()
        .map(|p| p.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    let layer = parts.first()?.clone();
    rank(&layer)?;
    let name = parts.get(1).filter(|n| *n != "mod").cloned();
    Some(Module { layer, name })
}

/// Every rule the imports break, one line each.
fn violations(imports: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<String> {
    let mut found = Vec::new();
    for (module, used) in imports {
        for target in used {
            let (from, to) = (rank(&module.layer), rank(&target.layer));
            if to > from {
                found.push(format!(
                    "{module} (layer {}) imports {target} from the higher layer {}",
                    module.layer, target.layer
                ));
            }
        }
    }
    // Circles between modules: a depth-first search over the module graph (a layer's
    // mod.rs, which only declares and re-exports its modules, is left out).
    let graph: BTreeMap<&Module, Vec<&Module>> = imports
        .iter()
        .filter(|(m, _)| m.name.is_some())
        .map(|(m, used)| {
            (
                m,
                used.iter()
                    .filter(|t| t.name.is_some() && *t != m)
                    .collect(),
            )
        })
        .collect();
    fn visit<'a>(
        node: &'a Module,
        graph: &BTreeMap<&'a Module, Vec<&'a Module>>,
        path: &mut Vec<&'a Module>,
        done: &mut BTreeSet<&'a Module>,
        found: &mut Vec<String>,
    ) {
        if let Some(start) = path.iter().position(|m| *m == node) {
            let circle: Vec<String> = path[start..]
                .iter()
                .chain(std::iter::once(&node))
                .map(|m| m.to_string())
                .collect();
            found.push(format!("a circle: {}", circle.join(" -> ")));
            return;
        }
        if !done.insert(node) {
            return;
        }
        path.push(node);
        for next in graph.get(node).into_iter().flatten() {
            visit(next, graph, path, done, found);
        }
        path.pop();
    }
    let mut done = BTreeSet::new();
    for node in graph.keys() {
        visit(node, &graph, &mut Vec::new(), &mut done, &mut found);
    }
    found
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn library_imports() -> BTreeMap<Module, BTreeSet<Module>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut imports = BTreeMap::new();
    for file in files {
        let relative = file.strip_prefix(&src).unwrap();
        let Some(module) = module_of(relative) else {
            continue;
        };
        let source = std::fs::read_to_string(&file).unwrap();
        let used = imports_of(&source).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        imports.insert(module, used);
    }
    imports
}

#[test]
fn no_module_imports_a_higher_layer_or_closes_a_circle() {
    let imports = library_imports();
    for layer in LAYERS {
        assert!(
            imports.keys().any(|m| m.layer == layer && m.name.is_some()),
            "no module found in the layer {layer}: the test reads runtime/src/{layer}/"
        );
    }
    let found = violations(&imports);
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn qualification_uses_plumbing_and_accounting_only() {
    for (module, used) in library_imports() {
        if module.layer == "qualification" {
            for target in used {
                assert!(
                    ["plumbing", "accounting", "qualification"].contains(&target.layer.as_str()),
                    "{module} imports {target}"
                );
            }
        }
    }
}

#[test]
fn the_rule_fails_on_an_upward_import_and_on_a_circle() {
    let module = |layer: &str, name: &str| Module {
        layer: layer.into(),
        name: Some(name.into()),
    };
    let parse = |source: &str| imports_of(source).unwrap();

    let mut imports = BTreeMap::new();
    imports.insert(
        module("accounting", "report"),
        parse("use crate::loops::sim_loop::Mode;\nuse crate::plumbing::clock;"),
    );
    let found = violations(&imports);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].contains("accounting::report (layer accounting) imports loops::sim_loop"));

    let mut imports = BTreeMap::new();
    imports.insert(
        module("qualification", "deadline_phase"),
        parse("use crate::qualification::stall_probe::Stall;"),
    );
    imports.insert(
        module("qualification", "stall_probe"),
        parse("fn f() { crate::qualification::deadline_phase::concentration(); }"),
    );
    let found = violations(&imports);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(
        found[0].starts_with("a circle: qualification::"),
        "{found:?}"
    );

    // Comments, other crates and the crate root's items are no imports; grouped ones are
    // refused.
    assert!(
        parse("// use crate::cli::x;\nuse rally_runtime::cli::y;\nuse crate::Thing;").is_empty()
    );
    assert!(imports_of("use crate::{loops::x, cli::y};").is_err());
}
