//! The backend against the kernel's real `vivid` driver: boots a stock Debian kernel under
//! qemu (`tests/vivid/run-vivid.sh` at the repository root), runs `focusd-vivid-check` in the
//! guest and asserts every result line it prints.
//!
//! The last check (`daemon`) runs the real `focusd` (feature `v4l2`) and `focusctl` binaries
//! from the same target directory in the guest: the harness copies one program and its
//! libraries, so they travel appended to a copy of the check program (debug info stripped),
//! with the libraries they link that the check program does not. Without them the check is
//! skipped with a message, or fails when `FOCUSD_REQUIRE_VIVID` is set (`.ci/vivid` builds them
//! first: `cargo build -p focusd --features v4l2 --bin focusd && cargo build -p focusctl`).
//!
//! Skipped (with a message) when qemu, busybox-static or the kernel cannot be had, unless
//! `FOCUSD_REQUIRE_VIVID` is set (CI sets it and installs them through `.ci/vivid`).

use std::collections::BTreeMap;
use std::io::Write as _;
use std::os::unix::fs::PermissionsExt as _;
use std::path::{Path, PathBuf};
use std::process::Command;

const REQUIRED: [&str; 10] = [
    "missing_control",
    "bad_format",
    "capture",
    "sweep",
    "sweep_settle",
    "drops",
    "buf_error",
    "fatal_error",
    "disconnect",
    "restore",
];

/// Where the guest unpacks `focusd` and `focusctl`.
const GUEST_BIN_DIR: &str = "/opt/focusd/bin";
/// Marks the end of a payload (see `src/bin/focusd-vivid-check/daemon.rs`).
const PAYLOAD_MAGIC: &[u8; 8] = b"FOCUSDPL";

/// Libraries `ldd` lists for `binary` (absolute paths, links resolved by the guest copy).
fn libraries(binary: &Path) -> Vec<PathBuf> {
    let out = Command::new("ldd").arg(binary).output().expect("ldd runs");
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .filter(|w| w.starts_with('/'))
        .map(PathBuf::from)
        .collect()
}

/// `binary` without debug info (`objcopy --strip-debug`), or as it is when objcopy is missing.
fn stripped(binary: &Path, dir: &Path) -> Vec<u8> {
    let dst = dir.join(binary.file_name().expect("a binary has a file name"));
    let ok = Command::new("objcopy")
        .arg("--strip-debug")
        .arg(binary)
        .arg(&dst)
        .status()
        .is_ok_and(|s| s.success());
    std::fs::read(if ok { &dst } else { binary }).expect("the binary is readable")
}

fn push_entry(payload: &mut Vec<u8>, guest_path: &str, mode: u32, bytes: &[u8]) {
    payload.extend_from_slice(
        &u32::try_from(guest_path.len())
            .expect("short paths")
            .to_le_bytes(),
    );
    payload.extend_from_slice(guest_path.as_bytes());
    payload.extend_from_slice(&mode.to_le_bytes());
    payload.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
    payload.extend_from_slice(bytes);
}

/// The check program with `focusd`, `focusctl` and their extra libraries appended, written to
/// `dir`; the reason when either binary is not built.
fn guest_with_daemon(check: &Path, dir: &Path) -> Result<PathBuf, String> {
    let target = check
        .parent()
        .expect("the check binary lies in the target directory");
    let bins = [target.join("focusd"), target.join("focusctl")];
    if let Some(missing) = bins.iter().find(|b| !b.exists()) {
        return Err(format!(
            "{} is not built (cargo build -p focusd --features v4l2 --bin focusd && cargo build -p focusctl)",
            missing.display()
        ));
    }
    std::fs::create_dir_all(dir).expect("the temp directory is writable");
    let mut payload = Vec::new();
    let check_libs = libraries(check);
    let mut extra_libs = Vec::new();
    for bin in &bins {
        let name = bin
            .file_name()
            .expect("a binary has a file name")
            .to_string_lossy();
        push_entry(
            &mut payload,
            &format!("{GUEST_BIN_DIR}/{name}"),
            0o755,
            &stripped(bin, dir),
        );
        for lib in libraries(bin) {
            if !check_libs.contains(&lib) && !extra_libs.contains(&lib) {
                extra_libs.push(lib);
            }
        }
    }
    for lib in &extra_libs {
        let bytes = std::fs::read(lib).expect("ldd lists readable libraries");
        push_entry(&mut payload, &lib.to_string_lossy(), 0o755, &bytes);
    }
    let mut guest = stripped(check, dir);
    let len = payload.len() as u64;
    guest.extend_from_slice(&payload);
    guest.extend_from_slice(&len.to_le_bytes());
    guest.extend_from_slice(PAYLOAD_MAGIC);
    let path = dir.join("focusd-vivid-check-with-daemon");
    std::fs::write(&path, &guest).expect("the temp directory is writable");
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755))
        .expect("the guest file is ours");
    Ok(path)
}

fn harness() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/vivid/run-vivid.sh")
}

/// `check name -> (ok, fields)` from the guest's `VIVID check=... ok=...` lines.
fn parse(log: &str) -> BTreeMap<String, (bool, BTreeMap<String, String>)> {
    let mut checks = BTreeMap::new();
    for line in log.lines() {
        let Some(rest) = line
            .find("VIVID check=")
            .map(|at| &line[at + "VIVID check=".len()..])
        else {
            continue;
        };
        let mut words = rest.split_whitespace();
        let name = words.next().unwrap_or_default().to_owned();
        let fields: BTreeMap<String, String> = words
            .filter_map(|w| w.split_once('='))
            .map(|(k, v)| (k.to_owned(), v.to_owned()))
            .collect();
        let ok = fields.get("ok").is_some_and(|v| v == "1");
        checks.insert(name, (ok, fields));
    }
    checks
}

#[test]
fn vivid_backend_checks_pass_in_the_guest() {
    let script = harness();
    let required = std::env::var_os("FOCUSD_REQUIRE_VIVID").is_some();
    let check = Command::new("bash")
        .arg(&script)
        .arg("--check")
        .output()
        .unwrap();
    if !check.status.success() {
        let why = String::from_utf8_lossy(&check.stderr);
        assert!(
            !required,
            "FOCUSD_REQUIRE_VIVID is set but the vivid harness cannot run: {why}"
        );
        // Written to the stderr handle directly: libtest captures `eprintln!`, and a skip
        // must be visible in a plain `cargo test`.
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED vivid_backend_checks_pass_in_the_guest: {}; set FOCUSD_REQUIRE_VIVID=1 to make this a failure (.ci/vivid installs what is missing)",
            why.trim()
        );
        return;
    }

    let check_bin = Path::new(env!("CARGO_BIN_EXE_focusd-vivid-check"));
    let dir = std::env::temp_dir().join(format!("focusd-vivid-guest-{}", std::process::id()));
    let mut guest = check_bin.to_owned();
    let mut guest_args = vec!["--fps", "10", "--settle", "0"];
    match guest_with_daemon(check_bin, &dir) {
        Ok(path) => {
            guest = path;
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
    let with_daemon = guest != check_bin;
    let out = Command::new("bash")
        .arg(&script)
        .arg(&guest)
        .args(&guest_args)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let log = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    for line in log.lines().filter(|l| l.contains("VIVID ")) {
        println!("{}", line.trim());
    }
    assert!(
        out.status.success(),
        "the harness failed ({}): {stderr}\n--- guest log ---\n{log}",
        out.status
    );

    let checks = parse(&log);
    let mut failed = Vec::new();
    let daemon = with_daemon.then_some("daemon");
    for name in REQUIRED.into_iter().chain(daemon) {
        match checks.get(name) {
            Some((true, _)) => {}
            Some((false, fields)) => failed.push(format!("{name} failed: {fields:?}")),
            None => failed.push(format!("{name} did not report")),
        }
    }
    assert!(
        failed.is_empty(),
        "vivid checks failed:\n{}\n--- guest log ---\n{log}",
        failed.join("\n")
    );
    assert!(
        log.lines().any(|l| l.trim() == "VIVID done ok=1"),
        "the guest did not finish cleanly:\n{log}"
    );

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

#[test]
fn result_lines_parse_into_checks() {
    let log = "junk\r\nVIVID check=drops ok=1 counted=7 missing=7\nVIVID check=sweep ok=0 efficiency=1.3\nVIVID done ok=0\n";
    let checks = parse(log);
    assert_eq!(checks.len(), 2);
    assert!(checks["drops"].0);
    assert_eq!(checks["drops"].1["counted"], "7");
    assert!(!checks["sweep"].0);
}
