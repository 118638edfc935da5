//! Compiles the recorder's protobuf schemas (`proto/record/`) with prost, using the protoc
//! shipped in the `protoc-bin-vendored` crate so no machine needs a system protoc.
//!
//! Besides the Rust types it writes `record_descriptors.bin`, a FileDescriptorSet of every
//! file and its imports; the recorder embeds the part each message needs in its MCAP schema
//! records, which is what makes the recordings self-describing.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from("proto/record");
    let files = [
        "radiod/record/v1/record.proto",
        "foxglove/PoseInFrame.proto",
        "foxglove/FrameTransforms.proto",
        "foxglove/Log.proto",
    ]
    .map(|f| root.join(f));
    println!("cargo:rerun-if-changed=proto/record");

    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    let include = protoc_bin_vendored::include_path()?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);

    let mut config = prost_build::Config::new();
    config
        .protoc_executable(protoc)
        .file_descriptor_set_path(out.join("record_descriptors.bin"))
        .compile_protos(&files, &[root, include])?;
    Ok(())
}
