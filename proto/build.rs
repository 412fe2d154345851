//! Compiles `boxpush/v1/boxpush.proto` with protox (pure Rust: no system protoc needed) and
//! writes the descriptor set used by gRPC server reflection.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let fds = protox::compile(["boxpush/v1/boxpush.proto"], ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("boxpush_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    // `prost::Name` on every message: the bounded decoder looks a message's schema up by name.
    let mut config = tonic_prost_build::Config::new();
    config.enable_type_names();
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        // prost's codec with a bulk path for trajectory chunks (src/codec.rs).
        .codec_path("crate::codec::BulkCodec")
        // One shared buffer per weights version: every watcher's message refers to it.
        .bytes(".boxpush.v1.Weights.safetensors")
        .compile_fds_with_config(fds, config)?;
    println!("cargo:rerun-if-changed=boxpush");
    Ok(())
}
