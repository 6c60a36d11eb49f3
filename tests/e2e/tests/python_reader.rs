//! The Python reader (`python -m focusd.reader`, from `python/`; `PyPI` `iceoryx2==0.10.0`)
//! receives stacks from the real daemon in another process: header fields as configured, a CRC-32 it
//! computes over the shared-memory payload that equals both the header's and the one the
//! daemon logged, and numpy arrays that are views of shared memory rather than copies.
//!
//! The interpreter is `$FOCUSD_PYTHON` ([`python_interpreter`]). Without a usable one the test
//! prints a SKIP line, unless `FOCUSD_REQUIRE_PYTHON=1` (CI), where it fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use focusd_shm_schema::{FLAG_CHECKSUM, FLAG_DEPTH, FLAG_GROUND_TRUTH};
use focusd_test_support::{python_interpreter, repo_root, Proc, TestEnv};

const STACKS: usize = 3;

/// The interpreter to use, or `None` (after printing why) when the test should be skipped.
fn python() -> Option<PathBuf> {
    python_interpreter("python_reader", "iceoryx2, numpy")
}

/// The raw text of `key`'s value in one line of the reader's `json.dumps` output (a flat
/// object whose values are numbers, strings, booleans, null or lists of numbers).
fn field<'a>(line: &'a str, key: &str) -> &'a str {
    let needle = format!("\"{key}\": ");
    let start = line
        .find(&needle)
        .unwrap_or_else(|| panic!("no {key:?} in {line}"))
        + needle.len();
    let rest = &line[start..];
    let end = if rest.starts_with('[') {
        rest.find(']').expect("closed list") + 1
    } else {
        rest.find([',', '}']).expect("value ends")
    };
    &rest[..end]
}

fn number(line: &str, key: &str) -> u64 {
    field(line, key)
        .parse()
        .unwrap_or_else(|e| panic!("{key} is not a number in {line}: {e}"))
}

fn string<'a>(line: &'a str, key: &str) -> &'a str {
    let v = field(line, key);
    v.strip_prefix('"')
        .and_then(|v| v.strip_suffix('"'))
        .unwrap_or_else(|| panic!("{key} is not a string in {line}"))
}

fn numbers(line: &str, key: &str) -> Vec<i64> {
    let v = field(line, key);
    let inner = v
        .strip_prefix('[')
        .and_then(|v| v.strip_suffix(']'))
        .unwrap_or_else(|| panic!("{key} is not a list in {line}"));
    inner
        .split(',')
        .map(|x| {
            x.trim()
                .parse()
                .unwrap_or_else(|e| panic!("{key}: {x:?}: {e}"))
        })
        .collect()
}

/// Runs the reader for [`STACKS`] stacks against `env`'s daemon; its JSON lines.
fn run_reader(env: &TestEnv, python: &Path, daemon: &Proc) -> Vec<String> {
    let package = repo_root().join("python");
    let out_path = env.dir.join("reader.jsonl");
    let log = env.dir.join("reader.log");
    let count = STACKS.to_string();
    let child = Command::new(python)
        .args(["-m", "focusd.reader"])
        .env("PYTHONPATH", &package)
        .args([
            "--prefix",
            &env.prefix,
            "--count",
            &count,
            "--timeout",
            "60",
            "--json",
        ])
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).expect("create reader.jsonl"))
        .stderr(std::fs::File::create(&log).expect("create reader.log"))
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", python.display()));
    let mut reader = Proc { child, log };
    let status = reader
        .wait_timeout(Duration::from_secs(90))
        .unwrap_or_else(|| panic!("the reader did not finish:\n{}", reader.log_text()));
    let output = std::fs::read_to_string(&out_path).expect("read reader.jsonl");
    let stderr = reader.log_text();
    assert!(
        status.success(),
        "reader failed ({status}):\n{stderr}\nstdout:\n{output}\ndaemon:\n{}",
        daemon.log_text()
    );
    assert!(
        stderr.contains("\"malformed\": 0"),
        "the reader reports no malformed stacks:\n{stderr}"
    );
    let lines: Vec<String> = output
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(str::to_owned)
        .collect();
    assert_eq!(lines.len(), STACKS, "one JSON line per stack:\n{output}");
    lines
}

/// Checks one JSON line of the reader against the daemon's configuration and log; its sequence.
fn check_record(line: &str, daemon: &mut Proc) -> u64 {
    println!("python reader: {line}");
    let seq = number(line, "sequence");
    assert_eq!(number(line, "slice_count"), 5);
    assert_eq!((number(line, "width"), number(line, "height")), (160, 120));
    assert_eq!(string(line, "pixel_format"), "RGB3");
    let flags = number(line, "flags");
    for (flag, what) in [
        (FLAG_GROUND_TRUTH, "ground truth"),
        (FLAG_DEPTH, "depth"),
        (FLAG_CHECKSUM, "checksum"),
    ] {
        assert_ne!(u64::from(flag) & flags, 0, "{what} flag in {flags:#x}");
    }
    assert_eq!(numbers(line, "slices_shape"), [5, 120, 160, 3]);
    assert_eq!(numbers(line, "ground_truth_shape"), [120, 160]);
    assert_eq!(numbers(line, "depth_shape").len(), 2, "depth block present");

    let focus = numbers(line, "focus_requested");
    assert_eq!(focus.len(), 5);
    assert!(
        focus.windows(2).all(|w| w[1] > w[0]),
        "increasing focus {focus:?}"
    );
    assert_eq!(
        numbers(line, "focus_readback"),
        focus,
        "sim reads back what was set"
    );
    let ts = numbers(line, "timestamps_nanos");
    assert!(
        ts.windows(2).all(|w| w[1] > w[0]),
        "monotonic timestamps {ts:?}"
    );

    let crc = string(line, "crc32");
    assert_eq!(crc.len(), 8);
    assert_eq!(
        crc,
        string(line, "payload_crc32"),
        "python CRC = header CRC"
    );
    // The daemon logs after the send, so the reader may be ahead of the log.
    daemon.wait_for_log(
        &format!("published stack sequence={seq} crc32=\"{crc}\""),
        Duration::from_secs(10),
    );
    assert_eq!(
        field(line, "zero_copy"),
        "true",
        "numpy views of shared memory"
    );
    seq
}

#[test]
fn python_reader_receives_stacks_zero_copy_with_the_daemons_checksum() {
    let Some(python) = python() else {
        return;
    };
    let env = TestEnv::new("py");
    let mut daemon = env.spawn_daemon(
        "focusd",
        &[
            "--checksum",
            "true",
            "--slices",
            "5",
            "--size",
            "160x120",
            "--depth-sensor",
            "sim",
        ],
    );
    let lines = run_reader(&env, &python, &daemon);
    let sequences: Vec<u64> = lines.iter().map(|l| check_record(l, &mut daemon)).collect();
    assert!(sequences.windows(2).all(|w| w[1] > w[0]), "{sequences:?}");

    daemon.terminate_cleanly(Duration::from_secs(10));
}
