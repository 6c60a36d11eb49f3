//! The backend against the kernel's real `vivid` driver: boots a stock Debian kernel under
//! qemu (`tests/vivid/run-vivid.sh` at the repository root), runs `focusd-vivid-check` in the
//! guest and asserts every result line it prints.
//!
//! Skipped (with a message) when qemu, busybox-static or the kernel cannot be had, unless
//! `FOCUSD_REQUIRE_VIVID` is set (CI sets it and installs them through `.ci/vivid`).

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::PathBuf;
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

    let guest = env!("CARGO_BIN_EXE_focusd-vivid-check");
    let out = Command::new("bash")
        .arg(&script)
        .arg(guest)
        .args(["--fps", "10", "--settle", "0"])
        .output()
        .unwrap();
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
    for name in REQUIRED {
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
