//! Compiles the .proto files with protox (pure Rust), so no system protoc is needed, and
//! keeps the descriptor set for gRPC reflection.
use std::{env, path::PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // facestream's own API, and the Audio2Face-3D interface it also serves.
    let protos = [
        "proto/facestream/v1/facestream.proto",
        "proto/nvidia_audio2face_3d/audio2face.proto",
    ];
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(protos, ["proto"])?;
    let out = PathBuf::from(env::var("OUT_DIR")?);
    std::fs::write(
        out.join("facestream_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
