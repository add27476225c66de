//! The repository stands alone: no file in it names the sibling folder the project was developed
//! beside (`..` + `/shared`, or its `SPEC.md`, `STYLE.md`, `data/`). Whatever a test, a doc or a
//! comment needs from there lives in `tests/data/` or `docs/`, so a fresh clone builds, tests and
//! reads without it.

use std::path::{Path, PathBuf};

/// The names that would point outside the repository. Built from pieces so this file does not
/// match itself.
fn forbidden() -> Vec<String> {
    let folder = ["..", "/", "shared"].concat();
    let mut names = vec![folder];
    for inside in ["SPEC.md", "STYLE.md", "data/", "hooks/", "paper/"] {
        names.push(["shared", "/", inside].concat());
    }
    names
}

/// Build outputs and tool caches are not part of the repository.
fn skipped(name: &str) -> bool {
    matches!(
        name,
        ".git" | "target" | "build" | "__pycache__" | ".pytest_cache"
    ) || name.starts_with(".venv")
        || name.ends_with(".egg-info")
}

fn walk(dir: &Path, files: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let entry = entry.unwrap();
        let name = entry.file_name().to_string_lossy().into_owned();
        if skipped(&name) {
            continue;
        }
        let kind = entry.file_type().unwrap();
        if kind.is_dir() {
            walk(&entry.path(), files);
        } else if kind.is_file() {
            files.push(entry.path());
        }
    }
}

#[test]
fn no_file_names_a_folder_outside_the_repository() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    walk(root, &mut files);
    assert!(
        files
            .iter()
            .any(|f| f.ends_with("tests/suite/self_contained.rs")),
        "the walk missed this very file: {} files seen",
        files.len()
    );
    let forbidden = forbidden();
    let mut offenders = Vec::new();
    for file in &files {
        let bytes = std::fs::read(file).unwrap();
        // Lossy: binary fixtures are searched too (a path inside them would be just as wrong).
        let text = String::from_utf8_lossy(&bytes);
        for (number, line) in text.lines().enumerate() {
            if let Some(name) = forbidden.iter().find(|name| line.contains(name.as_str())) {
                let path = file.strip_prefix(root).unwrap().display();
                offenders.push(format!("{path}:{}: names {name}", number + 1));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "files name a folder outside the repository (copy what is needed into tests/data/ or \
         docs/):\n{}",
        offenders.join("\n")
    );
}

#[test]
fn the_reference_fixtures_are_in_the_repository() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for fixture in [
        "tests/data/ipf/cheetah_reference.json",
        "tests/data/swimmer/reference_128.json",
        "tests/data/swimmer/reference_128_fields_step200.npy",
        "tests/data/swimmer/reference_128_fields_step400.npy",
        "tests/data/swimmer/reference_128_fields_step600.npy",
        "data/ipf/plant.json",
        "data/ipf/experiment.json",
        "docs/SPEC.md",
        "docs/CONVENTIONS.md",
        "docs/REFERENCE_SCHEME.md",
        "docs/SOLVER_NOTES.md",
    ] {
        assert!(root.join(fixture).is_file(), "{fixture} is missing");
    }
}

/// The integration tests are one binary (`tests/suite/main.rs`): a file in `tests/suite/` that
/// `main.rs` does not declare would never be compiled, and a file left directly in `tests/` would
/// build a binary of its own again. Both are caught here.
#[test]
fn every_test_file_is_a_module_of_the_suite() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let main = std::fs::read_to_string(root.join("tests/suite/main.rs")).unwrap();
    let declared: Vec<&str> = main
        .lines()
        .filter_map(|line| line.strip_prefix("mod ")?.strip_suffix(';'))
        .collect();
    let mut missing = Vec::new();
    for entry in std::fs::read_dir(root.join("tests/suite")).unwrap() {
        let path = entry.unwrap().path();
        let stem = path.file_stem().unwrap().to_string_lossy().into_owned();
        let is_module = path.is_dir() || path.extension().is_some_and(|e| e == "rs");
        if is_module && stem != "main" && !declared.contains(&stem.as_str()) {
            missing.push(stem);
        }
    }
    assert!(
        missing.is_empty(),
        "tests/suite/main.rs does not declare: {missing:?}"
    );
    // The same inside each module folder (`unit/`, `support/`, `common/`): its mod.rs lists its files.
    for entry in std::fs::read_dir(root.join("tests/suite")).unwrap() {
        let dir = entry.unwrap().path();
        let Ok(index) = std::fs::read_to_string(dir.join("mod.rs")) else {
            continue;
        };
        for file in std::fs::read_dir(&dir).unwrap() {
            let path = file.unwrap().path();
            let stem = path.file_stem().unwrap().to_string_lossy().into_owned();
            let declared = index.contains(&format!("mod {stem};"));
            if path.extension().is_some_and(|e| e == "rs") && stem != "mod" && !declared {
                missing.push(format!("{}/{stem}", dir.display()));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "module folders do not declare: {missing:?}"
    );
    let stray: Vec<_> = std::fs::read_dir(root.join("tests"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "rs"))
        .collect();
    assert!(
        stray.is_empty(),
        "test files outside tests/suite/ build binaries of their own: {stray:?}"
    );
}
