//! The checked-in C header is exactly what the pinned cbindgen generates from src/ffi/, and its
//! version macros agree with Cargo.toml. Regenerate with `DMPC_BLESS=1 cargo test --release --test suite header::`.

use std::path::Path;

fn generate() -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(root.join("cbindgen.toml")).expect("cbindgen.toml");
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(root.join("src/ffi/mod.rs"))
        .generate()
        .expect("cbindgen fails on src/ffi");
    let mut out = Vec::new();
    bindings.write(&mut out);
    String::from_utf8(out).expect("header is UTF-8")
}

#[test]
fn checked_in_header_matches_cbindgen_output() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("include/diffmpc.h");
    let generated = generate();
    if std::env::var_os("DMPC_BLESS").is_some() {
        std::fs::write(&path, &generated).expect("write include/diffmpc.h");
    }
    let checked_in = std::fs::read_to_string(&path).unwrap_or_default();
    if checked_in != generated {
        let first_difference = checked_in
            .lines()
            .zip(generated.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(checked_in.lines().count().min(generated.lines().count()));
        panic!(
            "include/diffmpc.h is stale (first difference at line {}): run \
             `DMPC_BLESS=1 cargo test --release --test suite header::` and commit it",
            first_difference + 1
        );
    }
}

fn macro_value(header: &str, name: &str) -> u64 {
    let prefix = format!("#define {name} ");
    let line = header
        .lines()
        .find(|l| l.starts_with(&prefix))
        .unwrap_or_else(|| panic!("{name} missing from include/diffmpc.h"));
    line[prefix.len()..].trim().parse().expect("integer macro")
}

#[test]
fn version_macros_match_cargo_toml() {
    let header =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("include/diffmpc.h"))
            .expect("include/diffmpc.h");
    for (name, cargo) in [
        ("DMPC_VERSION_MAJOR", env!("CARGO_PKG_VERSION_MAJOR")),
        ("DMPC_VERSION_MINOR", env!("CARGO_PKG_VERSION_MINOR")),
        ("DMPC_VERSION_PATCH", env!("CARGO_PKG_VERSION_PATCH")),
    ] {
        assert_eq!(
            macro_value(&header, name),
            cargo.parse::<u64>().unwrap(),
            "{name} disagrees with Cargo.toml's version {}",
            env!("CARGO_PKG_VERSION")
        );
    }
    // The soname (build.rs) and the ABI number must move together.
    let build_rs =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("build.rs")).unwrap();
    let abi = macro_value(&header, "DMPC_ABI_VERSION");
    assert!(
        build_rs.contains(&format!("libdiffmpc.so.{abi}")),
        "build.rs's soname does not carry DMPC_ABI_VERSION = {abi}"
    );
    assert_eq!(diffmpc::ffi::dmpc_abi_version() as u64, abi);
    let version = unsafe { std::ffi::CStr::from_ptr(diffmpc::ffi::dmpc_version()) };
    assert_eq!(version.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
}
