//! The emulated UVC camera through the kernel's own `uvcvideo`: boots the stock Debian kernel
//! under qemu with `vhci-hcd` and `uvcvideo` (`tests/vivid/run-vivid.sh`,
//! `FOCUSD_GUEST_MODULES=uvc`), runs `focusd-uvc-check` in the guest and asserts every result
//! line it prints.
//!
//! The guest gets, in `/opt/focusd/bin` (`FOCUSD_VIVID_EXTRA_BINS`), freshly built copies
//! without debug info of `focusd-uvc-camera` (the camera), `focusd` (feature `v4l2`),
//! `focusctl` and `focus-dff`, and the host's `udevadm` (the real `systemd-udevd` applying the shipped rules).
//! `FOCUSD_UVC_RUN_S` (default 120) is how long the daemon runs before its drops are read.
//!
//! Skipped (with a message) when qemu, busybox-static, the kernel or one of its modules
//! cannot be had, unless `FOCUSD_REQUIRE_UVC` is set (CI sets it and installs them through
//! `.ci/vivid`); `udevadm` missing skips only the `daemon` check, or fails under the same
//! variable.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

use common::{harness, harness_missing, run_guest, stripped};

const REQUIRED: [&str; 6] = [
    "enumerate",
    "sweep",
    "sharpest_depth",
    "mjpeg",
    "unplug",
    "stale_race",
];
const GUEST_BIN_DIR: &str = "/opt/focusd/bin";

fn skip(required: bool, why: &str) {
    assert!(!required, "FOCUSD_REQUIRE_UVC is set but {why}");
    // Written to the stderr handle directly: libtest captures `eprintln!`, and a skip must be
    // visible in a plain `cargo test`.
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED uvc_camera_checks_pass_in_the_guest: {why}; set FOCUSD_REQUIRE_UVC=1 to make this a failure (.ci/vivid installs what is missing)"
    );
}

fn udevadm() -> Option<PathBuf> {
    ["/usr/bin/udevadm", "/bin/udevadm"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file())
}

/// Puts the host's `udevadm` among the guest's binaries and the distribution's
/// `50-udev-default.rules` (it imports the USB properties the shipped rules match on)
/// among its files; whether the `daemon` check can run.
fn add_udevadm(extra: &mut Vec<String>, files: &mut Vec<String>, required: bool) -> bool {
    if let Some(u) = udevadm() {
        extra.push(u.to_string_lossy().into_owned());
        let default_rules = ["/usr/lib/udev/rules.d", "/lib/udev/rules.d"]
            .iter()
            .map(|d| PathBuf::from(d).join("50-udev-default.rules"))
            .find(|p| p.is_file());
        assert!(
            default_rules.is_some() || !required,
            "FOCUSD_REQUIRE_UVC is set but 50-udev-default.rules is missing (apt-get install udev)"
        );
        files.extend(default_rules.map(|p| p.to_string_lossy().into_owned()));
        return true;
    }
    assert!(
        !required,
        "FOCUSD_REQUIRE_UVC is set but udevadm is missing (apt-get install udev)"
    );
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED the daemon check of uvc_camera_checks_pass_in_the_guest: no udevadm (apt-get install udev)"
    );
    false
}

/// The figures the table needs, one line each.
fn print_measurements(checks: &common::Checks, with_daemon: bool) {
    let sweep = &checks["sweep"].1;
    println!(
        "emulated C920: sweep efficiency {} (settle {}; {} stale frames in the timed sweep), control transfer {} ms, control → fresh frame {} ms",
        sweep["efficiency"], sweep["settle"], sweep["stale_frames_in_timed_sweep"], sweep["control_ms"], sweep["control_to_fresh_frame_ms"]
    );
    let race = &checks["stale_race"].1;
    println!(
        "stale-frame race (settle 0): {} of {} slices wrong by the driver's stamp, {} by the backend",
        race["wrong_by_driver_stamp"], race["slices"], race["wrong_by_backend"]
    );
    let sharpest = &checks["sharpest_depth"].1;
    println!(
        "sharpest slice against exact depth (sweep {}): {} of the judged pixels agree through USB, {} on the simulator's noise-free renderings",
        sharpest["values"], sharpest["exact"], sharpest["noise_free_exact"]
    );
    if with_daemon {
        let d = &checks["daemon"].1;
        println!(
            "bring-up lens step: median in-focus distance error {} of the fitted lens ({})",
            d["lens_error"], d["lens_fit"]
        );
        println!(
            "focusd on the emulated C920 for {} s: {} stacks, frames dropped {}, stacks dropped {}, efficiency {}, calibrated settle {}",
            d["window_s"],
            d["stacks_in_window"],
            d["frames_dropped_in_window"],
            d["stacks_dropped_in_window"],
            d["sweep_efficiency"],
            d["calibrated_settle"]
        );
    }
}

#[test]
fn uvc_camera_checks_pass_in_the_guest() {
    let script = harness();
    let required = std::env::var_os("FOCUSD_REQUIRE_UVC").is_some();
    if let Some(why) = harness_missing("uvc") {
        skip(required, &why);
        return;
    }
    let target = match focusd_test_support::build_bins(&[
        "-p",
        "focusd-uvc-camera",
        "-p",
        "focusd",
        "--features",
        "focusd/v4l2",
        "-p",
        "focusctl",
        "-p",
        "focus-dff",
    ]) {
        Ok(t) => t,
        Err(why) => {
            skip(required, &why);
            return;
        }
    };
    let dir = std::env::temp_dir().join(format!("focusd-uvc-guest-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut extra: Vec<String> = ["focusd-uvc-camera", "focusd", "focusctl", "focus-dff"]
        .iter()
        .map(|b| {
            stripped(&target.join(b), &dir)
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    let mut files = Vec::new();
    let with_daemon = add_udevadm(&mut extra, &mut files, required);
    let guest = stripped(Path::new(env!("CARGO_BIN_EXE_focusd-uvc-check")), &dir);
    let run_s = std::env::var("FOCUSD_UVC_RUN_S").unwrap_or_else(|_| "120".into());
    let mut cmd = Command::new("bash");
    cmd.arg(&script)
        .arg(&guest)
        .args(["--bin", GUEST_BIN_DIR, "--run-s", &run_s])
        .env("FOCUSD_GUEST_MODULES", "uvc")
        .env("FOCUSD_VIVID_EXTRA_BINS", extra.join(" "))
        .env("FOCUSD_VIVID_EXTRA_FILES", files.join(" "))
        // Room for a busy host: the daemon check's lens step alone may take 8 minutes then.
        .env("QEMU_TIMEOUT", "1500");
    let daemon = with_daemon.then_some("daemon");
    let wanted: Vec<&str> = REQUIRED.into_iter().chain(daemon).collect();
    let checks = run_guest(cmd, &dir, &wanted, "UVC");
    print_measurements(&checks, with_daemon);
}
