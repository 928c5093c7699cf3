//! The runtime's module layering: every `crate::` path in runtime/src names a module of the
//! same layer or a lower one, and no two modules name each other, directly or round a
//! circle.
//!
//! The layers, lowest first: `plumbing` (clock, pacing, pinning, transport), `accounting`
//! (what a run measured and its report), `qualification` (what the machine does to a
//! spinning thread), `record` (recordings: the recorder's queue and thread, the MCAP
//! writer and reader), `loops` (the serve loops and what only they use), `cli` (the
//! command-line faces of the loops' configs). The `rally` launcher (src/bin) is above them
//! all and links the library from outside.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layers, lowest first.
const LAYERS: [&str; 6] = [
    "plumbing",
    "accounting",
    "qualification",
    "record",
    "loops",
    "cli",
];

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

/// The crate root's re-exports (`pub use loops::params;` in lib.rs): a `crate::params::..`
/// path is the module it re-exports, so that no import goes round the layers through the
/// root.
fn root_aliases(lib_source: &str) -> BTreeMap<String, Module> {
    let mut aliases = BTreeMap::new();
    for line in code_of(lib_source).lines() {
        let Some(path) = line
            .trim()
            .strip_prefix("pub use ")
            .and_then(|rest| rest.strip_suffix(';'))
        else {
            continue;
        };
        let (path, alias) = match path.split_once(" as ") {
            Some((path, alias)) => (path.trim(), alias.trim()),
            None => (path, path.rsplit("::").next().unwrap_or(path)),
        };
        let mut segments = path.trim_start_matches("crate::").split("::");
        let (Some(layer), Some(name)) = (segments.next(), segments.next()) else {
            continue;
        };
        if rank(layer).is_some() && name.chars().next().is_some_and(|c| c.is_lowercase()) {
            aliases.insert(
                alias.to_string(),
                Module {
                    layer: layer.to_string(),
                    name: Some(name.to_string()),
                },
            );
        }
    }
    aliases
}

/// The modules `source` names through `crate::` paths, with `aliases` the crate root's
/// re-exports. Grouped paths (`crate::{a, b}`, `crate::loops::{x, y}`), a bare layer
/// (`use crate::loops;`) and `super::module::` paths are refused, so that every import
/// names its module plainly and none escapes the rule.
fn imports_of(
    source: &str,
    aliases: &BTreeMap<String, Module>,
) -> Result<BTreeSet<Module>, String> {
    let code = code_of(source);
    let is_ident = |c: char| c.is_alphanumeric() || c == '_';
    let ident = |s: &str| -> String { s.chars().take_while(|c| is_ident(*c)).collect() };
    let excerpt = |rest: &str| rest[..rest.len().min(40)].to_string();
    for (at, _) in code.match_indices("super::") {
        if code[..at].chars().next_back().is_some_and(is_ident) {
            continue;
        }
        let rest = &code[at + "super::".len()..];
        let name = ident(rest);
        if name.chars().next().is_some_and(|c| c.is_lowercase())
            && rest[name.len()..].starts_with("::")
        {
            return Err(format!(
                "a `super::` path at {:?}: name the module through `crate::`",
                excerpt(rest)
            ));
        }
    }
    let mut modules = BTreeSet::new();
    for (at, _) in code.match_indices("crate::") {
        if code[..at].chars().next_back().is_some_and(is_ident) {
            continue; // e.g. `rally_runtime::` is no `crate::`.
        }
        let rest = &code[at + "crate::".len()..];
        if rest.starts_with('{') {
            return Err(format!(
                "a grouped import `crate::{{..}}` at {:?}: name each module",
                excerpt(rest)
            ));
        }
        let first = ident(rest);
        if let Some(module) = aliases.get(&first) {
            modules.insert(module.clone());
            continue;
        }
        if rank(&first).is_none() {
            continue; // An item of the crate root.
        }
        let after_layer = &rest[first.len()..];
        let Some(inner) = after_layer.strip_prefix("::") else {
            return Err(format!(
                "a bare layer `crate::{first}` at {:?}: name the module",
                excerpt(rest)
            ));
        };
        if inner.starts_with('{') {
            return Err(format!(
                "a grouped import `crate::{first}::{{..}}` at {:?}: name each module",
                excerpt(rest)
            ));
        }
        let second = ident(inner);
        // A lower-case segment is a module of the layer; an upper-case one, or a function
        // or macro called there, is an item of the layer's own mod.rs.
        let called = inner[second.len()..].starts_with(['(', '!']);
        let name =
            (second.chars().next().is_some_and(|c| c.is_lowercase()) && !called).then_some(second);
        modules.insert(Module { layer: first, name });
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

/// The circles of a directed graph, each as the path that closes it (a depth-first search).
fn circles<N: Ord + Clone + std::fmt::Display>(graph: &BTreeMap<N, BTreeSet<N>>) -> Vec<String> {
    fn visit<N: Ord + Clone + std::fmt::Display>(
        node: &N,
        graph: &BTreeMap<N, BTreeSet<N>>,
        path: &mut Vec<N>,
        done: &mut BTreeSet<N>,
        found: &mut Vec<String>,
    ) {
        if let Some(start) = path.iter().position(|m| m == node) {
            let circle: Vec<String> = path[start..]
                .iter()
                .chain(std::iter::once(node))
                .map(|m| m.to_string())
                .collect();
            found.push(format!("a circle: {}", circle.join(" -> ")));
            return;
        }
        if !done.insert(node.clone()) {
            return;
        }
        path.push(node.clone());
        for next in graph.get(node).into_iter().flatten() {
            visit(next, graph, path, done, found);
        }
        path.pop();
    }
    let mut found = Vec::new();
    let mut done = BTreeSet::new();
    for node in graph.keys() {
        visit(node, graph, &mut Vec::new(), &mut done, &mut found);
    }
    found
}

/// Every rule the imports break, one line each: an import from a higher layer, a circle
/// between layers (folders), a circle between modules (files).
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
    // Between folders: a layer uses another if any of its files does.
    let mut layers: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (module, used) in imports {
        let entry = layers.entry(module.layer.clone()).or_default();
        entry.extend(
            used.iter()
                .map(|t| t.layer.clone())
                .filter(|l| *l != module.layer),
        );
    }
    found.extend(
        circles(&layers)
            .into_iter()
            .map(|c| format!("between layers, {c}")),
    );
    // Between files: a module's own name is no edge.
    let files: BTreeMap<Module, BTreeSet<Module>> = imports
        .iter()
        .map(|(m, used)| {
            (
                m.clone(),
                used.iter().filter(|t| *t != m).cloned().collect(),
            )
        })
        .collect();
    found.extend(circles(&files));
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
    let aliases = root_aliases(&std::fs::read_to_string(src.join("lib.rs")).unwrap());
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut imports = BTreeMap::new();
    for file in files {
        let relative = file.strip_prefix(&src).unwrap();
        let Some(module) = module_of(relative) else {
            continue;
        };
        let source = std::fs::read_to_string(&file).unwrap();
        let used =
            imports_of(&source, &aliases).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        imports.insert(module, used);
    }
    imports
}

/// The modules a module of the library imports, `module` as `layer::name` (or `layer` for
/// a mod.rs).
fn imports_of_module(imports: &BTreeMap<Module, BTreeSet<Module>>, module: &str) -> Vec<String> {
    let (layer, name) = match module.split_once("::") {
        Some((layer, name)) => (layer, Some(name.to_string())),
        None => (module, None),
    };
    let key = Module {
        layer: layer.into(),
        name,
    };
    imports
        .get(&key)
        .unwrap_or_else(|| panic!("no module {module} in runtime/src"))
        .iter()
        .map(Module::to_string)
        .collect()
}

#[test]
fn no_module_imports_a_higher_layer_or_closes_a_circle() {
    let imports = library_imports();
    for layer in LAYERS {
        assert!(
            imports.keys().any(|m| m.layer == layer),
            "no module found in the layer {layer}: the test reads runtime/src/{layer}/"
        );
    }
    // The scan reads the imports it should: the simulator's loop uses the report, the
    // deadline phase and the clock.
    let sim_loop = imports_of_module(&imports, "loops::sim_loop");
    for used in [
        "accounting::report",
        "qualification::deadline_phase",
        "plumbing::clock",
    ] {
        assert!(sim_loop.iter().any(|m| m == used), "{sim_loop:?}");
    }
    let found = violations(&imports);
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn plumbing_uses_plumbing_only() {
    for (module, used) in library_imports() {
        if module.layer == "plumbing" {
            for target in used {
                assert_eq!(target.layer, "plumbing", "{module} imports {target}");
            }
        }
    }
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
fn the_policy_loop_does_not_use_the_simulator_loop() {
    let imports = library_imports();
    let used = imports_of_module(&imports, "loops::policy_loop");
    assert!(!used.iter().any(|m| m == "loops::sim_loop"), "{used:?}");
    // Nor does anything the simulator's loop is built on use the loop back. Its users are
    // the command line and the world's re-simulation (`rally replay --world`), which steps a
    // `SimBackend` by the loop's rule; the loop uses neither.
    let users = ["loops::sim_loop", "loops::replay_world"];
    for (module, used) in &imports {
        if !users.contains(&module.to_string().as_str()) && module.layer != "cli" {
            assert!(
                !used.iter().any(|m| m.to_string() == "loops::sim_loop"),
                "{module} imports loops::sim_loop"
            );
        }
    }
}

#[test]
fn the_rule_fails_on_an_upward_import_and_on_a_circle() {
    let module = |layer: &str, name: &str| Module {
        layer: layer.into(),
        name: Some(name.into()),
    };
    let no_aliases = BTreeMap::new();
    let parse = |source: &str| imports_of(source, &no_aliases).unwrap();

    // Upward: accounting's report naming the simulator's loop (a circle with the loop too).
    let mut imports = BTreeMap::new();
    imports.insert(
        module("accounting", "report"),
        parse("use crate::loops::sim_loop::Mode;\nuse crate::plumbing::clock;"),
    );
    let found = violations(&imports);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].contains("accounting::report (layer accounting) imports loops::sim_loop"));
    imports.insert(
        module("loops", "sim_loop"),
        parse("use crate::accounting::report::RunReport;"),
    );
    let found = violations(&imports);
    assert!(
        found
            .iter()
            .any(|f| f.starts_with("between layers, a circle: ")),
        "{found:?}"
    );
    assert!(
        found.iter().any(|f| f.starts_with("a circle: ")
            && f.contains("accounting::report")
            && f.contains("loops::sim_loop")),
        "{found:?}"
    );

    // Upward from plumbing.
    let mut imports = BTreeMap::new();
    imports.insert(
        module("plumbing", "ipc"),
        parse("fn f() { let _ = crate::cli::parse_duration(\"1s\"); }"),
    );
    let found = violations(&imports);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].contains("plumbing::ipc (layer plumbing) imports cli"));

    // A circle inside one layer.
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

    // A plain `use` of a module names it, as a path through it does.
    assert_eq!(
        parse("use crate::plumbing::clock;"),
        BTreeSet::from([module("plumbing", "clock")])
    );
    // Comments, other crates and the crate root's items are no imports.
    assert!(
        parse("// use crate::cli::x;\nuse rally_runtime::cli::y;\nuse crate::Thing;").is_empty()
    );
    // The root's re-exports are the modules they re-export.
    let aliases = root_aliases("pub mod loops;\npub use loops::params;\n");
    assert_eq!(
        imports_of("use crate::params::Blob;", &aliases).unwrap(),
        BTreeSet::from([module("loops", "params")])
    );
    // Paths that would hide their module are refused.
    for hidden in [
        "use crate::{loops::x, cli::y};",
        "use crate::loops::{sim_loop, policy_loop};",
        "use crate::loops;",
        "use super::sim_loop::Mode;",
    ] {
        assert!(imports_of(hidden, &no_aliases).is_err(), "{hidden}");
    }
    // A test module's `use super::*;` is its own file.
    assert!(parse("mod tests { use super::*; fn f() { super::g(); } }").is_empty());
}
