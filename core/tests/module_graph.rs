//! No import circles between modules (issue 15), in this crate and in the server's.
//!
//! Reads `core/src/**.rs` and `server/src/**.rs`, collects every `crate::…` and `super::…`
//! path outside comments, strings and `#[cfg(test)]` modules, and builds the module graph:
//! one node per top-level module (`train`, `scene`, …), and one per file under the
//! directories listed in [`SPLIT`] (`service::scoring`, …). A module and its own children
//! (`mod.rs` re-exporting them, a child using its parent's items) are not a circle.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Directories whose files each count as a module of their own.
const SPLIT: &[&str] = &["service"];

type ModPath = Vec<String>;

/// Where an edge comes from, for the failure message.
#[derive(Debug, Clone)]
struct Site {
    file: PathBuf,
    line: usize,
}

/// `src/a/b.rs` → `[a, b]`; `src/a/mod.rs` → `[a]`; `lib.rs`, `main.rs` → `[]`.
fn module_of(src: &Path, file: &Path) -> ModPath {
    let rel = file.strip_prefix(src).expect("file under src");
    let mut parts: ModPath = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().expect("file name");
    let stem = last.trim_end_matches(".rs");
    if !(stem == "mod" || (parts.is_empty() && (stem == "lib" || stem == "main"))) {
        parts.push(stem.to_string());
    }
    parts
}

/// The graph node a module belongs to: its top-level module, or two levels under [`SPLIT`].
fn node_of(module: &[String]) -> ModPath {
    let depth = match module.first() {
        Some(top) if SPLIT.contains(&top.as_str()) => 2,
        _ => 1,
    };
    module.iter().take(depth).cloned().collect()
}

/// Source with comments, string and char literals blanked (newlines kept, so lines count).
fn strip(src: &str) -> String {
    let b = src.as_bytes();
    let mut out = String::with_capacity(src.len());
    let mut i = 0;
    let blank = |s: &[u8], out: &mut String| {
        for &c in s {
            out.push(if c == b'\n' { '\n' } else { ' ' });
        }
    };
    while i < b.len() {
        let rest = &b[i..];
        if rest.starts_with(b"//") {
            let end = rest.iter().position(|&c| c == b'\n').unwrap_or(rest.len());
            blank(&rest[..end], &mut out);
            i += end;
        } else if rest.starts_with(b"/*") {
            let (mut depth, mut j) = (1, 2);
            while j < rest.len() && depth > 0 {
                if rest[j..].starts_with(b"/*") {
                    depth += 1;
                    j += 2;
                } else if rest[j..].starts_with(b"*/") {
                    depth -= 1;
                    j += 2;
                } else {
                    j += 1;
                }
            }
            blank(&rest[..j], &mut out);
            i += j;
        } else if let Some(len) = raw_string_len(rest) {
            blank(&rest[..len], &mut out);
            i += len;
        } else if rest[0] == b'"' {
            let mut j = 1;
            while j < rest.len() && rest[j] != b'"' {
                j += if rest[j] == b'\\' { 2 } else { 1 };
            }
            let end = (j + 1).min(rest.len());
            blank(&rest[..end], &mut out);
            i += end;
        } else if let Some(len) = char_literal_len(&src[i..]) {
            blank(&rest[..len], &mut out);
            i += len;
        } else {
            let ch = src[i..].chars().next().expect("char");
            out.push(ch);
            i += ch.len_utf8();
        }
    }
    out
}

/// Length of a raw string literal `r#"…"#` (or `br"…"`) at the start of `s`.
fn raw_string_len(s: &[u8]) -> Option<usize> {
    let start = match s {
        [b'r', ..] => 1,
        [b'b', b'r', ..] => 2,
        _ => return None,
    };
    let hashes = s[start..].iter().take_while(|&&c| c == b'#').count();
    if s.get(start + hashes) != Some(&b'"') {
        return None;
    }
    let mut close = vec![b'"'];
    close.extend(std::iter::repeat_n(b'#', hashes));
    let body = start + hashes + 1;
    let end = s[body..].windows(close.len()).position(|w| w == close)?;
    Some(body + end + close.len())
}

/// Length of a char literal (`'x'`, `'\n'`, `'\u{..}'`) at the start of `s`; lifetimes are not.
fn char_literal_len(s: &str) -> Option<usize> {
    let rest = s.strip_prefix('\'')?;
    if let Some(esc) = rest.strip_prefix('\\') {
        let end = esc.char_indices().take(12).find(|(_, c)| *c == '\'')?.0;
        return Some(end + 3);
    }
    let ch = rest.chars().next()?;
    rest[ch.len_utf8()..]
        .starts_with('\'')
        .then_some(2 + ch.len_utf8())
}

/// `src` with the bodies of `#[cfg(test)]` items blanked.
fn without_test_modules(src: &str) -> String {
    let mut out = src.to_string();
    let mut from = 0;
    while let Some(at) = out[from..].find("#[cfg(test)]").map(|p| p + from) {
        let Some(open) = out[at..].find('{').map(|p| p + at) else {
            break;
        };
        // Only an item whose body opens before its first `;` (a `mod x;` has none).
        if out[at..open].contains(';') {
            from = at + 1;
            continue;
        }
        let mut depth = 0;
        let mut end = out.len();
        for (k, c) in out[open..].char_indices() {
            match c {
                '{' => depth += 1,
                '}' => {
                    depth -= 1;
                    if depth == 0 {
                        end = open + k + 1;
                        break;
                    }
                }
                _ => {}
            }
        }
        let blanked: String = out[at..end]
            .chars()
            .map(|c| if c == '\n' { '\n' } else { ' ' })
            .collect();
        out.replace_range(at..end, &blanked);
        from = end;
    }
    out
}

fn is_ident(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}

/// Reads an identifier at `s[i..]`, skipping whitespace first.
fn ident_at(s: &[u8], mut i: usize) -> (Option<String>, usize) {
    while i < s.len() && s[i].is_ascii_whitespace() {
        i += 1;
    }
    let start = i;
    while i < s.len() && is_ident(s[i]) {
        i += 1;
    }
    let name = (i > start).then(|| String::from_utf8_lossy(&s[start..i]).into_owned());
    (name, i)
}

/// The path after a `crate::`/`super::` prefix that ends at `s[i]`: its identifiers, up to
/// the first non-path token; a `{…}` group yields one path per entry.
fn paths_at(s: &[u8], i: usize) -> Vec<ModPath> {
    let (mut prefix, mut i) = (ModPath::new(), i);
    loop {
        while i < s.len() && s[i].is_ascii_whitespace() {
            i += 1;
        }
        if s.get(i) == Some(&b'{') {
            return group_entries(s, i + 1)
                .into_iter()
                .map(|entry| prefix.iter().cloned().chain(entry).collect())
                .collect();
        }
        let (name, next) = ident_at(s, i);
        let Some(name) = name else {
            return vec![prefix];
        };
        prefix.push(name);
        i = next;
        if s[i..].starts_with(b"::") {
            i += 2;
        } else {
            return vec![prefix];
        }
    }
}

/// Entries of a `{a::b, c, d::{e, f}}` group starting after its `{`.
fn group_entries(s: &[u8], mut i: usize) -> Vec<ModPath> {
    let mut out = Vec::new();
    loop {
        out.extend(paths_at(s, i));
        // Skip to this entry's end: a `,` or the closing `}` at this depth.
        let mut depth = 0;
        while i < s.len() {
            match s[i] {
                b'{' => depth += 1,
                b'}' if depth == 0 => return out,
                b'}' => depth -= 1,
                b',' if depth == 0 => break,
                _ => {}
            }
            i += 1;
        }
        i += 1;
        if i >= s.len() {
            return out;
        }
    }
}

/// Every module path a file refers to through `crate::` or `super::`, resolved from
/// `module` (the file's own module), with the line it appears on.
fn references(module: &[String], src: &str) -> Vec<(ModPath, usize)> {
    let text = without_test_modules(&strip(src));
    let s = text.as_bytes();
    let mut out = Vec::new();
    for (prefix, resolve) in [("crate::", false), ("super::", true)] {
        let mut from = 0;
        while let Some(at) = text[from..].find(prefix).map(|p| p + from) {
            from = at + prefix.len();
            if at > 0 && (is_ident(s[at - 1]) || s[at - 1] == b'$' || s[at - 1] == b':') {
                continue;
            }
            let line = text[..at].matches('\n').count() + 1;
            // `super::super::x`: count the levels.
            let (mut levels, mut i) = (1, from);
            while resolve && text[i..].starts_with("super::") {
                levels += 1;
                i += "super::".len();
            }
            for path in paths_at(s, i) {
                let base: ModPath = if resolve {
                    module[..module.len().saturating_sub(levels)].to_vec()
                } else {
                    ModPath::new()
                };
                out.push((base.into_iter().chain(path).collect(), line));
            }
        }
    }
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("dir entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// Node → (node it uses → first place it does).
type Graph = BTreeMap<ModPath, BTreeMap<ModPath, Site>>;

fn module_graph(src: &Path) -> Graph {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: Vec<ModPath> = files.iter().map(|f| module_of(src, f)).collect();
    let nodes: BTreeSet<ModPath> = modules.iter().map(|m| node_of(m)).collect();
    let mut graph = Graph::new();
    for (file, module) in files.iter().zip(&modules) {
        let from = node_of(module);
        graph.entry(from.clone()).or_default();
        let text = std::fs::read_to_string(file).expect("read source");
        for (path, line) in references(module, &text) {
            // The longest prefix of the path that is a node (the rest is an item in it).
            let Some(to) = (1..=path.len())
                .rev()
                .map(|k| path[..k].to_vec())
                .find(|p| nodes.contains(p))
            else {
                continue;
            };
            let related = to.starts_with(&from) || from.starts_with(&to);
            if !related {
                graph
                    .entry(from.clone())
                    .or_default()
                    .entry(to)
                    .or_insert_with(|| Site {
                        file: file.clone(),
                        line,
                    });
            }
        }
    }
    graph
}

/// Every cycle's nodes (one per strongly connected component of more than one node).
fn cycles(graph: &Graph) -> Vec<Vec<ModPath>> {
    let reach = |from: &ModPath| -> BTreeSet<ModPath> {
        let (mut seen, mut stack) = (BTreeSet::new(), vec![from.clone()]);
        while let Some(n) = stack.pop() {
            for m in graph.get(&n).into_iter().flat_map(|e| e.keys()) {
                if seen.insert(m.clone()) {
                    stack.push(m.clone());
                }
            }
        }
        seen
    };
    let reachable: BTreeMap<ModPath, BTreeSet<ModPath>> =
        graph.keys().map(|n| (n.clone(), reach(n))).collect();
    let mut done = BTreeSet::new();
    let mut out = Vec::new();
    for n in graph.keys() {
        if done.contains(n) || !reachable[n].contains(n) {
            continue;
        }
        let scc: Vec<ModPath> = graph
            .keys()
            .filter(|m| reachable[n].contains(*m) && reachable[*m].contains(n))
            .cloned()
            .collect();
        done.extend(scc.iter().cloned());
        out.push(scc);
    }
    out
}

/// One concrete circle through `scc[0]`, edge by edge, with where each import is.
fn describe(graph: &Graph, scc: &[ModPath]) -> String {
    let name = |p: &ModPath| p.join("::");
    let inside: BTreeSet<&ModPath> = scc.iter().collect();
    // Breadth-first from scc[0] back to itself, within the component.
    let start = &scc[0];
    let mut prev: BTreeMap<ModPath, ModPath> = BTreeMap::new();
    let mut queue = std::collections::VecDeque::from([start.clone()]);
    'search: while let Some(n) = queue.pop_front() {
        for m in graph[&n].keys().filter(|m| inside.contains(m)) {
            if m == start {
                prev.insert(start.clone(), n.clone());
                break 'search;
            }
            if !prev.contains_key(m) {
                prev.insert(m.clone(), n.clone());
                queue.push_back(m.clone());
            }
        }
    }
    let mut path = vec![start.clone()];
    let mut at = prev[start].clone();
    while &at != start {
        path.push(at.clone());
        at = prev[&at].clone();
    }
    path.push(start.clone());
    path.reverse();
    let mut text = format!(
        "import circle: {}\n",
        path.iter().map(name).collect::<Vec<_>>().join(" -> ")
    );
    for w in path.windows(2) {
        let site = &graph[&w[0]][&w[1]];
        let _ = writeln!(
            text,
            "  {} uses {} at {}:{}",
            name(&w[0]),
            name(&w[1]),
            site.file.display(),
            site.line
        );
    }
    text
}

fn assert_acyclic(src: &Path) {
    let graph = module_graph(src);
    assert!(graph.len() > 3, "no modules found under {}", src.display());
    let found = cycles(&graph);
    let report: String = found.iter().map(|scc| describe(&graph, scc)).collect();
    assert!(found.is_empty(), "{}:\n{report}", src.display());
}

fn crate_src(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(name)
        .join("src")
}

#[test]
fn core_modules_have_no_import_circles() {
    assert_acyclic(&crate_src("core"));
}

#[test]
fn server_modules_have_no_import_circles() {
    assert_acyclic(&crate_src("server"));
}

/// The checker itself: finds a circle through a `{…}` group and `super::`, ignores
/// comments, strings, tests and a parent re-exporting its child.
#[test]
fn checker_finds_circles_and_ignores_the_rest() {
    let dir = std::env::temp_dir().join(format!("gordon-module-graph-{}", std::process::id()));
    let src = dir.join("src");
    std::fs::create_dir_all(src.join("service")).unwrap();
    let write = |p: &str, s: &str| std::fs::write(src.join(p), s).unwrap();
    write(
        "lib.rs",
        "pub mod a;\npub mod b;\npub mod c;\npub mod service;\n",
    );
    write("a.rs", "use crate::{x::Y, b::{B, Bb}};\n");
    write(
        "b.rs",
        "// use crate::c::C;\nconst S: &str = \"crate::c\";\nuse crate::a::A;\n",
    );
    write(
        "c.rs",
        "use crate::service::one::One;\n#[cfg(test)]\nmod tests {\n    use crate::a::A;\n}\n",
    );
    write(
        "service/mod.rs",
        "pub mod one;\npub mod two;\npub use one::One;\n",
    );
    write(
        "service/one.rs",
        "use super::two::Two;\nuse crate::service::Other;\n",
    );
    write("service/two.rs", "fn f() { let _ = super::one::One; }\n");
    let graph = module_graph(&src);
    let found = cycles(&graph);
    let names: Vec<Vec<String>> = found
        .iter()
        .map(|scc| scc.iter().map(|p| p.join("::")).collect())
        .collect();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(
        names,
        vec![
            vec!["a".to_string(), "b".to_string()],
            vec!["service::one".to_string(), "service::two".to_string()],
        ],
        "{graph:#?}"
    );
}
