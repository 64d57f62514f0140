//! The repository's cross-references resolve: every "design §N" in code, tests, scripts and
//! documents names a heading of docs/design.md, and every relative link of a Markdown file
//! names a file that exists.

use std::path::{Path, PathBuf};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// Folders that are not the project's own text: build outputs, the test venv, git's store.
const SKIPPED: [&str; 4] = ["target", ".venv", ".git", "fuzz-corpus"];

const TEXT: [&str; 7] = ["rs", "md", "py", "sh", "json", "toml", "txt"];

fn text_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for path in entries {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            if !SKIPPED.contains(&name.as_str()) {
                text_files(&path, out);
            }
        } else if path.extension().is_some_and(|e| TEXT.contains(&e.to_string_lossy().as_ref())) {
            out.push(path);
        }
    }
}

/// The section marks after "design §" in `text`: `3a` of "design §3a.", `6` of "design §6".
fn section_references(text: &str) -> Vec<String> {
    text.match_indices("design §")
        .map(|(at, m)| text[at + m.len()..].chars().take_while(|c| c.is_ascii_alphanumeric()).collect::<String>())
        .collect()
}

/// The section marks that head a section of `design`: `§3a` in a line starting with `#`.
fn section_headings(design: &str) -> Vec<String> {
    design
        .lines()
        .filter(|line| line.starts_with('#'))
        .flat_map(|line| {
            line.match_indices('§')
                .map(|(at, m)| line[at + m.len()..].chars().take_while(|c| c.is_ascii_alphanumeric()).collect())
                .collect::<Vec<String>>()
        })
        .collect()
}

#[test]
fn every_design_reference_names_a_heading_of_the_design() {
    let root = Path::new(ROOT);
    let design = std::fs::read_to_string(root.join("docs/design.md")).expect("docs/design.md exists");
    let headings = section_headings(&design);
    assert!(headings.len() >= 7, "docs/design.md heads too few sections with §: {headings:?}");
    let mut files = Vec::new();
    text_files(root, &mut files);
    let (mut checked, mut unresolved) = (0, Vec::new());
    // This file quotes references as examples of what it reads.
    let this_file = root.join(file!());
    for file in files.iter().filter(|f| **f != this_file) {
        let Ok(text) = std::fs::read_to_string(file) else { continue };
        for reference in section_references(&text) {
            checked += 1;
            if reference.is_empty() || !headings.contains(&reference) {
                unresolved.push(format!("{}: design §{reference}", file.strip_prefix(root).unwrap().display()));
            }
        }
    }
    assert!(unresolved.is_empty(), "references without a heading in docs/design.md:\n{}", unresolved.join("\n"));
    assert!(checked > 50, "only {checked} references found: the search itself is broken");
}

/// The targets of `[text](target)` links in Markdown, without any `#anchor`.
fn link_targets(markdown: &str) -> Vec<String> {
    markdown
        .match_indices("](")
        .filter_map(|(at, m)| {
            let rest = &markdown[at + m.len()..];
            let target = &rest[..rest.find(')')?];
            let target = target.split('#').next().unwrap_or_default();
            let external = target.contains("://") || target.starts_with("mailto:");
            (!target.is_empty() && !external).then(|| target.to_string())
        })
        .collect()
}

#[test]
fn every_relative_markdown_link_names_a_file() {
    let root = Path::new(ROOT);
    let mut files = Vec::new();
    text_files(root, &mut files);
    let mut broken = Vec::new();
    for file in files.iter().filter(|f| f.extension().is_some_and(|e| e == "md")) {
        let text = std::fs::read_to_string(file).unwrap();
        for target in link_targets(&text) {
            if !file.parent().unwrap().join(&target).exists() {
                broken.push(format!("{}: {target}", file.strip_prefix(root).unwrap().display()));
            }
        }
    }
    assert!(broken.is_empty(), "links to missing files:\n{}", broken.join("\n"));
}

#[test]
fn the_checkers_read_what_they_should() {
    assert_eq!(section_references("see design §3a. and design §6, not SPEC §2"), ["3a", "6"]);
    assert_eq!(section_headings("# Design\n## §3. Components\ntext §9\n### §3a. The alike backbone"), ["3", "3a"]);
    assert_eq!(link_targets("[a](docs/a.md#x) [b](https://x.org) ![c](img.png)"), ["docs/a.md", "img.png"]);
}
