//! libfreenect2 installs no rpath: this crate's test binaries get one to the library directory
//! `libfreenect2-sys` found (`DEP_FREENECT2_LIBDIR`).

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_FREENECT2_LIBDIR");
    if let Some(dir) = std::env::var_os("DEP_FREENECT2_LIBDIR") {
        let dir = std::path::PathBuf::from(dir);
        println!("cargo:rustc-link-arg-tests=-Wl,-rpath,{}", dir.display());
    }
}
