//! The README and docs/ against the code: every test they cite exists, and
//! every figure they publish that a test holds is the test's own figure.

use std::path::Path;

use crate::support::repo;

const DOCS: &[&str] = &["README.md", "docs/method.md", "docs/engine.md", "docs/outputs.md"];

/// A published figure a test asserts near: `template` with `{}` for the
/// value is written in `doc`; the value is `const NAME: f64 = VALUE;` in
/// `test_file`, which asserts the measured figure against `NAME`.
struct Figure {
    doc: &'static str,
    template: &'static str,
    test_file: &'static str,
    constant: &'static str,
}

const FIGURES: &[Figure] = &[
    Figure {
        doc: "README.md",
        template: "gradient is **{} nT/m**",
        test_file: "tests/integration/false_gradient.rs",
        constant: "FALSE_GRADIENT_NT_PER_M",
    },
    Figure {
        doc: "README.md",
        template: "seed 3 alone, the test: {} m",
        test_file: "tests/integration/survey_targets.rs",
        constant: "POSITION_ERROR_M",
    },
    Figure {
        doc: "README.md",
        template: "at most {} m from the truth (seeds 1–3)",
        test_file: "stages/georeference/tests/georeference/grid_survey.rs",
        constant: "WORST_POSITION_ERROR_M",
    },
    Figure {
        doc: "README.md",
        template: "RMS error {}× the mean σ on seeds 1–3",
        test_file: "stages/georeference/tests/georeference/grid_survey.rs",
        constant: "RMS_ERROR_OVER_SIGMA",
    },
    Figure {
        doc: "docs/method.md",
        template: "3.6 nT off here): {} nT RMS on 2 m lines",
        test_file: "stages/grid/tests/maps_against_truth.rs",
        constant: "MAP_2M_NT",
    },
    Figure {
        doc: "docs/method.md",
        template: "on the same area flown at 4 m, {} nT",
        test_file: "stages/grid/tests/maps_against_truth.rs",
        constant: "MAP_4M_NT",
    },
];

/// `const NAME: f64 = VALUE;` in `file`, as written.
fn constant_in(file: &str, name: &str) -> Option<String> {
    let text = std::fs::read_to_string(repo(file)).ok()?;
    let decl = format!("const {name}: f64 = ");
    let at = text.find(&decl)? + decl.len();
    Some(text[at..].split(';').next()?.trim().to_string())
}

#[test]
fn every_published_figure_a_test_holds_is_the_figure_of_that_test() {
    for f in FIGURES {
        let value = constant_in(f.test_file, f.constant)
            .unwrap_or_else(|| panic!("{}: no `const {}: f64`", f.test_file, f.constant));
        let written = f.template.replace("{}", &value);
        // Compared as words: a reflowed paragraph says the same.
        let words = |t: &str| t.split_whitespace().collect::<Vec<_>>().join(" ");
        let (doc, written) = (words(&std::fs::read_to_string(repo(f.doc)).unwrap()), words(&written));
        assert!(doc.contains(&written), "{} does not say `{written}` ({} in {})", f.doc, f.constant, f.test_file);
    }
}

/// `path` or `path::name` as cited, when it names a test file.
fn cited_tests(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for (i, _) in text.match_indices(".rs") {
        let start = text[..i].rfind(|c: char| !(c.is_alphanumeric() || "_-/.".contains(c))).map_or(0, |s| s + 1);
        let path = &text[start..i + 3];
        if !path.contains("tests/") {
            continue;
        }
        let rest = &text[i + 3..];
        let name = rest.strip_prefix("::").map(|r| {
            let n: String = r.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            // A name cut short with `…` is cited by its beginning.
            let whole = !r[n.len()..].starts_with('…');
            (n, whole)
        });
        out.push(match name {
            Some((n, whole)) if !n.is_empty() => format!("{path}::{n}{}", if whole { "(" } else { "" }),
            _ => path.to_string(),
        });
    }
    out
}

#[test]
fn every_test_the_docs_cite_exists() {
    let mut checked = 0;
    for doc in DOCS {
        let text = std::fs::read_to_string(repo(doc)).unwrap();
        for cite in cited_tests(&text) {
            let (path, name) = cite.split_once("::").map_or((cite.as_str(), None), |(p, n)| (p, Some(n)));
            let file = repo(path);
            assert!(Path::new(&file).is_file(), "{doc} cites {path}, which does not exist");
            if let Some(name) = name {
                let code = std::fs::read_to_string(&file).unwrap();
                assert!(code.contains(&format!("fn {name}")), "{doc} cites {cite}: no test `{name}` in {path}");
            }
            checked += 1;
        }
    }
    // README and docs cite some thirty tests; none found means the scan broke.
    assert!(checked >= 20, "only {checked} citations found");
}

/// The README's kinds table is the one `magpipe kinds --markdown` makes
/// from the kinds (their ports, and each parameter's doc comment): a kind,
/// a port or a parameter changed in the code and not in the README fails.
#[test]
fn the_readmes_kinds_table_is_the_one_the_kinds_make() {
    let readme = std::fs::read_to_string(repo("README.md")).unwrap();
    let start = "<!-- kinds: `magpipe kinds --markdown` writes this table; tests/integration/docs.rs checks it -->\n";
    let table = readme
        .split_once(start)
        .and_then(|(_, rest)| rest.split_once("<!-- end of kinds -->"))
        .map(|(table, _)| table)
        .expect("README.md has the kinds table between its markers");
    let made = magpipe::kinds::markdown_table();
    if cfg!(feature = "zenoh") {
        assert_eq!(table, made, "README.md's kinds table: paste `cargo run --all-features -- kinds --markdown`");
    } else {
        // Without the bridges this build lists fewer kinds; each of its rows is there.
        for row in made.lines() {
            assert!(table.lines().any(|l| l == row), "README.md's kinds table lacks or differs in:\n{row}");
        }
    }
    // Every parameter of every kind says what it is.
    for kind in magpipe::kinds::KINDS.kinds() {
        let docs = kind.param_docs();
        let keys: Vec<&str> = docs.iter().map(|d| d.key.as_str()).collect();
        assert_eq!(keys, kind.param_keys(), "kind `{}`: the schema's keys and the struct's", kind.name());
        for d in &docs {
            assert!(d.doc.len() > 10, "kind `{}`: param `{}` has no doc comment", kind.name(), d.key);
        }
    }
}
