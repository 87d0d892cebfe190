//! The crate's modules import each other without cycles: each layer (tensor
//! handles, the op table, graphs, executors, config sections, algorithms,
//! the training loop, the commands) uses only layers below it. A module's
//! edges are the `crate::` and `super::` paths in its code (comments and
//! `#[cfg(test)]` modules aside), resolved to the longest module they name.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Module path (`nn::graph`, `crate` for lib.rs) -> source text.
fn crate_modules(src: &Path) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let rel = path.strip_prefix(src).unwrap().with_extension("");
                let parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
                let is_dir_module = parts.last().is_some_and(|p| p == "mod");
                let name = match parts.as_slice() {
                    [one] if one == "lib" || one == "main" => "crate".to_string(),
                    _ if is_dir_module => parts[..parts.len() - 1].join("::"),
                    _ => parts.join("::"),
                };
                out.insert(name, std::fs::read_to_string(&path).unwrap());
            }
        }
    }
    out
}

/// The code without comments and without a trailing `#[cfg(test)] mod tests`.
fn code_of(text: &str) -> String {
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => text,
    };
    text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// Every `crate::`/`super::` path in `code`, brace groups expanded one level.
fn paths_in(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    let bytes = code.as_bytes();
    for start in ["crate::", "super::"] {
        let mut from = 0;
        while let Some(i) = code[from..].find(start) {
            let i = from + i;
            from = i + start.len();
            if i > 0 && (bytes[i - 1].is_ascii_alphanumeric() || bytes[i - 1] == b'_') {
                continue;
            }
            let rest = &code[i..];
            let end = rest.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':')).unwrap_or(rest.len());
            let path = rest[..end].trim_end_matches(':').to_string();
            if rest[end..].starts_with('{') {
                let group = &rest[end + 1..rest[end..].find('}').map_or(rest.len(), |j| end + j)];
                for item in group.split(',') {
                    let first = item.trim().split("::").next().unwrap_or("").split_whitespace().next().unwrap_or("");
                    if !first.is_empty() && first != "self" {
                        out.push(format!("{path}::{first}"));
                    }
                }
            }
            out.push(path);
        }
    }
    out
}

/// The module a path names, from module `current`.
fn resolve(current: &str, path: &str, modules: &BTreeMap<String, String>) -> Option<String> {
    let mut parts: Vec<&str> = path.split("::").collect();
    let mut base: Vec<&str> = if current == "crate" { vec![] } else { current.split("::").collect() };
    match parts[0] {
        "crate" => base.clear(),
        "super" => {
            // The parent module, whether the file is `a/b.rs` or `a/b/mod.rs`.
            base.pop();
            while parts.get(1) == Some(&"super") {
                parts.remove(0);
                base.pop();
            }
        }
        _ => return None,
    }
    let full: Vec<&str> = base.into_iter().chain(parts[1..].iter().copied()).collect();
    (1..=full.len()).rev().map(|k| full[..k].join("::")).find(|m| modules.contains_key(m))
}

fn import_graph(modules: &BTreeMap<String, String>) -> BTreeMap<String, BTreeSet<String>> {
    let mut edges = BTreeMap::new();
    for (name, text) in modules {
        let mut to = BTreeSet::new();
        for path in paths_in(&code_of(text)) {
            if let Some(target) = resolve(name, &path, modules) {
                // A module's own items and its parents' re-exports of it are not edges.
                if target != *name && !name.starts_with(&format!("{target}::")) && target != "crate" {
                    to.insert(target);
                }
            }
        }
        edges.insert(name.clone(), to);
    }
    edges
}

/// One cycle of the graph, if it has any.
fn find_cycle(edges: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        edges: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(node.to_string(), 1);
        path.push(node.to_string());
        for next in edges.get(node).into_iter().flatten() {
            match state.get(next.as_str()) {
                Some(1) => {
                    let from = path.iter().position(|p| p == next).unwrap();
                    let mut cycle = path[from..].to_vec();
                    cycle.push(next.clone());
                    return Some(cycle);
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(next, edges, state, path) {
                        return Some(c);
                    }
                }
            }
        }
        path.pop();
        state.insert(node.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for node in edges.keys() {
        if !state.contains_key(node)
            && let Some(c) = visit(node, edges, &mut state, &mut Vec::new())
        {
            return Some(c);
        }
    }
    None
}

#[test]
fn the_crates_modules_import_each_other_without_cycles() {
    let modules = crate_modules(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"));
    assert!(modules.len() > 50, "found only {} modules", modules.len());
    let edges = import_graph(&modules);
    // The parser sees the imports it must: the executors use the graph, the algorithms the run config.
    assert!(edges["nn::cpu_executor"].contains("nn::graph"), "{:?}", edges["nn::cpu_executor"]);
    assert!(edges["algo::ddpg"].contains("config"), "{:?}", edges["algo::ddpg"]);
    if let Some(cycle) = find_cycle(&edges) {
        panic!("import cycle: {}", cycle.join(" -> "));
    }
}

#[test]
fn a_cycle_is_found_through_super_and_brace_groups() {
    let mut modules = BTreeMap::new();
    modules.insert("a".to_string(), "use crate::b::{Thing, other::More};\n".to_string());
    modules.insert("b".to_string(), "pub struct Thing;\n".to_string());
    modules.insert("b::other".to_string(), "// use crate::a;\nfn f() { super::super::a::g() }\n".to_string());
    let edges = import_graph(&modules);
    assert_eq!(edges["a"], BTreeSet::from(["b".to_string(), "b::other".to_string()]));
    let cycle = find_cycle(&edges).expect("a -> b::other -> a");
    assert!(cycle.contains(&"a".to_string()) && cycle.contains(&"b::other".to_string()), "{cycle:?}");
    // Without the call through super::super, the comment alone makes no edge.
    modules.insert("b::other".to_string(), "// use crate::a;\n".to_string());
    assert_eq!(find_cycle(&import_graph(&modules)), None);
}
