//! Compiles the portable C99 firmware core (`firmware/core`) into the sim crate, so that the
//! firmware-in-the-loop ([`sim::firmware`]) runs exactly the code that flies.
//!
//! The flags are the core's own warning set minus `-Werror` (a newer host compiler's new
//! warning must not break the simulator build) plus `-fno-fast-math`: the core relies on IEEE
//! semantics (finiteness checks, bit-identical replays), whatever a CFLAGS environment adds.

use std::path::Path;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../firmware/core");
    let include = root.join("include");
    let src = root.join("src");
    let mut build = cc::Build::new();
    build
        .include(&include)
        .flag("-std=c99")
        .flag("-O2")
        .flag("-Wall")
        .flag("-Wextra")
        .flag("-Wdouble-promotion")
        .flag("-fno-fast-math")
        .warnings(true);

    let mut sources: Vec<_> = std::fs::read_dir(&src)
        .unwrap_or_else(|e| panic!("firmware sources at {}: {e}", src.display()))
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "c"))
        .collect();
    // A stable order keeps the archive (and so the link) reproducible.
    sources.sort();
    for s in &sources {
        println!("cargo:rerun-if-changed={}", s.display());
        build.file(s);
    }
    // Layout probes for the FFI size/offset tests (sizeof/offsetof of the structs mirrored in Rust).
    let probe = Path::new(env!("CARGO_MANIFEST_DIR")).join("csrc/rfw_layout.c");
    println!("cargo:rerun-if-changed={}", probe.display());
    build.file(&probe);
    println!("cargo:rerun-if-changed={}", src.display());
    let rfw = include.join("rfw");
    println!("cargo:rerun-if-changed={}", rfw.display());
    if let Ok(dir) = std::fs::read_dir(&rfw) {
        for h in dir.filter_map(Result::ok) {
            println!("cargo:rerun-if-changed={}", h.path().display());
        }
    }
    build.compile("rfw_core");
}
