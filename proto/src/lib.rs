//! boxpush-proto: the `boxpush.v1` wire protocol.
//!
//! - [`pb`]: generated messages, clients and servers (tonic/prost), used only at the edges.
//! - [`codec`]: the gRPC codec, prost's with a bulk path for a chunk's float arrays.
//! - [`bounded`]: the pre-scan that refuses a message whose decoded form would be far larger
//!   than its wire form, before anything is allocated for it.
//! - [`convert`]: `TryFrom` both ways between wire messages and crate types, so generated types
//!   never leak into the simulator or the learner.
//! - [`FILE_DESCRIPTOR_SET`]: for gRPC server reflection.
//!
//! Message size limits are set here, in one place: a chunk of 32 envs × 64 steps on
//! `warehouse` is ≈ 2 MB, weights are ≈ 100 KB, so 64 MiB leaves room for large rollouts while
//! still bounding what one message can make the server allocate.

pub mod bounded;
pub mod codec;
pub mod convert;

/// Generated code.
#[allow(missing_docs, clippy::all, clippy::pedantic, clippy::unwrap_used)]
pub mod pb {
    tonic::include_proto!("boxpush.v1");
}

/// Protocol version spoken by this build; `Register` rejects any other.
pub const PROTOCOL_VERSION: u32 = 1;

/// Largest message a server or client decodes (bytes).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Encoded descriptor set of `boxpush.v1`, for reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/boxpush_descriptor.bin"));
