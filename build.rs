//! 1. Links the binaries and test binaries against the libmujoco that `deploy/setup` unpacked, with
//!    an rpath so that they run without LD_LIBRARY_PATH.
//! 2. Compiles the wire schema in proto/ with protox (pure Rust, no system protoc) into prost types,
//!    and writes its FileDescriptorSet (for MCAP recordings).
use std::path::Path;

const PROTO_FILES: [&str; 6] = [
    "proto/hobble/v1/common.proto",
    "proto/hobble/v1/fault.proto",
    "proto/hobble/v1/model.proto",
    "proto/hobble/v1/reward.proto",
    "proto/hobble/v1/robot.proto",
    "proto/hobble/v1/stats.proto",
];

fn main() {
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        if !Path::new(&dir).join("libmujoco.so").exists() {
            panic!(
                "libmujoco.so not found in {dir}: run `deploy/setup` first \
                 (it unpacks MuJoCo 3.17.0 from the PyPI wheel into third_party/)"
            );
        }
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }

    for file in PROTO_FILES {
        println!("cargo::rerun-if-changed={file}");
    }
    let descriptors = protox::compile(PROTO_FILES, ["proto"])
        .unwrap_or_else(|e| panic!("proto/ does not compile: {e}"));
    // The schemas themselves, for MCAP recordings (`hobble record`): a reader decodes every
    // message from the file alone.
    let out_dir = std::env::var("OUT_DIR").expect("cargo sets OUT_DIR");
    std::fs::write(
        Path::new(&out_dir).join("hobble.v1.fds"),
        prost::Message::encode_to_vec(&descriptors),
    )
    .unwrap_or_else(|e| panic!("writing the file descriptor set: {e}"));
    prost_build::Config::new()
        .compile_fds(descriptors)
        .unwrap_or_else(|e| panic!("generating Rust types from proto/ failed: {e}"));
}
