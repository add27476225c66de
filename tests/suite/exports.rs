//! The shared library exports the C ABI and nothing else, under a soname that carries the ABI
//! number (SPEC §2): `nm -D --defined-only` and `readelf -d` on the library cargo just built.

use std::path::PathBuf;
use std::process::Command;

/// The cdylib `cargo test` built for this run: target/<profile>/deps/libdiffmpc.so, beside this
/// test's executable (cargo copies it up to target/<profile>/ only on `cargo build`).
fn library() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let lib = exe
        .parent()
        .expect("target/<profile>/deps")
        .join("libdiffmpc.so");
    assert!(lib.exists(), "{} was not built", lib.display());
    lib
}

fn tool(name: &str, args: &[&str]) -> String {
    let out = Command::new(name)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {name} (binutils): {e}"));
    assert!(
        out.status.success(),
        "{name} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn only_dmpc_symbols_are_exported() {
    let lib = library();
    let listing = tool("nm", &["-D", "--defined-only", lib.to_str().unwrap()]);
    let symbols: Vec<&str> = listing
        .lines()
        .filter_map(|l| l.split_whitespace().nth(2))
        .collect();
    let foreign: Vec<&&str> = symbols.iter().filter(|s| !s.starts_with("dmpc_")).collect();
    assert!(
        foreign.is_empty(),
        "exported symbols outside the C ABI: {foreign:?}"
    );
    // Every function the header declares is exported (and nothing the header lacks).
    let header =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/include/diffmpc.h")).unwrap();
    let mut declared: Vec<String> = header
        .lines()
        .filter(|l| {
            !l.starts_with(' ') && !l.starts_with('#') && l.contains("dmpc_") && l.contains('(')
        })
        .filter_map(|l| {
            let start = l.find("dmpc_")?;
            let end = start + l[start..].find('(')?;
            Some(l[start..end].to_string())
        })
        .collect();
    declared.sort();
    declared.dedup();
    let mut exported: Vec<String> = symbols.iter().map(|s| s.to_string()).collect();
    exported.sort();
    assert_eq!(
        exported, declared,
        "exported symbols and header declarations differ"
    );
}

#[test]
fn soname_carries_the_abi_version() {
    let lib = library();
    let dynamic = tool("readelf", &["-d", lib.to_str().unwrap()]);
    let soname = format!("[libdiffmpc.so.{}]", diffmpc::ffi::DMPC_ABI_VERSION);
    assert!(
        dynamic
            .lines()
            .any(|l| l.contains("SONAME") && l.contains(&soname)),
        "no SONAME {soname} in:\n{dynamic}"
    );
}
