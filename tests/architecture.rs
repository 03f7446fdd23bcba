//! The code base's shape, checked: no import cycle between sibling modules, no long source file
//! without a stated reason, a README code map that matches `ls src`, and a product that speaks
//! only of itself. These are read from the source tree, so a change that breaks one fails here.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// Source files below `dir`, recursively, sorted.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// The module path of a file under `src/` (`train/run.rs` → [train, run]; `mod.rs` and `lib.rs`
/// name their folder).
fn module_of(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel.iter().map(|c| c.to_string_lossy().into_owned()).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
        parts.pop();
    }
    parts
}

/// The code of a file before its unit tests, without line comments.
fn code_before_tests(text: &str) -> String {
    let code = text.split("#[cfg(test)]\nmod tests").next().unwrap_or("");
    code.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// Every `crate::a::b…` / `super::…` path in `code` (including the items of a `use …::{…}`
/// group), as absolute segment lists.
fn referenced_paths(module: &[String], code: &str) -> Vec<Vec<String>> {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let mut out = Vec::new();
    let bytes: Vec<char> = code.chars().collect();
    let mut i = 0;
    while i < bytes.len() {
        let starts_word = i == 0 || !ident(bytes[i - 1]);
        let rest: String = bytes[i..bytes.len().min(i + 8)].iter().collect();
        let head = if rest.starts_with("crate::") {
            Some(("crate", 7))
        } else if rest.starts_with("super::") {
            Some(("super", 7))
        } else {
            None
        };
        let Some((kind, skip)) = head.filter(|_| starts_word) else {
            i += 1;
            continue;
        };
        let mut base: Vec<String> = if kind == "crate" { Vec::new() } else { module[..module.len() - 1].to_vec() };
        let mut j = i + skip;
        let mut segs: Vec<String> = Vec::new();
        let mut grouped = false;
        loop {
            let start = j;
            while j < bytes.len() && ident(bytes[j]) {
                j += 1;
            }
            let seg: String = bytes[start..j].iter().collect();
            if seg == "super" && segs.is_empty() {
                base.pop();
            } else if !seg.is_empty() {
                segs.push(seg);
            }
            if j + 1 < bytes.len() && bytes[j] == ':' && bytes[j + 1] == ':' {
                j += 2;
                if j < bytes.len() && bytes[j] == '{' {
                    // A group: each item is a path relative to what came before it.
                    let end = (j..bytes.len()).find(|&k| bytes[k] == '}').unwrap_or(bytes.len());
                    let group: String = bytes[j + 1..end].iter().collect();
                    for item in group.split(',') {
                        let item = item.trim().split(" as ").next().unwrap_or("").trim();
                        if item.is_empty() || item.contains('{') {
                            continue;
                        }
                        let mut p = base.clone();
                        p.extend(segs.iter().cloned());
                        p.extend(item.split("::").filter(|s| *s != "self").map(str::to_string));
                        out.push(p);
                    }
                    j = end;
                    grouped = true;
                    break;
                }
                continue;
            }
            break;
        }
        if !grouped {
            let mut p = base;
            p.extend(segs);
            out.push(p);
        }
        i = j.max(i + 1);
    }
    out
}

#[test]
fn no_module_imports_a_sibling_that_imports_it_back() {
    let src = Path::new(ROOT).join("src");
    let files: Vec<PathBuf> = rust_files(&src).into_iter().filter(|f| !f.ends_with("main.rs")).collect();
    let modules: BTreeSet<Vec<String>> = files.iter().map(|f| module_of(&src, f)).collect();
    let resolve = |path: &[String]| -> Vec<String> {
        (0..=path.len()).rev().map(|k| path[..k].to_vec()).find(|p| modules.contains(p)).unwrap_or_default()
    };
    // Edges between siblings: a reference from a to b counts between the children of their
    // lowest common ancestor that contain them (a parent's use of its child, or a child's of its
    // parent, is not a cycle).
    let mut edges: BTreeMap<Vec<String>, BTreeMap<Vec<String>, String>> = BTreeMap::new();
    for f in &files {
        let from = module_of(&src, f);
        let code = code_before_tests(&fs::read_to_string(f).unwrap());
        for p in referenced_paths(&from, &code) {
            let to = resolve(&p);
            let common = from.iter().zip(&to).take_while(|(a, b)| a == b).count();
            if common == from.len() || common == to.len() {
                continue;
            }
            let (a, b) = (from[..=common].to_vec(), to[..=common].to_vec());
            edges
                .entry(a)
                .or_default()
                .entry(b)
                .or_insert_with(|| format!("{} uses {}", from.join("::"), p.join("::")));
        }
    }
    // A cycle is an edge a → b with a path back from b to a.
    let reaches = |from: &Vec<String>, target: &Vec<String>| -> bool {
        let mut seen = BTreeSet::new();
        let mut stack = vec![from.clone()];
        while let Some(m) = stack.pop() {
            if &m == target {
                return true;
            }
            if seen.insert(m.clone()) {
                stack.extend(edges.get(&m).into_iter().flat_map(|e| e.keys().cloned()));
            }
        }
        false
    };
    let mut cycles = Vec::new();
    for (a, bs) in &edges {
        for (b, why) in bs {
            if reaches(b, a) {
                cycles.push(format!("{} → {} ({why})", a.join("::"), b.join("::")));
            }
        }
    }
    assert!(cycles.is_empty(), "import cycles between sibling modules:\n{}", cycles.join("\n"));
}

#[test]
fn the_cycle_check_sees_a_cycle() {
    // The checker's own parsing, on a made-up pair of modules that import each other.
    let a = referenced_paths(&["x".into(), "a".into()], "use super::b::{Thing, more::Other};\n");
    assert_eq!(a, [vec!["x", "b", "Thing"], vec!["x", "b", "more", "Other"]]);
    let b = referenced_paths(&["x".into(), "b".into()], "fn f() { crate::x::a::g(); super::super::y::h() }");
    assert_eq!(b, [vec!["x", "a", "g"], vec!["y", "h"]]);
}

/// Source files over this many lines (tests included) state why in their module doc, with the
/// words "long because".
const LONG_FILE: usize = 800;
/// What "about" 800 allows before a reason is asked for.
const SLACK: usize = 30;

#[test]
fn no_source_file_is_long_without_a_stated_reason() {
    let src = Path::new(ROOT).join("src");
    let mut long = Vec::new();
    for f in rust_files(&src) {
        let text = fs::read_to_string(&f).unwrap();
        let n = text.lines().count();
        let reason = text.lines().take_while(|l| l.starts_with("//!")).any(|l| l.contains("long because"));
        if n > LONG_FILE + SLACK && !reason {
            long.push(format!("{} ({n} lines)", f.strip_prefix(ROOT).unwrap().display()));
        }
    }
    assert!(long.is_empty(), "files over {LONG_FILE} lines without a reason in their module doc:\n{}", long.join("\n"));
}

#[test]
fn the_readme_code_map_lists_exactly_what_ls_src_shows() {
    let readme = fs::read_to_string(Path::new(ROOT).join("README.md")).unwrap();
    let start = readme.find("Code map (`ls src`)").expect("README has a code map");
    let rows: BTreeSet<String> = readme[start..]
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .filter_map(|l| l.split('`').nth(1).map(str::to_string))
        .filter(|name| !name.contains(' '))
        .collect();
    let listed: BTreeSet<String> = fs::read_dir(Path::new(ROOT).join("src"))
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().into_owned();
            if e.path().is_dir() {
                format!("{name}/")
            } else {
                name
            }
        })
        .collect();
    let missing: Vec<_> = listed.difference(&rows).collect();
    let stale: Vec<_> =
        rows.iter().filter(|r| !r.trim_end_matches('/').contains('/')).filter(|r| !listed.contains(*r)).collect();
    assert!(
        missing.is_empty() && stale.is_empty(),
        "not in the README code map: {missing:?}; in it but not in src: {stale:?}"
    );
}

#[test]
fn the_product_speaks_only_of_itself() {
    // Development history and documents outside the repository have no place in the product.
    // The patterns are assembled so this file does not match itself.
    let patterns = [
        format!("{} {}", "session", ""),
        format!("DESIGN {}", '§'),
        format!("STYLE {}", '#'),
        format!("STACK{}md", '.'),
        format!("STYLE{}md", '.'),
        format!("DESIGN{}md", '.'),
        format!("PAPER{}txt", '.'),
        format!("/shared{}", '/'),
    ];
    let mut hits = Vec::new();
    let mut files = vec![Path::new(ROOT).join("README.md")];
    for dir in ["config", "src", "tests", "scripts"] {
        let mut stack = vec![Path::new(ROOT).join(dir)];
        while let Some(d) = stack.pop() {
            for e in fs::read_dir(&d).into_iter().flatten().flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p
                    .extension()
                    .is_some_and(|x| ["rs", "toml", "md", "py", "sh"].contains(&&*x.to_string_lossy()))
                {
                    files.push(p);
                }
            }
        }
    }
    for f in files {
        let Ok(text) = fs::read_to_string(&f) else { continue };
        for (n, line) in text.lines().enumerate() {
            let lower = line.to_lowercase();
            let session_n = lower.match_indices(&patterns[0]).any(|(i, m)| {
                lower[i + m.len()..].starts_with(|c: char| c.is_ascii_digit())
                    && (i == 0 || !lower[..i].ends_with(|c: char| c.is_ascii_alphanumeric()))
            });
            if session_n || patterns[1..].iter().any(|p| line.contains(p.as_str())) {
                hits.push(format!("{}:{}: {}", f.strip_prefix(ROOT).unwrap().display(), n + 1, line.trim()));
            }
        }
    }
    assert!(hits.is_empty(), "history or outside documents named:\n{}", hits.join("\n"));
}
