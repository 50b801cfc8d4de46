//! Links the binaries and test binaries against the libmujoco that `deploy/setup` unpacked, with an
//! rpath so that they run without LD_LIBRARY_PATH.
use std::path::Path;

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
}
