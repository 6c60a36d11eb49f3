//! The programs `focusctl demo` and `focusctl collect` start: found beside focusctl, logged
//! to private files, sent SIGTERM and waited for when dropped.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

use anyhow::{Context, Result};

/// A child process that is sent SIGTERM (then waited for) when dropped.
pub struct ChildGuard(String, Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Some(pid) = rustix::process::Pid::from_raw(i32::try_from(self.1.id()).unwrap_or(0)) {
            let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
        }
        match self.1.wait() {
            Ok(s) => println!("{} exited: {s}", self.0),
            Err(e) => eprintln!("{} could not be waited for: {e}", self.0),
        }
    }
}

pub fn sibling(name: &str) -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let p = exe.parent()?.join(name);
    p.exists().then_some(p)
}

pub fn spawn(name: &str, args: &[String], log: &Path) -> Result<ChildGuard> {
    spawn_with_env(name, args, &[], log)
}

/// [`spawn`] with `env` added to its environment.
pub fn spawn_with_env(
    name: &str,
    args: &[String],
    env: &[(&str, &Path)],
    log: &Path,
) -> Result<ChildGuard> {
    let bin = sibling(name).with_context(|| {
        format!("{name} is not installed beside focusctl; build it first (cargo build --release)")
    })?;
    let log_file = {
        use std::os::unix::fs::OpenOptionsExt;
        std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(log)
    }
    .with_context(|| format!("cannot create log {}", log.display()))?;
    let child = Command::new(&bin)
        .args(args)
        .envs(env.iter().copied())
        .stdin(Stdio::null())
        .stdout(log_file.try_clone()?)
        .stderr(log_file)
        .spawn()
        .with_context(|| format!("cannot start {}", bin.display()))?;
    println!(
        "started {name} (pid {}), log: {}",
        child.id(),
        log.display()
    );
    Ok(ChildGuard(name.to_owned(), child))
}

impl ChildGuard {
    /// Its exit status if it has exited.
    ///
    /// # Errors
    /// When it cannot be waited for.
    pub fn try_wait(&mut self) -> Result<Option<ExitStatus>> {
        self.1
            .try_wait()
            .with_context(|| format!("cannot wait for {}", self.0))
    }
}
