//! The docs are a map that leads somewhere: every relative link in the Markdown files resolves
//! to a file (and its `#anchor` to a heading of it), every `docs/<file>.md §N` or
//! `docs/<file>.md "Heading"` citation in code or docs names a section that exists, nothing
//! cites a document the repository does not contain, and the README stays short.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The repository's root.
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ is inside the workspace").into()
}

/// Every file of the repository the checks read: sources, docs, configuration (not build
/// outputs, virtual environments or hidden folders).
fn files() -> Vec<PathBuf> {
    fn walk(directory: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<_> = std::fs::read_dir(directory)
            .unwrap_or_else(|e| panic!("{}: {e}", directory.display()))
            .map(|entry| entry.expect("a directory entry").path())
            .collect();
        entries.sort();
        for path in entries {
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if path.is_dir() {
                let skipped = name.starts_with('.') && name != ".ci"
                    || ["target", "node_modules", "__pycache__", "abs-data"].contains(&name);
                if !skipped {
                    walk(&path, out);
                }
            } else {
                let kept = [".rs", ".md", ".py", ".pyi", ".toml", ".js", ".html", ".css", ".proto"]
                    .iter()
                    .any(|ext| name.ends_with(ext))
                    || ["Dockerfile", "docker-compose.yml", "run"].contains(&name);
                if kept {
                    out.push(path);
                }
            }
        }
    }
    let mut out = Vec::new();
    walk(&root(), &mut out);
    out
}

/// `path` relative to the root, for messages.
fn shown(path: &Path) -> String {
    path.strip_prefix(root()).unwrap_or(path).display().to_string()
}

/// GitHub's anchor of a heading: lower case, everything but letters, digits, spaces, `-` and
/// `_` dropped, spaces turned into `-`.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || matches!(c, ' ' | '-' | '_'))
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

/// The headings of a Markdown text (outside fenced code), without their `#`s.
fn headings(text: &str) -> Vec<String> {
    let mut fenced = false;
    let mut out = Vec::new();
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
        } else if !fenced && line.starts_with('#') {
            out.push(line.trim_start_matches('#').trim().to_string());
        }
    }
    out
}

/// The link targets of a Markdown text: every `](target)` outside fenced code and inline code,
/// with the line it is on.
fn links(text: &str) -> Vec<(usize, String)> {
    let mut fenced = false;
    let mut out = Vec::new();
    for (number, line) in text.lines().enumerate() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            continue;
        }
        // Inline code spans dropped: `a](b)` inside backticks is no link.
        let mut prose = String::new();
        for (i, part) in line.split('`').enumerate() {
            if i % 2 == 0 {
                prose.push_str(part);
            }
        }
        let mut rest = prose.as_str();
        while let Some(at) = rest.find("](") {
            let after = &rest[at + 2..];
            let Some(end) = after.find(')') else { break };
            out.push((number + 1, after[..end].to_string()));
            rest = &after[end..];
        }
    }
    out
}

#[test]
fn every_relative_link_in_the_docs_resolves_to_a_file_and_a_heading() {
    let mut broken = Vec::new();
    let mut checked = 0;
    for file in files().iter().filter(|f| f.extension().is_some_and(|e| e == "md")) {
        let text = std::fs::read_to_string(file).expect("a Markdown file reads");
        for (line, target) in links(&text) {
            if target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            checked += 1;
            let (path, anchor) = match target.split_once('#') {
                Some((path, anchor)) => (path, Some(anchor)),
                None => (target.as_str(), None),
            };
            let resolved =
                if path.is_empty() { file.clone() } else { file.parent().unwrap().join(path) };
            let place = format!("{}:{line}: ({target})", shown(file));
            if !resolved.exists() {
                broken.push(format!("{place}: no file {}", resolved.display()));
                continue;
            }
            if let Some(anchor) = anchor {
                let body = std::fs::read_to_string(&resolved).unwrap_or_default();
                if !headings(&body).iter().any(|h| slug(h) == anchor) {
                    broken.push(format!("{place}: no heading with the anchor #{anchor}"));
                }
            }
        }
    }
    assert!(checked > 40, "only {checked} relative links found: is the walk reading the docs?");
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

#[test]
fn every_docs_citation_names_a_section_that_exists() {
    let docs = root().join("docs");
    let mut broken = Vec::new();
    let mut checked = BTreeSet::new();
    for file in files() {
        let text = std::fs::read_to_string(&file).expect("a source file reads");
        for (number, line) in text.lines().enumerate() {
            let mut rest = line;
            while let Some(at) = rest.find("docs/") {
                let after = &rest[at + 5..];
                rest = after;
                let name: String =
                    after.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
                let Some(tail) = after[name.len()..].strip_prefix(".md") else { continue };
                let place = format!("{}:{}", shown(&file), number + 1);
                let target = docs.join(format!("{name}.md"));
                let Ok(body) = std::fs::read_to_string(&target) else {
                    broken.push(format!("{place}: docs/{name}.md does not exist"));
                    continue;
                };
                let sections = headings(&body);
                let tail = tail.trim_start_matches(['\'', 's']).trim_start();
                if let Some(section) = tail.strip_prefix('§') {
                    if section.starts_with('N') {
                        continue; // `§N`: how citations are written, not one
                    }
                    let n: String = section.chars().take_while(char::is_ascii_digit).collect();
                    if !sections.iter().any(|h| h.starts_with(&format!("{n}. "))) {
                        broken.push(format!("{place}: docs/{name}.md has no section {n}"));
                    }
                    checked.insert(format!("docs/{name}.md §{n}"));
                } else if let Some(quoted) = tail.strip_prefix(", \"").or(tail.strip_prefix('"')) {
                    let title = quoted.split('"').next().unwrap_or("");
                    if !sections.iter().any(|h| h.starts_with(title)) {
                        broken.push(format!("{place}: docs/{name}.md has no heading \"{title}\""));
                    }
                    checked.insert(format!("docs/{name}.md \"{title}\""));
                }
            }
        }
    }
    assert!(checked.len() >= 8, "only {} citations found: {checked:?}", checked.len());
    assert!(broken.is_empty(), "citations of missing sections:\n{}", broken.join("\n"));
}

#[test]
fn nothing_cites_a_document_outside_the_repository() {
    // The working documents a project is begun from, by name; spelled in pieces so this file
    // does not cite them itself.
    let outside = [
        ["SPEC", ".md"].concat(),
        ["SPEC", " §"].concat(),
        ["DESIGN", ".md"].concat(),
        ["REFERENCE", ".md"].concat(),
        ["CONTROL_PLANE", ".md"].concat(),
        ["STYLE", ".md"].concat(),
        ["../", "shared/"].concat(),
    ];
    let mut found = Vec::new();
    for file in files() {
        let text = std::fs::read_to_string(&file).expect("a source file reads");
        for (number, line) in text.lines().enumerate() {
            for name in &outside {
                if line.contains(name.as_str()) {
                    found.push(format!("{}:{}: {name}", shown(&file), number + 1));
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "citations of documents not in the repository:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_readme_is_a_short_map() {
    let readme = std::fs::read_to_string(root().join("README.md")).expect("README.md reads");
    let lines = readme.lines().count();
    assert!(lines <= 300, "README.md has {lines} lines; the detail belongs in docs/");
    for document in ["method", "service", "commands", "data", "python", "operations", "results"] {
        assert!(
            readme.contains(&format!("](docs/{document}.md)")),
            "README.md does not link docs/{document}.md"
        );
    }
}

#[test]
fn the_link_checks_read_links_and_anchors_as_github_does() {
    assert_eq!(slug("5. Features φ"), "5-features-φ");
    assert_eq!(
        slug("The optional libtorch backend (`--features tch`)"),
        "the-optional-libtorch-backend---features-tch"
    );
    assert_eq!(
        slug("The tail: where ABS's misses are born"),
        "the-tail-where-abss-misses-are-born"
    );
    let text = "see [a](x.md#b) and `[c](not-a-link)`\n```\n[d](code)\n```\n![pic\n](img.png)";
    assert_eq!(links(text), vec![(1, "x.md#b".to_string()), (6, "img.png".to_string())]);
}
