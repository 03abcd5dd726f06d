//! Links the Debian MuJoCo 2.2.2 shared library (`libmujoco-dev`). The
//! bindings themselves are committed in `src/ffi/bindings.rs`.
fn main() {
    println!("cargo:rustc-link-lib=mujoco");
    println!("cargo:rerun-if-changed=build.rs");
}
