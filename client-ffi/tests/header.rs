//! `include/srpo_client.h` is what cbindgen generates from the crate today: a stale header
//! fails here (and so in CI). `SRPO_BLESS=1` rewrites it.

use std::path::Path;

#[test]
fn the_committed_c_header_is_current() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml"))
        .unwrap_or_else(|e| panic!("cbindgen.toml: {e}"));
    let bindings = cbindgen::Builder::new()
        .with_crate(crate_dir)
        .with_config(config)
        .generate()
        .unwrap_or_else(|e| panic!("generating the header: {e}"));
    let mut generated = Vec::new();
    bindings.write(&mut generated);
    let header = crate_dir.join("../include/srpo_client.h");
    if std::env::var_os("SRPO_BLESS").is_some_and(|v| v == "1") {
        std::fs::write(&header, &generated).unwrap_or_else(|e| panic!("{}: {e}", header.display()));
        return;
    }
    let committed = std::fs::read(&header).unwrap_or_default();
    assert!(
        committed == generated,
        "{} is stale: regenerate it with `SRPO_BLESS=1 cargo test -p srpo-client-ffi --test header` and commit it",
        header.display()
    );
}
