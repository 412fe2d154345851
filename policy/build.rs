//! With the `onnx` feature: compiles the ONNX model format (`proto/onnx.proto`) with protox and
//! prost (no system protoc), for `boxpush export`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/onnx.proto");
    if std::env::var_os("CARGO_FEATURE_ONNX").is_none() {
        return Ok(());
    }
    let fds = protox::compile(["onnx.proto"], ["proto"])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
