//! Finds libfreenect2 ≥ 0.2 through pkg-config (`freenect2.pc`) and compiles the C++ shim
//! against it.
//!
//! * `FREENECT2_PREFIX=/opt/freenect2`: a non-system install (its `lib/pkgconfig` is searched
//!   first); otherwise `PKG_CONFIG_PATH` and the system paths.
//! * The shim refuses, at compile time, a libfreenect2 built without C++11 threading: in that
//!   build `waitForNewFrame(frames, ms)` ignores its timeout and can block for hours.
//! * libfreenect2 installs no rpath, so its library directory is exported as
//!   `DEP_FREENECT2_LIBDIR` for the binaries' build scripts.
//! * `LIBFREENECT2_SYS_CHECK_ONLY=1`: for `cargo check`, `clippy` and `doc` on a machine
//!   without libfreenect2 (CI): nothing is probed, compiled or linked, so only the Rust side is
//!   checked. A build that links fails then, as it must.

use std::env;
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=shim/focusd_freenect2.cpp");
    println!("cargo:rerun-if-changed=shim/focusd_freenect2.h");
    println!("cargo:rerun-if-env-changed=FREENECT2_PREFIX");
    println!("cargo:rerun-if-env-changed=PKG_CONFIG_PATH");
    println!("cargo:rerun-if-env-changed=LIBFREENECT2_SYS_CHECK_ONLY");
    if env::var_os("LIBFREENECT2_SYS_CHECK_ONLY").is_some() {
        println!(
            "cargo:warning=LIBFREENECT2_SYS_CHECK_ONLY is set: the libfreenect2 shim is not \
             compiled and nothing is linked (check, clippy and doc only)"
        );
        return;
    }

    if let Some(prefix) = env::var_os("FREENECT2_PREFIX") {
        let prefix = PathBuf::from(prefix);
        let mut paths: Vec<PathBuf> = ["lib/pkgconfig", "lib64/pkgconfig"]
            .iter()
            .map(|p| prefix.join(p))
            .collect();
        if let Some(old) = env::var_os("PKG_CONFIG_PATH") {
            paths.extend(env::split_paths(&old));
        }
        let joined = env::join_paths(paths).expect("FREENECT2_PREFIX holds a path separator");
        // A build script runs single-threaded: this only steers the pkg-config probe below.
        env::set_var("PKG_CONFIG_PATH", joined);
    }

    let lib = match pkg_config::Config::new()
        .atleast_version("0.2")
        .cargo_metadata(true)
        .probe("freenect2")
    {
        Ok(lib) => lib,
        Err(e) => panic!(
            "\n\nlibfreenect2 ≥ 0.2 was not found through pkg-config (freenect2.pc): {e}\n\
             The `kinect2` feature needs libfreenect2 built with C++11 threading \
             (cmake -DENABLE_CXX11=ON) and installed. Point FREENECT2_PREFIX at its install \
             prefix (the directory holding lib/pkgconfig/freenect2.pc), or add that \
             pkgconfig directory to PKG_CONFIG_PATH. The README's \"Building with hardware \
             backends\" says how.\n\n"
        ),
    };

    let mut shim = cc::Build::new();
    shim.cpp(true)
        .std("c++11")
        .file("shim/focusd_freenect2.cpp")
        .warnings(true)
        .extra_warnings(true);
    for dir in &lib.include_paths {
        shim.include(dir);
    }
    shim.compile("focusd_freenect2_shim");

    if let Some(dir) = lib.link_paths.first() {
        println!("cargo:libdir={}", dir.display());
    }
}
