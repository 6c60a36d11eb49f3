//! Shared test support: every end-to-end test gets its own iceoryx2 root directory and service
//! prefix (so tests run in parallel without seeing each other), and runs the real binaries as
//! separate processes. Fakes are not declared here: the simulator *is* the fake camera.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use focusd_core::config::Config;

pub mod conformance;

static COUNTER: AtomicU32 = AtomicU32::new(0);

/// A private test environment: a prefix and an iceoryx2 root nobody else uses.
#[derive(Debug)]
pub struct TestEnv {
    /// Service prefix.
    pub prefix: String,
    /// Scratch directory (removed on drop).
    pub dir: PathBuf,
    /// iceoryx2 root inside `dir`.
    pub ipc_root: PathBuf,
}

impl TestEnv {
    /// A fresh environment tagged `tag` (letters, digits, '-').
    ///
    /// # Panics
    /// When the scratch directory cannot be created.
    #[must_use]
    pub fn new(tag: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let prefix = format!("t-{tag}-{}-{n}", std::process::id());
        let dir = std::env::temp_dir().join("focusd-tests").join(&prefix);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create test scratch dir");
        let ipc_root = dir.join("ipc");
        Self {
            prefix,
            dir,
            ipc_root,
        }
    }

    /// A config for in-test nodes that sees the same services as the child processes.
    #[must_use]
    pub fn config(&self) -> Config {
        let mut c = Config::default();
        c.publish.prefix.clone_from(&self.prefix);
        c.publish.ipc_root.clone_from(&self.ipc_root);
        c
    }

    /// Starts binary `name` with `args` in this environment; its output goes to
    /// `dir/{log_name}.log`.
    ///
    /// # Panics
    /// When the binary is missing or cannot start.
    #[must_use]
    pub fn spawn(&self, name: &str, log_name: &str, args: &[&str]) -> Proc {
        let mut cmd = Command::new(bin(name));
        cmd.args(args);
        self.start(cmd, name, log_name)
    }

    /// Starts the binary at `program` (a release build, say) with `args` in this environment;
    /// its output goes to `dir/{log_name}.log`.
    ///
    /// # Panics
    /// When it cannot start.
    #[must_use]
    pub fn spawn_program(&self, program: &Path, log_name: &str, args: &[&str]) -> Proc {
        let mut cmd = Command::new(program);
        cmd.args(args);
        self.start(cmd, &program.display().to_string(), log_name)
    }

    /// Starts `cmd` in this environment (its iceoryx2 root, `RUST_LOG=info`), its output in
    /// `dir/{log_name}.log`.
    fn start(&self, mut cmd: Command, what: &str, log_name: &str) -> Proc {
        let log = self.dir.join(format!("{log_name}.log"));
        let f = std::fs::File::create(&log).expect("create log");
        let child = cmd
            .env("FOCUSD_IPC_ROOT", &self.ipc_root)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(f.try_clone().expect("dup log"))
            .stderr(f)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        Proc { child, log }
    }

    /// Starts `program` with `args` behind `wrapper` (e.g. `nsenter --net=… --`, which
    /// execs it, so the process is `program` itself) in this environment, with `envs` set;
    /// its output goes to `dir/{log_name}.log`.
    ///
    /// # Panics
    /// When it cannot start.
    #[must_use]
    pub fn spawn_wrapped(
        &self,
        wrapper: &[String],
        program: &Path,
        log_name: &str,
        args: &[&str],
        envs: &[(&str, &str)],
    ) -> Proc {
        let (first, rest) = wrapper.split_first().expect("a wrapper command");
        let mut cmd = Command::new(first);
        cmd.args(rest)
            .arg(program)
            .args(args)
            .envs(envs.iter().copied());
        self.start(cmd, &program.display().to_string(), log_name)
    }

    /// The statistics of process `name` (`focusd`, `focus-register`, …) through the real
    /// `focusctl status --json`, as a user reads them.
    ///
    /// # Panics
    /// When focusctl fails or prints something else than JSON.
    #[must_use]
    pub fn stats(&self, name: &str) -> serde_json::Value {
        let out = Command::new(bin("focusctl"))
            .args(["--prefix", &self.prefix, "status", "--json", "--wait", "3"])
            .env("FOCUSD_IPC_ROOT", &self.ipc_root)
            .output()
            .expect("run focusctl");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value =
            serde_json::from_slice(&out.stdout).expect("focusctl status --json prints JSON");
        v[format!("{}/stats/{name}", self.prefix)].clone()
    }

    /// Starts `focusd run` on the simulator under this prefix with `extra` arguments.
    #[must_use]
    pub fn spawn_daemon(&self, log_name: &str, extra: &[&str]) -> Proc {
        let mut args = vec!["run", "--prefix", &self.prefix, "--camera", "sim"];
        args.extend_from_slice(extra);
        self.spawn("focusd", log_name, &args)
    }
}

impl Drop for TestEnv {
    fn drop(&mut self) {
        forget_root(&self.config());
        if std::env::var_os("FOCUSD_KEEP_TEST_DIRS").is_none() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// A network namespace of its own with only loopback, up and taking multicast (DDS discovers
/// peers by multicast): traffic inside it never leaves the machine. Held by a sleeping
/// process, gone when that is killed (on drop). Needs root, `unshare`, `nsenter` and `ip`.
#[derive(Debug)]
pub struct NetNamespace {
    holder: Child,
    path: String,
}

impl NetNamespace {
    /// Creates it, or says why it cannot.
    ///
    /// # Errors
    /// The command that failed and its output.
    pub fn new() -> Result<Self, String> {
        let holder = Command::new("unshare")
            .args(["--net", "--", "sleep", "3600"])
            .stdin(Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot run unshare: {e}"))?;
        let path = format!("/proc/{}/ns/net", holder.id());
        let mine = std::fs::read_link("/proc/self/ns/net").map_err(|e| e.to_string())?;
        let mut ns = Self { holder, path };
        let deadline = Instant::now() + Duration::from_secs(5);
        // unshare enters the namespace before it execs sleep: wait for that.
        while std::fs::read_link(&ns.path).ok().as_ref() == Some(&mine) {
            if Instant::now() > deadline || matches!(ns.holder.try_wait(), Ok(Some(_))) {
                return Err(
                    "unshare --net did not enter a new network namespace (needs root)".into(),
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        for args in [
            &["link", "set", "lo", "up"][..],
            &["link", "set", "lo", "multicast", "on"],
            &["route", "add", "224.0.0.0/4", "dev", "lo"],
        ] {
            let out = Command::new("nsenter")
                .arg(format!("--net={}", ns.path))
                .arg("--")
                .arg("ip")
                .args(args)
                .output()
                .map_err(|e| format!("cannot run nsenter … ip: {e}"))?;
            if !out.status.success() {
                let _ = ns.holder.kill();
                return Err(format!(
                    "ip {} failed: {}",
                    args.join(" "),
                    String::from_utf8_lossy(&out.stderr)
                ));
            }
        }
        Ok(ns)
    }

    /// The command prefix that runs a program inside it.
    #[must_use]
    pub fn wrapper(&self) -> Vec<String> {
        vec![
            "nsenter".into(),
            format!("--net={}", self.path),
            "--".into(),
        ]
    }
}

impl Drop for NetNamespace {
    fn drop(&mut self) {
        let _ = self.holder.kill();
        let _ = self.holder.wait();
    }
}

/// The topics a ROS 2 listener subscribes to.
#[derive(Debug, Clone, Copy)]
pub struct Ros2Topics<'a> {
    /// DDS domain.
    pub domain: u16,
    /// `sensor_msgs/Image` depth.
    pub depth: &'a str,
    /// `sensor_msgs/CameraInfo`.
    pub info: &'a str,
    /// `sensor_msgs/LaserScan`.
    pub scan: &'a str,
    /// `sensor_msgs/Image` confidence.
    pub confidence: &'a str,
    /// `sensor_msgs/Image` of the sharpest slice; empty: not subscribed.
    pub slice: &'a str,
    /// Its `sensor_msgs/CameraInfo`; empty: not subscribed.
    pub slice_info: &'a str,
}

/// How a ROS 2 listener subscribes.
#[derive(Debug, Clone, Copy)]
pub struct Listen<'a> {
    /// Its log's name.
    pub name: &'a str,
    /// The scan alone.
    pub only_scan: bool,
    /// Best-effort data readers (else reliable, as Nav2's); `/tf_static` stays reliable.
    pub best_effort: bool,
}

impl Default for Listen<'_> {
    fn default() -> Self {
        Self {
            name: "listener",
            only_scan: false,
            best_effort: false,
        }
    }
}

/// Cyclone DDS on loopback only, with multicast (a [`NetNamespace`] has nothing else).
pub const CYCLONE_LOOPBACK: &str = "<CycloneDDS><Domain Id=\"any\"><General><Interfaces>\
    <NetworkInterface name=\"lo\" multicast=\"true\"/></Interfaces><AllowMulticast>true\
    </AllowMulticast></General></Domain></CycloneDDS>";

impl TestEnv {
    /// Starts the Cyclone DDS listener (`consumers/focus-ros2/scripts/ros2_listen.py`) on
    /// `python` inside `ns`, writing what it hears under `out` (see [`ros2_events`]), as
    /// `listen` says.
    #[must_use]
    pub fn spawn_ros2_listener(
        &self,
        ns: &NetNamespace,
        python: &Path,
        out: &Path,
        topics: Ros2Topics<'_>,
        listen: Listen<'_>,
    ) -> Proc {
        let script = repo_root().join("consumers/focus-ros2/scripts/ros2_listen.py");
        let (script, out, domain) = (
            script.display().to_string(),
            out.display().to_string(),
            topics.domain.to_string(),
        );
        let mut args = vec![
            script.as_str(),
            "--domain",
            &domain,
            "--out",
            &out,
            "--depth-topic",
            topics.depth,
            "--info-topic",
            topics.info,
            "--scan-topic",
            topics.scan,
            "--confidence-topic",
            topics.confidence,
            "--slice-topic",
            topics.slice,
            "--slice-info-topic",
            topics.slice_info,
        ];
        if listen.only_scan {
            args.push("--only-scan");
        }
        if listen.best_effort {
            args.extend(["--reliability", "best-effort"]);
        }
        self.spawn_wrapped(
            &ns.wrapper(),
            python,
            listen.name,
            &args,
            &[("CYCLONEDDS_URI", CYCLONE_LOOPBACK)],
        )
    }
}

/// What a ROS 2 listener wrote so far: one JSON object per message (`topic`, `recv_ns`
/// on `CLOCK_MONOTONIC`, `stamp_ns`, `frame_id` and the message's fields).
#[must_use]
pub fn ros2_events(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("events.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Removes what the processes of a test left in `/dev/shm` under `cfg`'s IPC root, for a root
/// about to be deleted (nothing could find those files afterwards). The test's processes are
/// gone by then (a `Proc` is killed when dropped, before its environment).
pub fn forget_root(cfg: &Config) {
    // A node of our own removes the resources of every dead node of the root.
    drop(focusd_node::ipc::create_node("test-cleanup", cfg));
    // iceoryx2's node counter outlives every node; this root's is of no use to anyone now.
    let prefix = focusd_node::ipc::shm_prefix(&focusd_node::ipc::root_dir(cfg));
    if let Ok(dir) = std::fs::read_dir(focusd_node::ipc::SHM_DIR) {
        for e in dir.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(&prefix) && name.ends_with(".global_mgmt") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// A child process, killed (SIGKILL) when dropped unless it already exited.
#[derive(Debug)]
pub struct Proc {
    /// The process.
    pub child: Child,
    /// Its combined stdout/stderr log.
    pub log: PathBuf,
}

impl Proc {
    /// The process id.
    #[must_use]
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends `signal`.
    pub fn signal(&self, signal: rustix::process::Signal) {
        if let Some(pid) = rustix::process::Pid::from_raw(i32::try_from(self.pid()).unwrap_or(0)) {
            let _ = rustix::process::kill_process(pid, signal);
        }
    }

    /// Waits up to `timeout` for the exit.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// Sends SIGTERM and asserts a clean exit (status 0) within `timeout`.
    ///
    /// # Panics
    /// When the process does not exit in time or exits with a failure.
    pub fn terminate_cleanly(&mut self, timeout: Duration) {
        self.signal(rustix::process::Signal::TERM);
        let status = self.wait_timeout(timeout).unwrap_or_else(|| {
            panic!(
                "no exit within {timeout:?} of SIGTERM:\n{}",
                self.log_text()
            )
        });
        assert!(
            status.success(),
            "unclean exit: {status}\n{}",
            self.log_text()
        );
    }

    /// The log so far.
    #[must_use]
    pub fn log_text(&self) -> String {
        let mut s = String::new();
        if let Ok(mut f) = std::fs::File::open(&self.log) {
            let _ = f.read_to_string(&mut s);
        }
        s
    }

    /// Polls the log until it contains `needle` (or panics with the log after `timeout`).
    ///
    /// # Panics
    /// On timeout.
    pub fn wait_for_log(&mut self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let text = self.log_text();
            if text.contains(needle) {
                return text;
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!("process exited ({status}) before logging {needle:?}:\n{text}");
            }
            assert!(
                Instant::now() < deadline,
                "no {needle:?} within {timeout:?}:\n{text}"
            );
            std::thread::sleep(Duration::from_millis(25));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Path of a workspace binary, freshly built.
///
/// The first call in a test process runs `cargo build --bins` for the workspace's default
/// members in the test's own profile, so a test can never run a binary older than the sources
/// it was meant to test (after an edit, `cargo test -p focusd-e2e` alone rebuilds the daemon).
/// Up to date, that build is a no-op of well under a second.
///
/// # Panics
/// When the build fails (with cargo's output) or the binary is not a default member's.
#[must_use]
pub fn bin(name: &str) -> PathBuf {
    static BUILT: std::sync::OnceLock<Result<PathBuf, String>> = std::sync::OnceLock::new();
    let dir = match BUILT.get_or_init(build_default_bins) {
        Ok(dir) => dir,
        Err(e) => panic!("{e}"),
    };
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} is not a binary of the workspace's default members",
        p.display()
    );
    p
}

/// Builds every binary of the default members into the target directory this test binary lies
/// in; returns that directory.
fn build_default_bins() -> Result<PathBuf, String> {
    build_bins(&[])
}

/// Runs `cargo build --bins` with `args` (e.g. `["-p", "focusd", "--features", "focusd/v4l2"]`;
/// none: the default members) in this test binary's profile, into its target directory;
/// returns that directory (`target/<profile>`).
///
/// # Errors
/// A sentence with cargo's output when the build fails.
pub fn build_bins(args: &[&str]) -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("current exe: {e}"))?;
    // target/<profile>/deps/<test> → target/<profile>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .ok_or("test binary does not lie in target/<profile>/deps")?
        .to_owned();
    let profile = match dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") => "dev".to_owned(),
        Some(other) => other.to_owned(),
        None => return Err(format!("no profile directory in {}", dir.display())),
    };
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = Command::new(&cargo)
        .arg("build")
        .arg("--bins")
        .arg("--profile")
        .arg(&profile)
        .arg("--manifest-path")
        .arg(repo_root().join("Cargo.toml"))
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run {}: {e}", Path::new(&cargo).display()))?;
    if !out.status.success() {
        return Err(format!(
            "`cargo build --bins --profile {profile} {}` failed ({}):\n{}",
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(dir)
}

/// The repository root.
///
/// # Panics
/// When the crate is not inside the repository checkout.
#[must_use]
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repo root")
}

/// The Python interpreter with `python/requirements.txt` installed: `$FOCUSD_PYTHON`, else
/// `python3`, checked by importing `imports` (e.g. `"numpy, PIL"`). `None` (after printing a
/// SKIP line for `test`) when it cannot, unless `FOCUSD_REQUIRE_PYTHON=1` (CI): then it panics
/// with the reason and the fix.
///
/// # Panics
/// Under `FOCUSD_REQUIRE_PYTHON=1` without a usable interpreter.
#[must_use]
pub fn python_interpreter(test: &str, imports: &str) -> Option<PathBuf> {
    let python = std::env::var_os("FOCUSD_PYTHON").map_or_else(|| "python3".into(), PathBuf::from);
    let probe = Command::new(&python)
        .args(["-c", &format!("import {imports}")])
        .stdin(Stdio::null())
        .output();
    let problem = match probe {
        Ok(out) if out.status.success() => return Some(python),
        Ok(out) => format!(
            "it cannot import {imports} ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Err(e) => format!("it cannot be started: {e}"),
    };
    let msg = format!(
        "python interpreter {} is unusable: {problem}; set FOCUSD_PYTHON to an interpreter with \
         `pip install -r python/requirements.txt`",
        python.display()
    );
    assert!(
        std::env::var("FOCUSD_REQUIRE_PYTHON").as_deref() != Ok("1"),
        "FOCUSD_REQUIRE_PYTHON=1 but {msg}"
    );
    println!("SKIP {test}: {msg}");
    None
}

/// Runs `python -c script args…` with the training package importable (`PYTHONPATH=training`);
/// its standard output.
///
/// # Panics
/// When it cannot start or exits non-zero (with its standard error).
#[must_use]
pub fn training_script(python: &Path, script: &str, args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new(python)
        .args(["-c", script])
        .args(args)
        .env("PYTHONPATH", repo_root().join("training"))
        .output()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", python.display()));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The `q` quantile (0 = smallest, 1 = largest, nearest rank) of `v`, sorting it in place;
/// NaN when empty. The benchmarks' one definition of their medians and tails.
#[must_use]
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss,
        reason = "an index into a short list"
    )]
    let i = ((v.len() as f64 - 1.0) * q.clamp(0.0, 1.0)).round() as usize;
    v.get(i).copied().unwrap_or(f64::NAN)
}
