//! The README shows the example programs as they are: every code block after an
//! `<!-- example: PATH -->` marker is the file at PATH, byte for byte.

use std::path::Path;

#[test]
fn the_readme_examples_are_the_example_files() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let readme = std::fs::read_to_string(repo.join("README.md")).unwrap();
    let mut n_checked = 0;
    for (idx, _) in readme.match_indices("<!-- example: ") {
        let rest = &readme[idx + "<!-- example: ".len()..];
        let path = rest[..rest.find(" -->").unwrap()].trim();
        let fence = rest.find("```").expect("a code block follows the marker");
        let body_start = fence + rest[fence..].find('\n').unwrap() + 1;
        let body_len = rest[body_start..].find("\n```").unwrap() + 1;
        let shown = &rest[body_start..body_start + body_len];
        let file = std::fs::read_to_string(repo.join(path))
            .unwrap_or_else(|e| panic!("README names {path}: {e}"));
        assert_eq!(
            shown, file,
            "the README's copy of {path} differs from the file"
        );
        n_checked += 1;
    }
    assert!(
        n_checked >= 3,
        "only {n_checked} examples marked in the README"
    );
}
