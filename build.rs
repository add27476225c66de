//! Link arguments for the C shared library: the soname carries the ABI major version
//! (`libdiffmpc.so.0`, SPEC §2) and a version script keeps every symbol but `dmpc_*` local.

fn main() {
    println!("cargo:rerun-if-changed=src/ffi/exports.map");
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if os == "linux" {
        let manifest = std::env::var("CARGO_MANIFEST_DIR").expect("set by cargo");
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libdiffmpc.so.0");
        println!("cargo:rustc-cdylib-link-arg=-Wl,--version-script={manifest}/src/ffi/exports.map");
    }
}
