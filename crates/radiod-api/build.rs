//! Generates the radiod.v1 types and tonic services from `proto/` into OUT_DIR, plus the
//! encoded file descriptor set that server reflection serves.
//!
//! protoc comes from `protoc-bin-vendored`, never from PATH, so a fresh machine builds without
//! a system protoc and every machine generates from the same protoc version.

use std::error::Error;
use std::path::{Path, PathBuf};

fn main() -> Result<(), Box<dyn Error>> {
    let manifest_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let proto_root = manifest_dir.join("../../proto");
    let proto_dir = proto_root.join("radiod/v1");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);

    // Every file in the package, sorted so that the descriptor set's order (and so its bytes)
    // does not depend on the file system's directory order.
    let mut protos = Vec::new();
    for entry in std::fs::read_dir(&proto_dir)? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "proto") {
            protos.push(path);
        }
    }
    protos.sort();
    if protos.is_empty() {
        return Err(format!("no .proto files in {}", proto_dir.display()).into());
    }

    println!("cargo:rerun-if-changed={}", proto_dir.display());
    for p in &protos {
        println!("cargo:rerun-if-changed={}", p.display());
    }

    let mut config = tonic_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);

    let wkt_include = protoc_bin_vendored::include_path()?;
    let includes: [&Path; 2] = [&proto_root, &wkt_include];
    tonic_build::configure()
        .file_descriptor_set_path(out_dir.join("radiod_v1_descriptor.bin"))
        .compile_protos_with_config(config, &protos, &includes)?;
    Ok(())
}
