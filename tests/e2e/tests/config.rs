//! `focusd validate` on the real binary: the shipped config passes, and bad configs fail with
//! exit code 2 and a message that names the key and the fix.
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]

use std::process::Command;

use focusd_test_support::{bin, repo_root, TestEnv};

fn validate(text: &str, env: &TestEnv, n: usize) -> (Option<i32>, String) {
    let path = env.dir.join(format!("bad-{n}.toml"));
    std::fs::write(&path, text).unwrap();
    let out = Command::new(bin("focusd"))
        .arg("validate")
        .arg(&path)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_shipped_config_validates() {
    let out = Command::new(bin("focusd"))
        .arg("validate")
        .arg(repo_root().join("daemon/focusd.toml"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn bad_configs_are_refused_with_the_key_and_the_fix() {
    let env = TestEnv::new("config");
    let cases: &[(&str, &[&str])] = &[
        ("[sweep]\nslices = 0\n", &["sweep.slices", "1–64"]),
        ("[sweep]\nslices = 100\n", &["sweep.slices", "cap"]),
        (
            "[sweep]\nsetle-frames = 1\n",
            &["unknown field", "setle-frames"],
        ),
        ("[sweep]\ndirection = \"sideways\"\n", &["sideways", "up"]),
        ("[camera]\nbackend = \"usb\"\n", &["usb", "v4l2"]),
        ("[camera]\nfps = 0.0\n", &["camera.fps"]),
        ("[camera]\nwidth = 9000\n", &["camera.width", "16–8192"]),
        (
            "[camera]\npixel-format = \"H264\"\n",
            &["camera.pixel-format", "YUYV"],
        ),
        ("[camera]\nbuffers = 1\n", &["camera.buffers", "4–32"]),
        (
            "[publish]\nprefix = \"my robot\"\n",
            &["publish.prefix", "focusd"],
        ),
        (
            "[publish]\nmax-subscribers = 0\n",
            &["publish.max-subscribers"],
        ),
        (
            "[publish]\nstats-interval-ms = 5\n",
            &["publish.stats-interval-ms", "100"],
        ),
        ("[sim]\npreset = \"phone\"\n", &["sim.preset", "dslr"]),
        ("[dff]\nwindow-px = 8\n", &["dff.window-px", "odd"]),
        (
            "[depth-sensor]\nqueue-frames = 0\n",
            &["depth-sensor.queue-frames"],
        ),
        ("[kinect]\n", &["unknown field", "kinect"]),
        ("[sweep]\nslices = \"ten\"\n", &["slices", "invalid type"]),
        ("[sweep\nslices = 3\n", &["bad-17.toml"]),
        // Values that parse but that `run` would refuse, or that make no sense.
        (
            "[sweep]\nvalues = [10, 10, 20]\n",
            &["sweep.values", "twice"],
        ),
        (
            "[sweep]\nvalues = [0, 255]\n",
            &["sweep.values", "255", "[0, 250]"],
        ),
        (
            "[publish]\nipc-root = \"relative/dir\"\n",
            &["publish.ipc-root", "absolute"],
        ),
        (
            "[publish]\nipc-root = \"/etc/hostname\"\n",
            &["publish.ipc-root", "not a directory"],
        ),
        (
            "[sim]\nlens-settle-frames = 4294967295\n",
            &["sim.lens-settle-frames", "0–100"],
        ),
        (
            "[publish]\nstats-interval-ms = 9223372036854775807\n",
            &["publish.stats-interval-ms", "3600000"],
        ),
        (
            "[obstacles]\nmin-valid-fraction = 1.5\n",
            &["obstacles.min-valid-fraction", "use 0–1"],
        ),
        (
            "[camera.lens]\nfocal-length-mm = 4.0\ncontrol-min = 0\ncontrol-max = 250\n\
             sensor-distance-at-min-mm = 1e308\nsensor-distance-at-max-mm = 1e308\n",
            &["camera.lens.sensor-distance-at-min-mm", "1e308"],
        ),
    ];
    for (n, (text, needles)) in cases.iter().enumerate() {
        let (code, err) = validate(text, &env, n);
        assert_eq!(code, Some(2), "{text:?} must exit 2, got {code:?}: {err}");
        for needle in *needles {
            assert!(
                err.contains(needle),
                "{text:?}: {needle:?} missing from {err:?}"
            );
        }
        // `run` refuses the same file with the same check, before opening anything.
        assert_eq!(
            run_exit_code(&env.dir.join(format!("bad-{n}.toml")), &env),
            Some(2),
            "`focusd run` on {text:?}"
        );
    }

    // A missing file names the file.
    let out = Command::new(bin("focusd"))
        .args(["validate", "/nonexistent/focusd.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/focusd.toml"));
}

/// Newest modification time of the `.rs` and `Cargo.toml` files under `dir` that go into a
/// binary (tests, benches, examples and fuzz targets do not).
fn newest_source(dir: &std::path::Path) -> std::time::SystemTime {
    let mut newest = std::time::SystemTime::UNIX_EPOCH;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let t = if path.is_dir() {
            if path.file_name().is_some_and(|n| {
                ["tests", "benches", "examples", "fuzz", "target"]
                    .iter()
                    .any(|x| n == *x)
            }) {
                continue;
            }
            newest_source(&path)
        } else if path.extension().is_some_and(|e| e == "rs")
            || path.file_name().is_some_and(|n| n == "Cargo.toml")
        {
            std::fs::metadata(&path).unwrap().modified().unwrap()
        } else {
            continue;
        };
        newest = newest.max(t);
    }
    newest
}

#[test]
fn the_binaries_under_test_are_newer_than_their_sources() {
    // An end-to-end test must never run a daemon built before the last edit: `bin` rebuilds.
    let root = repo_root();
    let shared = ["crates/core", "crates/node", "shm-schema"];
    for (name, own) in [
        ("focusd", &["daemon", "devices/sim"][..]),
        ("focus-dff", &["consumers/focus-dff", "crates/dff"][..]),
        ("focusctl", &["tools/focusctl", "crates/record"][..]),
    ] {
        let built = std::fs::metadata(bin(name)).unwrap().modified().unwrap();
        let newest = shared
            .iter()
            .chain(own)
            .map(|d| newest_source(&root.join(d)))
            .max()
            .unwrap();
        assert!(
            built >= newest,
            "{name} is older than its sources: the test would run a stale binary"
        );
    }
}

#[test]
fn a_fatal_error_is_reported_once_with_its_exit_code() {
    let env = TestEnv::new("once");
    let path = env.dir.join("bad.toml");
    std::fs::write(&path, "[dff]\nwindow-px = 8\n").unwrap();
    let path = path.display().to_string();
    let cases: [(&str, &[&str], i32, &str); 3] = [
        // The daemon without the V4L2 backend (the default build), asked for a V4L2 camera.
        (
            "focusd",
            &["run", "--prefix", &env.prefix, "--camera", "v4l2"],
            3,
            "built without feature `v4l2`",
        ),
        // A consumer with a bad configuration.
        ("focus-dff", &["--config", &path], 2, "dff.window-px"),
        // A tool with nothing to talk to.
        (
            "focusctl",
            &["--prefix", &env.prefix, "dump", "--timeout", "0.5"],
            3,
            "no stack on prefix",
        ),
    ];
    for (name, args, code, needle) in cases {
        let out = Command::new(bin(name))
            .args(args)
            .env("FOCUSD_IPC_ROOT", &env.ipc_root)
            .output()
            .unwrap();
        // Once on stderr: once in the journal under systemd.
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{name}: {err}");
        assert_eq!(
            err.matches(needle).count(),
            1,
            "{name} reports it exactly once:\n{err}"
        );
    }
}

/// `focusd run --config path`'s exit code (it must end within 20 s).
fn run_exit_code(path: &std::path::Path, env: &TestEnv) -> Option<i32> {
    let mut run = Command::new(bin("focusd"))
        .arg("run")
        .arg("--config")
        .arg(path)
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        if let Some(s) = run.try_wait().unwrap() {
            return s.code();
        }
        if std::time::Instant::now() > deadline {
            let _ = run.kill();
            panic!(
                "`focusd run --config {}` did not end within 20 s",
                path.display()
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

#[test]
fn a_fifo_as_the_config_is_refused_at_once() {
    let env = TestEnv::new("fifo");
    // A FIFO as the config is refused at once instead of blocking forever.
    let fifo = env.dir.join("fifo.toml");
    rustix::fs::mknodat(
        rustix::fs::CWD,
        &fifo,
        rustix::fs::FileType::Fifo,
        rustix::fs::Mode::from_raw_mode(0o600),
        0,
    )
    .unwrap();
    let out = Command::new(bin("focusd"))
        .arg("validate")
        .arg(&fifo)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a regular file"));
}

#[test]
fn numbers_on_the_command_line_are_checked_not_panicked_on() {
    let env = TestEnv::new("numbers");
    let out_dir = env.dir.join("dump").display().to_string();
    let cases: &[(&str, &[&str], &str)] = &[
        ("focusctl", &["status", "--wait", "inf"], "--wait inf"),
        ("focusctl", &["status", "--wait", "nan"], "--wait NaN"),
        (
            "focusctl",
            &["dump", "--out", &out_dir, "--timeout", "inf"],
            "--timeout inf",
        ),
        (
            "focusctl",
            &["dump", "--out", &out_dir, "--timeout", "nan"],
            "--timeout NaN",
        ),
        (
            "focusctl",
            &["dump", "--out", &out_dir, "--timeout=-1"],
            "--timeout -1",
        ),
        (
            "focusctl",
            &["dump", "--out", &out_dir, "--timeout", "1e19"],
            "--timeout 1",
        ),
        ("focusctl", &["demo", "--seconds", "nan"], "--seconds NaN"),
        (
            "focus-dff",
            &["calibrate", "--timeout-s", "18446744073709551615"],
            "--timeout-s",
        ),
        (
            "focus-dff",
            &["calibrate-breathing", "--timeout-s", "18446744073709551615"],
            "--timeout-s",
        ),
        (
            "focus-dff",
            &["calibrate", "--inlier-threshold", "nan"],
            "--inlier-threshold",
        ),
        (
            "focus-dff",
            &["calibrate", "--focal-length-mm=-1"],
            "--focal-length-mm",
        ),
        (
            "focus-dff",
            &["calibrate", "--min-confidence", "1.5"],
            "--min-confidence 1.5",
        ),
    ];
    for (name, args, needle) in cases {
        let out = Command::new(bin(name))
            .args(*args)
            .env("FOCUSD_IPC_ROOT", &env.ipc_root)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name} {args:?}: {err}");
        assert!(err.contains(needle), "{name} {args:?}: {needle:?} in {err}");
        assert!(!err.contains("panicked"), "{name} {args:?}: {err}");
    }
}

#[test]
fn an_old_configuration_names_where_its_keys_moved() {
    let env = TestEnv::new("moved");
    let (code, err) = validate(
        "[dff.lens]\nfocal-length-mm = 3.7\ncontrol-min = 0\ncontrol-max = 250\n\
         sensor-distance-at-min-mm = 3.7\nsensor-distance-at-max-mm = 3.9\n",
        &env,
        0,
    );
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("`dff.lens`") && err.contains("`camera.lens`"),
        "{err}"
    );
}
