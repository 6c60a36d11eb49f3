//! The backend against the kernel's real `vivid` driver: boots a stock Debian kernel under
//! qemu (`tests/vivid/run-vivid.sh`), runs `focusd-vivid-check` in the
//! guest and asserts every result line it prints.
//!
//! The last check (`daemon`) runs the real `focusd` (feature `v4l2`) and `focusctl` binaries
//! in the guest, built fresh by this test: copies without debug info go to the harness in
//! `FOCUSD_VIVID_EXTRA_BINS`, which puts them (and their libraries) in `/opt/focusd/bin`, and
//! the guest program gets `--daemon /opt/focusd/bin`. When they cannot be built the check is
//! skipped with a message, or fails when `FOCUSD_REQUIRE_VIVID` is set.
//!
//! Skipped (with a message) when qemu, busybox-static or the kernel cannot be had, unless
//! `FOCUSD_REQUIRE_VIVID` is set (CI sets it and installs them through `.ci/vivid`).

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

use common::{harness, harness_missing, run_guest, stripped};

const REQUIRED: [&str; 11] = [
    "missing_control",
    "bad_format",
    "capture",
    "sweep",
    "sweep_settle",
    "drops",
    "buf_error",
    "fatal_error",
    "disconnect",
    "conformance",
    "restore",
];

/// Where the harness puts the executables named in `FOCUSD_VIVID_EXTRA_BINS`.
const GUEST_BIN_DIR: &str = "/opt/focusd/bin";

/// The guest program and the value of `FOCUSD_VIVID_EXTRA_BINS` (stripped `focusd` and
/// `focusctl`, freshly built, `focusd` with the V4L2 backend), written to `dir`; the reason
/// when they cannot be built.
fn daemon_bins(check: &Path, dir: &Path) -> Result<(PathBuf, String), String> {
    let target = focusd_test_support::build_bins(&[
        "-p",
        "focusd",
        "--features",
        "focusd/v4l2",
        "-p",
        "focusctl",
    ])?;
    let bins = [target.join("focusd"), target.join("focusctl")];
    // The version line names the backends the binary has.
    let version = Command::new(&bins[0])
        .arg("--version")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_default();
    if !version.contains("v4l2") {
        return Err(format!(
            "{} was built without feature `v4l2` (its --version says {:?}); cargo build -p focusd --features v4l2 --bin focusd",
            bins[0].display(),
            version.trim()
        ));
    }
    std::fs::create_dir_all(dir).expect("the temp directory is writable");
    let extra: Vec<String> = bins
        .iter()
        .map(|b| stripped(b, dir).to_string_lossy().into_owned())
        .collect();
    assert!(
        extra.iter().all(|p| !p.contains(char::is_whitespace)),
        "FOCUSD_VIVID_EXTRA_BINS is split at spaces: {extra:?}"
    );
    Ok((stripped(check, dir), extra.join(" ")))
}

#[test]
fn vivid_backend_checks_pass_in_the_guest() {
    let script = harness();
    let required = std::env::var_os("FOCUSD_REQUIRE_VIVID").is_some();
    if let Some(why) = harness_missing("vivid") {
        assert!(
            !required,
            "FOCUSD_REQUIRE_VIVID is set but the vivid harness cannot run: {why}"
        );
        // Written to the stderr handle directly: libtest captures `eprintln!`, and a skip
        // must be visible in a plain `cargo test`.
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED vivid_backend_checks_pass_in_the_guest: {why}; set FOCUSD_REQUIRE_VIVID=1 to make this a failure (.ci/vivid installs what is missing)"
        );
        return;
    }

    let check_bin = Path::new(env!("CARGO_BIN_EXE_focusd-vivid-check"));
    let dir = std::env::temp_dir().join(format!("focusd-vivid-guest-{}", std::process::id()));
    let mut guest = check_bin.to_owned();
    let mut extra_bins = String::new();
    let mut guest_args = vec!["--fps", "10", "--settle", "0"];
    match daemon_bins(check_bin, &dir) {
        Ok((check_stripped, bins)) => {
            guest = check_stripped;
            extra_bins = bins;
            guest_args.extend(["--daemon", GUEST_BIN_DIR]);
        }
        Err(why) => {
            assert!(!required, "FOCUSD_REQUIRE_VIVID is set but {why}");
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED the daemon check of vivid_backend_checks_pass_in_the_guest: {why}"
            );
        }
    }
    let with_daemon = !extra_bins.is_empty();
    let mut cmd = Command::new("bash");
    cmd.arg(&script)
        .arg(&guest)
        .args(&guest_args)
        .env("FOCUSD_VIVID_EXTRA_BINS", &extra_bins);
    let daemon = with_daemon.then_some("daemon");
    let required: Vec<&str> = REQUIRED.into_iter().chain(daemon).collect();
    let checks = run_guest(cmd, &dir, &required, "vivid");

    // Exact drop accounting: the backend's sum equals the gaps in the sequence numbers.
    let drops = &checks["drops"].1;
    assert_eq!(drops["counted"], drops["missing"]);
    for name in ["sweep", "sweep_settle"] {
        let fields = &checks[name].1;
        println!(
            "sweep efficiency ({name}, settle {}): {} (period {} ms, ideal {} ms)",
            fields["settle"], fields["efficiency"], fields["period_ms"], fields["ideal_ms"]
        );
    }
    if with_daemon {
        let fields = &checks["daemon"].1;
        println!(
            "focusd on vivid: {} stacks, sweep efficiency {} (period {} s), frames dropped {}, exit code {}",
            fields["stacks_published"],
            fields["sweep_efficiency"],
            fields["sweep_period_s"],
            fields["frames_dropped"],
            fields["exit_code"]
        );
    }
}
