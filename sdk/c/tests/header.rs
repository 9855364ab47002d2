//! The checked-in C header is what cbindgen generates from `src/lib.rs` now: a change of
//! the C API without the header fails here.

use std::path::Path;

#[test]
fn the_checked_in_c_header_is_generated_from_the_current_source() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).unwrap();
    let mut fresh = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(crate_dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen generates the header")
        .write(&mut fresh);
    let fresh = String::from_utf8(fresh).unwrap();
    let checked_in_path = crate_dir.join("../include/gantry_hil.h");
    let checked_in = std::fs::read_to_string(&checked_in_path).unwrap_or_default();
    if fresh != checked_in {
        let out = crate_dir.join("../../target/gantry_hil.h");
        std::fs::write(&out, &fresh).unwrap();
        panic!(
            "{} is stale; the header generated from sdk/c/src/lib.rs is in {}: copy it over",
            checked_in_path.display(),
            out.display()
        );
    }
}
