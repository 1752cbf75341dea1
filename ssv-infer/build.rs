//! With the `onnx` feature: the ONNX protobuf messages (prost types) from the ONNX project's
//! `proto/onnx.proto3`, compiled by protox, a protobuf compiler written in Rust, so that building
//! needs no `protoc`.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=proto/onnx.proto3");
    #[cfg(feature = "onnx")]
    {
        let descriptors =
            protox::compile(["proto/onnx.proto3"], ["proto"]).expect("proto/onnx.proto3 compiles");
        prost_build::Config::new()
            // The schema's comments are not this crate's documentation (nor doctests).
            .disable_comments(["."])
            .compile_fds(descriptors)
            .expect("prost generates the ONNX types");
    }
}
