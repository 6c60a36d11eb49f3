//! With feature `kinect2`: libfreenect2 installs no rpath, so the binaries get one to the
//! library directory `libfreenect2-sys` found (`DEP_FREENECT2_LIBDIR`), and run without
//! `LD_LIBRARY_PATH` from a non-system prefix. Without the feature this does nothing.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_FREENECT2_LIBDIR");
    if std::env::var_os("CARGO_FEATURE_KINECT2").is_none() {
        return;
    }
    if let Some(dir) = std::env::var_os("DEP_FREENECT2_LIBDIR") {
        let dir = std::path::PathBuf::from(dir);
        println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{}", dir.display());
    }
}
