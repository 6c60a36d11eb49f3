//! What the host tests of the guest programs share: the harness, stripped binaries for the
//! initramfs, and the guest's result lines.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// `binary` without debug info (`objcopy --strip-debug`) in `dir`, or `binary` itself when
/// objcopy is missing or fails: debug builds are large and the initramfs is packed every run.
pub fn stripped(binary: &Path, dir: &Path) -> PathBuf {
    let dst = dir.join(binary.file_name().expect("a binary has a file name"));
    let ok = Command::new("objcopy")
        .arg("--strip-debug")
        .arg(binary)
        .arg(&dst)
        .status()
        .is_ok_and(|s| s.success());
    if ok {
        dst
    } else {
        binary.to_owned()
    }
}

/// `run-vivid.sh --check` with `modules` (`FOCUSD_GUEST_MODULES`): why the harness cannot
/// run, if it cannot.
pub fn harness_missing(modules: &str) -> Option<String> {
    let check = Command::new("bash")
        .arg(harness())
        .arg("--check")
        .env("FOCUSD_GUEST_MODULES", modules)
        .output()
        .expect("bash runs the harness");
    (!check.status.success()).then(|| String::from_utf8_lossy(&check.stderr).trim().to_owned())
}

/// `tests/vivid/run-vivid.sh`.
pub fn harness() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../run-vivid.sh")
}

/// `check name -> (ok, fields)` from the guest's `VIVID check=... ok=...` lines.
pub fn parse(log: &str) -> Checks {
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

/// `check name -> (ok, fields)`.
pub type Checks = BTreeMap<String, (bool, BTreeMap<String, String>)>;

/// Runs the harness command `cmd` (then removes `scratch`), echoes the guest's result lines,
/// and asserts that the harness succeeded, every check in `required` passed and the guest
/// finished cleanly; the checks.
pub fn run_guest(mut cmd: Command, scratch: &Path, required: &[&str], what: &str) -> Checks {
    let out = cmd.output().expect("bash runs the harness");
    let _ = std::fs::remove_dir_all(scratch);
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
    let failed = failures(&checks, required);
    assert!(
        failed.is_empty(),
        "{what} checks failed:\n{}\n--- guest log ---\n{log}",
        failed.join("\n")
    );
    assert!(
        log.lines().any(|l| l.trim() == "VIVID done ok=1"),
        "the guest did not finish cleanly:\n{log}"
    );
    checks
}

/// A message for each of `required` that failed or did not report.
fn failures(checks: &Checks, required: &[&str]) -> Vec<String> {
    let mut failed = Vec::new();
    for name in required {
        match checks.get(*name) {
            Some((true, _)) => {}
            Some((false, fields)) => failed.push(format!("{name} failed: {fields:?}")),
            None => failed.push(format!("{name} did not report")),
        }
    }
    failed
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
