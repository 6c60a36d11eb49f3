//! The fault and bad-input battery, run against the real binaries as separate processes: a
//! full or tiny `/dev/shm` (a tmpfs of its own in a private mount namespace), a second local
//! user (uid 65534 via `setpriv`), files planted in shared directories, a rogue peer process
//! that publishes odd stacks or services of the wrong type.
//!
//! Tests marked "privileged" need root and `unshare -m`; without them they say so and pass,
//! unless `FOCUSD_REQUIRE_PRIVILEGED=1` (set by `.ci/test`) makes that a failure.
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use focusd_test_support::{bin, forget_root, TestEnv};

/// The second local user of the privileged tests.
const NOBODY: u32 = 65534;

/// Whether this test may use root and mount namespaces.
fn privileged(test: &str) -> bool {
    let root = rustix::process::geteuid().is_root();
    let ns = root
        && Command::new("unshare")
            .args(["-m", "--propagation", "private", "true"])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
    if ns {
        return true;
    }
    assert!(
        std::env::var_os("FOCUSD_REQUIRE_PRIVILEGED").is_none(),
        "{test} needs root and `unshare -m`, and FOCUSD_REQUIRE_PRIVILEGED is set"
    );
    eprintln!("skipping {test}: it needs root and `unshare -m`");
    false
}

/// The interpreter with the Python reader's requirements (`FOCUSD_PYTHON`), when one is given;
/// `FOCUSD_REQUIRE_PYTHON=1` makes its absence a failure.
fn python() -> Option<PathBuf> {
    let p = std::env::var_os("FOCUSD_PYTHON").map(PathBuf::from);
    assert!(
        p.is_some() || std::env::var("FOCUSD_REQUIRE_PYTHON").as_deref() != Ok("1"),
        "FOCUSD_REQUIRE_PYTHON=1 but FOCUSD_PYTHON is not set"
    );
    p
}

/// A test environment for a privileged test, or `None` (after saying why) to skip it.
fn privileged_env(test: &str, tag: &str) -> Option<TestEnv> {
    privileged(test).then(|| TestEnv::new(tag))
}

/// Runs the bash `script` in a private mount namespace whose `/dev/shm` is a new tmpfs of
/// `shm_kib` KiB. The script sees `FOCUSD`, `DFF`, `CTL`, `PEER` (the binaries), `PREFIX`,
/// `W` (the scratch directory), `FOCUSD_IPC_ROOT`, a `wait_log FILE TEXT` function and
/// `start_daemon ARGS…` (the daemon on the simulator in the background as `$D`, logging to
/// `$W/daemon.log`, returning once its services exist).
fn in_private_shm(env: &TestEnv, shm_kib: u64, script: &str) -> String {
    let body = format!(
        "set -u\n\
         mount -t tmpfs -o size={shm_kib}k,mode=1777 tmpfs /dev/shm || exit 90\n\
         wait_log() {{ for _ in $(seq 400); do grep -q \"$2\" \"$1\" && return 0; sleep 0.05; done; echo \"timeout waiting for $2 in $1\"; cat \"$1\"; return 1; }}\n\
         start_daemon() {{ $FOCUSD run --prefix $PREFIX --camera sim --depth-sensor none \"$@\" > $W/daemon.log 2>&1 & D=$!; wait_log $W/daemon.log 'services created'; }}\n\
         {script}"
    );
    let out: Output = Command::new("unshare")
        .args(["-m", "--propagation", "private", "bash", "-c", &body])
        .env("FOCUSD", bin("focusd"))
        .env("DFF", bin("focus-dff"))
        .env("CTL", bin("focusctl"))
        .env("PEER", bin("focusd-test-peer"))
        .env("PY", python().unwrap_or_default())
        .env("REPO", focusd_test_support::repo_root())
        .env("PREFIX", &env.prefix)
        .env("W", &env.dir)
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "script failed ({}):\n{text}",
        out.status
    );
    text
}

/// The value of `key=` in the script's output.
fn value<'a>(out: &'a str, key: &str) -> &'a str {
    let prefix = format!("{key}=");
    out.lines()
        .find_map(|l| l.strip_prefix(prefix.as_str()))
        .unwrap_or_else(|| panic!("no {key}= in:\n{out}"))
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// Runs `name args` in `env` and returns (exit code, stderr).
fn run(env: &TestEnv, name: &str, args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(bin(name))
        .args(args)
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .output()
        .unwrap();
    (
        out.status.code(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

/// `focusctl dump --out out --timeout timeout_s` on `env`'s prefix.
fn dump(env: &TestEnv, out: &Path, timeout_s: &str) -> (Option<i32>, String) {
    let out = out.display().to_string();
    run(
        env,
        "focusctl",
        &[
            "--prefix",
            &env.prefix,
            "dump",
            "--out",
            &out,
            "--timeout",
            timeout_s,
        ],
    )
}

/// A `key=value` field of the last log line containing `line`.
fn log_field(log: &str, line: &str, key: &str) -> u64 {
    let l = log
        .lines()
        .rev()
        .find(|l| l.contains(line))
        .unwrap_or_else(|| panic!("no {line:?} in:\n{log}"));
    let at = l
        .find(&format!(" {key}="))
        .unwrap_or_else(|| panic!("no {key} in {l}"));
    l[at + key.len() + 2..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// The daemon on the simulator at 64×48, 3 slices, no depth sensor, with `config` (TOML) as its
/// configuration file when given; returned once its services exist.
fn small_daemon(env: &TestEnv, config: Option<&str>) -> focusd_test_support::Proc {
    let mut args = vec!["--size", "64x48", "--slices", "3", "--depth-sensor", "none"];
    let path = env.dir.join("daemon.toml");
    let path_arg = path.display().to_string();
    if let Some(text) = config {
        std::fs::write(&path, text).unwrap();
        args.extend(["--config", path_arg.as_str()]);
    }
    let mut daemon = env.spawn_daemon("daemon", &args);
    daemon.wait_for_log("services created", Duration::from_secs(30));
    daemon
}

#[test]
fn a_full_shm_is_an_error_at_start_not_a_sigbus_and_nothing_stays_stuck() {
    let Some(env) = privileged_env("a_full_shm_is_an_error_at_start", "shm-full") else {
        return;
    };
    let out = in_private_shm(
        &env,
        16 * 1024,
        r#"
        head -c 16M /dev/zero > /dev/shm/fill 2>/dev/null
        $FOCUSD run --prefix $PREFIX --camera sim --size 64x48 --slices 3 --max-stacks 1 --depth-sensor none > $W/daemon-full.log 2>&1
        echo daemon_full=$?
        $DFF --prefix $PREFIX > $W/dff-full.log 2>&1
        echo dff_full=$?
        $CTL --prefix $PREFIX dump --out $W/dump --timeout 2 > $W/ctl-full.log 2>&1
        echo ctl_full=$?
        if [ -n "$PY" ]; then
          PYTHONPATH=$REPO/python $PY -m focusd.reader --prefix $PREFIX --timeout 2 > $W/py-full.log 2>&1
          echo py_full=$?
        fi
        rm /dev/shm/fill
        $FOCUSD run --prefix $PREFIX --camera sim --size 64x48 --slices 3 --max-stacks 2 --depth-sensor none > $W/daemon-freed.log 2>&1
        echo daemon_freed=$?
        "#,
    );
    let mut cases = vec![
        ("daemon_full", "daemon-full.log", "4"),
        ("dff_full", "dff-full.log", "4"),
        ("ctl_full", "ctl-full.log", "4"),
    ];
    if python().is_some() {
        // The Python reader's "cannot start" exit code.
        cases.push(("py_full", "py-full.log", "2"));
    }
    for (key, log, code) in cases {
        let text = read(&env.dir.join(log));
        assert_eq!(value(&out, key), code, "{key}: {text}");
        assert!(
            text.contains("/dev/shm has") && text.contains("MiB free"),
            "{key} says how much room it needs: {text}"
        );
    }
    // Once space is freed, a start succeeds with nothing to delete by hand.
    assert_eq!(
        value(&out, "daemon_freed"),
        "0",
        "{}",
        read(&env.dir.join("daemon-freed.log"))
    );
}

#[test]
fn a_shm_that_fills_after_start_is_survived_and_late_consumers_are_refused() {
    let Some(env) = privileged_env("a_shm_that_fills_after_start", "shm-fill") else {
        return;
    };
    let out = in_private_shm(
        &env,
        96 * 1024,
        r"
        start_daemon --size 320x240 --slices 8 --realtime false || exit 1
        # Fill /dev/shm but for 6 MiB (room for a node, not for the stacks held below)...
        FREE=$(df -k /dev/shm | awk 'NR==2 {print $4}')
        head -c $(( (FREE - 6144) * 1024 )) /dev/zero > /dev/shm/fill
        # ...then subscribers that keep every stack they may: the daemon must now write into
        # chunks it never used before (7 × 2 held, 1.8 MB each).
        $PEER hold $PREFIX 7 6 > $W/hold.log 2>&1 &
        P=$!
        wait_log $W/hold.log ready || exit 1
        head -c 64M /dev/zero >> /dev/shm/fill 2>/dev/null
        echo shm_free_kib=$(df -k /dev/shm | awk 'NR==2 {print $4}')
        $DFF --prefix $PREFIX > $W/dff.log 2>&1
        echo late_dff=$?
        sleep 3
        kill -0 $D 2>/dev/null && echo daemon_alive=1 || echo daemon_alive=0
        wait $P
        kill -TERM $D
        wait $D
        echo daemon_exit=$?
        ",
    );
    let daemon = read(&env.dir.join("daemon.log"));
    assert_eq!(value(&out, "shm_free_kib"), "0", "the fill filled it");
    assert_eq!(value(&out, "daemon_alive"), "1", "{daemon}");
    assert_eq!(value(&out, "daemon_exit"), "0", "{daemon}");
    assert!(daemon.contains("shared memory reserved"), "{daemon}");
    // The holders took every stack they may borrow (7 × 2) and kept it; the daemon went on
    // sweeping through the chunks left, written for the first time after the fill.
    let received: u64 = value(&read(&env.dir.join("hold.log")), "received")
        .parse()
        .unwrap();
    assert_eq!(received, 14);
    assert!(
        log_field(&daemon, "focusd stopped", "stacks") > 20,
        "{daemon}"
    );
    let dff = read(&env.dir.join("dff.log"));
    assert_eq!(value(&out, "late_dff"), "4", "{dff}");
    assert!(dff.contains("/dev/shm has"), "{dff}");
}

/// The node counter of `env`'s root in `/dev/shm`.
fn node_counter(env: &TestEnv) -> PathBuf {
    let prefix = focusd_node::ipc::shm_prefix(&env.ipc_root);
    std::fs::read_dir(focusd_node::ipc::SHM_DIR)
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(&prefix) && n.ends_with(".global_mgmt"))
        })
        .unwrap_or_else(|| panic!("no node counter with prefix {prefix} in /dev/shm"))
}

#[test]
fn the_node_counter_is_private_and_a_foreign_or_broken_one_is_named_or_recovered() {
    let Some(env) = privileged_env("the_node_counter_is_private", "counter") else {
        return;
    };
    let other = TestEnv::new("counter-other");
    let status = ["--prefix", env.prefix.as_str(), "status", "--wait", "0"];
    let (code, err) = run(&env, "focusctl", &status);
    assert_ne!(code, Some(4), "{err}");
    let counter = node_counter(&env);
    // Each root has its own, which no other user may write.
    let _ = run(&other, "focusctl", &status);
    assert_ne!(node_counter(&other), counter);
    let mode = std::fs::metadata(&counter).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "{}", counter.display());

    // Another user's counter: named, with the fix.
    std::os::unix::fs::chown(&counter, Some(NOBODY), Some(NOBODY)).unwrap();
    let (code, err) = run(&env, "focusctl", &status);
    assert_eq!(code, Some(4), "{err}");
    assert!(
        err.contains(&counter.display().to_string()) && err.contains("belongs to uid 65534"),
        "{err}"
    );
    assert!(err.contains("sudo rm"), "{err}");

    // One left half-written by a start that failed (16 bytes, mode 0200, seconds old): removed.
    std::os::unix::fs::chown(&counter, Some(0), Some(0)).unwrap();
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(&counter)
        .unwrap();
    f.set_len(8).unwrap();
    f.set_modified(std::time::SystemTime::now() - Duration::from_mins(1))
        .unwrap();
    drop(f);
    std::fs::set_permissions(&counter, std::fs::Permissions::from_mode(0o200)).unwrap();
    let (code, err) = run(&env, "focusctl", &status);
    assert_ne!(code, Some(4), "{err}");
    assert!(err.contains("half-written"), "{err}");
    assert_eq!(std::fs::metadata(node_counter(&env)).unwrap().len(), 16);
}

#[test]
fn ipc_roots_another_user_could_tamper_with_are_refused() {
    let Some(env) = privileged_env("ipc_roots_another_user_could_tamper_with", "roots") else {
        return;
    };
    let status = ["--prefix", env.prefix.as_str(), "status", "--wait", "0"];
    let file = env.dir.join("a-file");
    std::fs::write(&file, "").unwrap();
    let open = env.dir.join("open");
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
    let shared = env.dir.join("shared");
    std::fs::create_dir(&shared).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o1777)).unwrap();
    let planted = shared.join("planted");
    std::fs::create_dir(&planted).unwrap();
    std::os::unix::fs::chown(&planted, Some(NOBODY), Some(NOBODY)).unwrap();
    for (root, needle) in [
        (&file, "is not a directory"),
        (&open, "writable by every user"),
        (&planted, "belongs to uid 65534"),
    ] {
        for name in ["focusd", "focusctl"] {
            let args: &[&str] = if name == "focusd" {
                &["run", "--camera", "sim", "--max-stacks", "1"]
            } else {
                &status
            };
            let out = Command::new(bin(name))
                .args(args)
                .env("FOCUSD_IPC_ROOT", root)
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(
                out.status.code(),
                Some(4),
                "{name} on {}: {err}",
                root.display()
            );
            assert!(err.contains(needle), "{name}: {needle:?} in {err}");
        }
    }
    // A second user is refused root's root directory.
    std::fs::set_permissions(&env.dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let mine = env.dir.join("root-owned");
    std::fs::create_dir(&mine).unwrap();
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", "--"])
        .arg(bin("focusctl"))
        .args(status)
        .env("FOCUSD_IPC_ROOT", &mine)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{err}");
    assert!(err.contains("belongs to uid 0"), "{err}");
    // Without any setting, the root is private to the user.
    let xdg = env.dir.join("xdg");
    std::fs::create_dir(&xdg).unwrap();
    let out = Command::new(bin("focusctl"))
        .args(status)
        .env_remove("FOCUSD_IPC_ROOT")
        .env("XDG_RUNTIME_DIR", &xdg)
        .output()
        .unwrap();
    assert_ne!(out.status.code(), Some(4), "{out:?}");
    let meta = std::fs::metadata(xdg.join("focusd")).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o700);
    let mut private = env.config();
    private.publish.ipc_root = xdg.join("focusd");
    forget_root(&private);
}

#[test]
fn a_dump_refuses_directories_others_control_and_never_follows_a_planted_link() {
    let Some(env) = privileged_env("a_dump_refuses_directories_others_control", "dump-safe") else {
        return;
    };
    let mut daemon = small_daemon(&env, None);
    let victim = env.dir.join("victim");
    std::fs::write(&victim, "precious").unwrap();
    let look = env.dir.join("look");
    std::fs::create_dir(&look).unwrap();
    std::fs::set_permissions(&look, std::fs::Permissions::from_mode(0o777)).unwrap();
    std::os::unix::fs::chown(&look, Some(NOBODY), Some(NOBODY)).unwrap();
    for name in [
        "metadata.part",
        "stack.json.part",
        "stack.json",
        "slice_00.png",
    ] {
        std::os::unix::fs::symlink(&victim, look.join(name)).unwrap();
    }
    let yours = env.dir.join("yours");
    std::fs::create_dir(&yours).unwrap();
    std::fs::set_permissions(&yours, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::os::unix::fs::chown(&yours, Some(NOBODY), Some(NOBODY)).unwrap();
    let link = env.dir.join("link");
    std::os::unix::fs::symlink(&victim, &link).unwrap();
    for (out, needle) in [
        (&look, "belongs to uid 65534"),
        (&yours, "belongs to uid 65534"),
        (&link, "symbolic link"),
    ] {
        let (code, err) = dump(&env, out, "10");
        assert_eq!(code, Some(2), "{}: {err}", out.display());
        assert!(err.contains(needle), "{needle:?} in {err}");
    }
    assert_eq!(read(&victim), "precious");
    // A directory of one's own works, and what it writes is private.
    let good = env.dir.join("good");
    let (code, err) = dump(&env, &good, "10");
    assert_eq!(code, Some(0), "{err}");
    for e in std::fs::read_dir(&good).unwrap() {
        let mode = e.unwrap().metadata().unwrap().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{mode:o}");
    }
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn a_dump_that_fails_for_want_of_space_leaves_the_earlier_one_whole() {
    let Some(env) = privileged_env("a_dump_that_fails_for_want_of_space", "dump-full") else {
        return;
    };
    let out = in_private_shm(
        &env,
        64 * 1024,
        r#"
        start_daemon --size 96x72 --slices 4 || exit 1
        $CTL --prefix $PREFIX dump --out $W/probe --timeout 10 > $W/probe.log 2>&1 || { cat $W/probe.log; exit 1; }
        KIB=$(du -sk $W/probe | cut -f1)
        mkdir -m 0700 $W/disk
        mount -t tmpfs -o size=$((KIB * 3 / 2))k,mode=0700 tmpfs $W/disk
        $CTL --prefix $PREFIX dump --out $W/disk/dump --timeout 10 > $W/first.log 2>&1
        echo first=$?
        echo first_seq=$(grep -o '"sequence": *[0-9]*' $W/disk/dump/stack.json | head -1 | tr -dc 0-9)
        $CTL --prefix $PREFIX dump --out $W/disk/dump --timeout 10 > $W/second.log 2>&1
        echo second=$?
        echo after_seq=$(grep -o '"sequence": *[0-9]*' $W/disk/dump/stack.json | head -1 | tr -dc 0-9)
        echo entries=$(ls -A $W/disk | tr '\n' ' ')
        echo files=$(ls $W/disk/dump | wc -l)
        echo probe_files=$(ls $W/probe | wc -l)
        kill -TERM $D; wait $D
        "#,
    );
    assert_eq!(
        value(&out, "first"),
        "0",
        "{out}{}",
        read(&env.dir.join("first.log"))
    );
    let second = read(&env.dir.join("second.log"));
    assert_ne!(
        value(&out, "second"),
        "0",
        "the second dump cannot fit: {second}"
    );
    assert!(!second.contains("panicked"), "{second}");
    assert!(second.contains("No space left"), "{second}");
    // Complete or absent: the first record is still there, alone and whole.
    assert_eq!(value(&out, "after_seq"), value(&out, "first_seq"));
    assert_eq!(value(&out, "entries").trim(), "dump");
    assert_eq!(
        value(&out, "files").split(' ').next(),
        Some(value(&out, "probe_files")),
        "the kept dump has every file"
    );
}

#[test]
fn a_huge_geometry_is_refused_before_any_device_opens() {
    let env = TestEnv::new("huge");
    let started = Instant::now();
    let (code, err) = run(
        &env,
        "focusd",
        &[
            "run",
            "--prefix",
            &env.prefix,
            "--camera",
            "sim",
            "--size",
            "4096x3072",
            "--slices",
            "50",
            "--depth-sensor",
            "none",
        ],
    );
    // The configuration alone decides it: no camera is opened, nothing is rendered (a start
    // under systemd has 90 s; this one refused within a fraction of that).
    assert_eq!(code, Some(4), "{err}");
    assert!(
        err.contains("/dev/shm has") || err.contains("needs"),
        "{err}"
    );
    assert!(!err.contains("camera open"), "{err}");
    assert!(started.elapsed() < Duration::from_mins(1));
}

#[test]
fn focus_dff_keeps_running_on_a_stack_narrower_than_its_bands() {
    let env = TestEnv::new("narrow");
    let cfg = env.dir.join("dff.toml");
    std::fs::write(&cfg, "[obstacles]\nbands = 32\n").unwrap();
    let cfg_arg = cfg.display().to_string();
    let mut daemon = env.spawn_daemon(
        "daemon",
        &["--size", "24x16", "--slices", "6", "--depth-sensor", "none"],
    );
    daemon.wait_for_log("services created", Duration::from_secs(30));
    let mut dff = env.spawn(
        "focus-dff",
        "dff",
        &["--config", &cfg_arg, "--prefix", &env.prefix],
    );
    dff.wait_for_log("publishing 24 bands", Duration::from_mins(1));
    std::thread::sleep(Duration::from_secs(1));
    dff.terminate_cleanly(Duration::from_secs(10));
    let log = dff.log_text();
    assert!(
        log_field(&log, "focus-dff stopped", "processed") >= 2,
        "{log}"
    );
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn focus_dff_skips_and_counts_every_stack_it_cannot_use() {
    let env = TestEnv::new("odd-stacks");
    let mut dff = env.spawn("focus-dff", "dff", &["--prefix", &env.prefix]);
    dff.wait_for_log("services created", Duration::from_secs(30));
    // One peer after another on the same service, each a new publisher.
    for case in [
        "tiny",
        "malformed",
        "bad-crc",
        "bad-lens",
        "seq-jump",
        "outside-lens",
    ] {
        let (code, out) = run(
            &env,
            "focusd-test-peer",
            &["stacks", &env.prefix, case, "4"],
        );
        assert_eq!(code, Some(0), "{case}: {out}");
        assert_eq!(value(&out, "sent"), "4", "{case}");
        assert!(
            dff.child.try_wait().unwrap().is_none(),
            "focus-dff died on {case}:\n{}",
            dff.log_text()
        );
    }
    dff.terminate_cleanly(Duration::from_secs(10));
    let log = dff.log_text();
    let field = |k| log_field(&log, "focus-dff stopped", k);
    assert_eq!(field("malformed"), 4, "{log}");
    assert_eq!(field("checksum_mismatches"), 4, "{log}");
    // bad-lens (a NaN focal length) is skipped; tiny (1×1) gets its bands clamped to 1.
    assert_eq!(field("skipped"), 4, "{log}");
    assert_eq!(field("processed"), 4 + 4 + 4, "{log}");
    assert!(log.contains("publishing 1 bands"), "{log}");
    assert_eq!(field("sequence_jumps"), 1, "{log}");
    // Nothing missed: refused messages and a jump of 2^62 are not lost stacks.
    assert_eq!(field("missed"), 0, "{log}");
    assert_eq!(field("received"), 4 + 4 + 4 + 4, "{log}");
    assert!(log.contains("outside the lens model's range"), "{log}");
    assert!(log.contains("focal length NaN"), "{log}");
}

#[test]
fn focus_register_skips_and_counts_every_stack_it_cannot_use() {
    let env = TestEnv::new("odd-stacks-register");
    let mut reg = env.spawn("focus-register", "register", &["--prefix", &env.prefix]);
    reg.wait_for_log("waiting for stacks", Duration::from_secs(30));
    for case in ["tiny", "malformed", "bad-crc", "seq-jump"] {
        let (code, out) = run(
            &env,
            "focusd-test-peer",
            &["stacks", &env.prefix, case, "4"],
        );
        assert_eq!(code, Some(0), "{case}: {out}");
        assert!(
            reg.child.try_wait().unwrap().is_none(),
            "focus-register died on {case}:\n{}",
            reg.log_text()
        );
    }
    reg.terminate_cleanly(Duration::from_secs(10));
    let log = reg.log_text();
    let field = |k| log_field(&log, "focus-register stopped", k);
    // Received: the stacks that passed validation (tiny and seq-jump); the others are counted
    // apart.
    assert_eq!(field("received"), 8, "{log}");
    assert_eq!(field("malformed"), 4, "{log}");
    assert_eq!(field("checksum_mismatches"), 4, "{log}");
    // Every stack that passed validation became a sample or was counted as not one.
    assert_eq!(
        field("published") + field("skipped") + field("without_depth"),
        8,
        "{log}"
    );
    assert_eq!(field("missed"), 0, "{log}");
}

#[test]
fn status_skips_a_wrongly_typed_service_and_escapes_what_others_wrote() {
    let env = TestEnv::new("status-odd");
    let mut daemon = small_daemon(&env, None);
    let mut wrong = env.spawn(
        "focusd-test-peer",
        "wrong",
        &["wrong-stats", &env.prefix, "bogus", "30"],
    );
    wrong.wait_for_log("ready", Duration::from_secs(10));
    let mut odd = env.spawn("focusd-test-peer", "odd", &["odd-stats", &env.prefix, "30"]);
    odd.wait_for_log("ready", Duration::from_secs(10));
    let (code, out) = run(&env, "focusctl", &["--prefix", &env.prefix, "status"]);
    assert_eq!(code, Some(0), "{out}");
    assert!(
        out.contains("stacks_published"),
        "the daemon's report: {out}"
    );
    assert!(
        out.contains("stats/bogus") && out.contains("cannot be read"),
        "{out}"
    );
    assert!(out.contains("?[2Jcleared"), "{out}");
    assert!(
        !out.contains('\u{1b}'),
        "no raw escape reaches the terminal: {out:?}"
    );
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn a_full_stack_service_is_explained_to_dump() {
    let env = TestEnv::new("dump-full-svc");
    let mut daemon = small_daemon(&env, Some("[publish]\nmax-subscribers = 1\n"));
    let mut holder = env.spawn(
        "focusd-test-peer",
        "hold",
        &["hold", &env.prefix, "1", "30"],
    );
    holder.wait_for_log("ready", Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(500));
    let (code, err) = dump(&env, &env.dir.join("dump"), "2");
    assert_eq!(code, Some(3), "{err}");
    assert!(err.contains("admits no more subscribers"), "{err}");
    assert!(err.contains("max-subscribers"), "{err}");
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn a_camera_that_comes_and_goes_every_frame_is_logged_at_a_bounded_rate() {
    let env = TestEnv::new("unplug-log");
    let mut daemon = small_daemon(&env, Some("[sim]\nunplug-every-frames = 1\n"));
    std::thread::sleep(Duration::from_secs(5));
    daemon.terminate_cleanly(Duration::from_secs(10));
    let log = daemon.log_text();
    let lines = log
        .lines()
        .filter(|l| l.contains("camera lost") || l.contains("camera back"))
        .count();
    // One line at the first loss, then at most one summary a second or so.
    assert!((1..=14).contains(&lines), "{lines} lines in 5 s:\n{log}");
    assert!(log.contains("reconnects"), "the summary counts them: {log}");
}
