//! The protobuf types behind every recorded channel, and the self-describing schema data the
//! MCAP file carries for each.
//!
//! `build.rs` compiles `proto/record/` with prost and also writes one FileDescriptorSet of
//! every file plus its imports. For each message we embed only the file that defines it and
//! that file's imports (dependencies first), which is what MCAP readers and Foxglove expect in
//! a schema record of encoding `protobuf`.

use std::collections::HashSet;

use prost::Message as _;
use prost_types::{FileDescriptorProto, FileDescriptorSet};

/// The Foxglove well-known schemas (package `foxglove`), written from the published field
/// lists.
#[allow(missing_docs, clippy::all, clippy::pedantic, unreachable_pub)]
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// radiod's own schemas (package `radiod.record.v1`, `proto/record/radiod/record/v1/`).
#[allow(missing_docs, clippy::all, clippy::pedantic, unreachable_pub)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/radiod.record.v1.rs"));
}

/// Every file compiled by `build.rs`, with its imports.
const DESCRIPTORS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/record_descriptors.bin"));

/// The schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "protobuf";
/// The message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "protobuf";

/// One protobuf message type a channel carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SchemaKind {
    /// `foxglove.PoseInFrame`.
    PoseInFrame,
    /// `foxglove.FrameTransforms`.
    FrameTransforms,
    /// `foxglove.Log`.
    Log,
    /// `radiod.record.v1.Setpoint`.
    Setpoint,
    /// `radiod.record.v1.LogSample`.
    LogSample,
    /// `radiod.record.v1.ControllerChange`.
    ControllerChange,
    /// `radiod.record.v1.StateTransition`.
    StateTransition,
    /// `radiod.record.v1.RadioHealth`.
    RadioHealth,
    /// `radiod.record.v1.ComputationPacket`.
    ComputationPacket,
    /// `radiod.record.v1.Mark`.
    Mark,
    /// `radiod.record.v1.Battery`.
    Battery,
    /// `foxglove.SceneUpdate`, the Foxglove SDK's own (the geofence and the network).
    SceneUpdate,
}

impl SchemaKind {
    /// Every kind, for tests and for documentation tables.
    pub const ALL: [SchemaKind; 12] = [
        SchemaKind::PoseInFrame,
        SchemaKind::FrameTransforms,
        SchemaKind::Log,
        SchemaKind::Setpoint,
        SchemaKind::LogSample,
        SchemaKind::ControllerChange,
        SchemaKind::StateTransition,
        SchemaKind::RadioHealth,
        SchemaKind::ComputationPacket,
        SchemaKind::Mark,
        SchemaKind::Battery,
        SchemaKind::SceneUpdate,
    ];

    /// The fully qualified protobuf name: the MCAP schema name.
    pub const fn full_name(self) -> &'static str {
        match self {
            SchemaKind::PoseInFrame => "foxglove.PoseInFrame",
            SchemaKind::FrameTransforms => "foxglove.FrameTransforms",
            SchemaKind::Log => "foxglove.Log",
            SchemaKind::Setpoint => "radiod.record.v1.Setpoint",
            SchemaKind::LogSample => "radiod.record.v1.LogSample",
            SchemaKind::ControllerChange => "radiod.record.v1.ControllerChange",
            SchemaKind::StateTransition => "radiod.record.v1.StateTransition",
            SchemaKind::RadioHealth => "radiod.record.v1.RadioHealth",
            SchemaKind::ComputationPacket => "radiod.record.v1.ComputationPacket",
            SchemaKind::Mark => "radiod.record.v1.Mark",
            SchemaKind::Battery => "radiod.record.v1.Battery",
            SchemaKind::SceneUpdate => "foxglove.SceneUpdate",
        }
    }

    /// The schema record's data: an encoded FileDescriptorSet holding the file that defines
    /// this message and everything it imports, imports first. `foxglove.SceneUpdate`'s is
    /// the Foxglove SDK's (its message type encodes the scenes), the others are built from
    /// `proto/record/`.
    pub fn descriptor_set(self) -> Result<Vec<u8>, SchemaError> {
        if self == SchemaKind::SceneUpdate {
            return super::scene::scene_update_descriptor_set()
                .ok_or(SchemaError::Missing("foxglove.SceneUpdate"));
        }
        let all = FileDescriptorSet::decode(DESCRIPTORS).map_err(|_| SchemaError::Corrupt)?;
        let name = self.full_name();
        let defining = all
            .file
            .iter()
            .find(|f| {
                f.message_type.iter().any(|m| {
                    let qualified = format!("{}.{}", f.package(), m.name());
                    qualified == name
                })
            })
            .ok_or(SchemaError::Missing(name))?;
        let mut out = FileDescriptorSet::default();
        let mut seen = HashSet::new();
        push_with_imports(&all.file, defining, &mut seen, &mut out.file)?;
        Ok(out.encode_to_vec())
    }
}

/// Appends `file` after (recursively) its imports, each file once. The import graph of a
/// protoc output is acyclic, and `seen` keeps the walk linear in the number of files.
fn push_with_imports(
    all: &[FileDescriptorProto],
    file: &FileDescriptorProto,
    seen: &mut HashSet<String>,
    out: &mut Vec<FileDescriptorProto>,
) -> Result<(), SchemaError> {
    if !seen.insert(file.name().to_owned()) {
        return Ok(());
    }
    for dep in &file.dependency {
        let dep_file = all
            .iter()
            .find(|f| f.name() == dep)
            .ok_or(SchemaError::Missing("an imported file"))?;
        push_with_imports(all, dep_file, seen, out)?;
    }
    let mut file = file.clone();
    // prost-build asks protoc for source info (comments and spans); readers need none of it,
    // and it would triple every schema record.
    file.source_code_info = None;
    out.push(file);
    Ok(())
}

/// The compiled-in descriptors are not what `build.rs` should have produced: a build bug,
/// reported rather than panicked on.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SchemaError {
    /// The embedded FileDescriptorSet does not decode.
    #[error("the embedded protobuf descriptors do not decode")]
    Corrupt,
    /// A message or import is not in the embedded set.
    #[error("{0} is not in the embedded protobuf descriptors")]
    Missing(&'static str),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_has_a_self_contained_descriptor_set() {
        for kind in SchemaKind::ALL {
            let bytes = kind.descriptor_set().unwrap();
            let set = FileDescriptorSet::decode(bytes.as_slice()).unwrap();
            // Each file's imports come before it, and the set closes over its imports.
            let mut earlier = HashSet::new();
            for f in &set.file {
                for dep in &f.dependency {
                    assert!(earlier.contains(dep), "{kind:?}: {dep} after {}", f.name());
                }
                earlier.insert(f.name().to_owned());
            }
            let last = set.file.last().unwrap();
            let (pkg, msg) = kind.full_name().rsplit_once('.').unwrap();
            assert_eq!(last.package(), pkg);
            assert!(last.message_type.iter().any(|m| m.name() == msg));
        }
    }

    #[test]
    fn pose_schema_carries_foxglove_and_google_files() {
        let bytes = SchemaKind::PoseInFrame.descriptor_set().unwrap();
        let set = FileDescriptorSet::decode(bytes.as_slice()).unwrap();
        let names: Vec<_> = set.file.iter().map(|f| f.name().to_owned()).collect();
        for want in [
            "google/protobuf/timestamp.proto",
            "foxglove/Vector3.proto",
            "foxglove/Quaternion.proto",
            "foxglove/Pose.proto",
            "foxglove/PoseInFrame.proto",
        ] {
            assert!(
                names.iter().any(|n| n == want),
                "{want} missing in {names:?}"
            );
        }
        assert_eq!(
            names.last().map(String::as_str),
            Some("foxglove/PoseInFrame.proto")
        );
    }
}
