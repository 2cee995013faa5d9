//! Compiles the worker protocol with protox (a pure-Rust protobuf compiler, so no protoc is
//! needed) and generates the prost types and the tonic client and server.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=abs/v1/worker.proto");
    let descriptors = protox::compile(["abs/v1/worker.proto"], ["."])?;
    tonic_prost_build::configure().compile_fds(descriptors)?;
    Ok(())
}
