//! The skeleton every focusd binary shares: logging, the configuration file, exit codes and
//! the one place a fatal error is reported.
//!
//! A binary's `main` is `process::main("name", "info", || run(...))`: errors travel up as
//! [`Failure`] (an `anyhow` chain plus the [`Exit`] code it maps to) and are logged exactly
//! once, at the top — under systemd that is one journal entry, with the full chain.
//!
//! Exit codes, the same for every binary:
//!
//! | code | meaning |
//! |---|---|
//! | 0 | clean stop (SIGTERM/SIGINT included) |
//! | 1 | [`Exit::Runtime`]: failure while running |
//! | 2 | [`Exit::Config`]: bad configuration or command line |
//! | 3 | [`Exit::Device`]: a device, or the daemon a tool talks to, is missing |
//! | 4 | [`Exit::Ipc`]: shared memory cannot be set up (no room in /dev/shm, a service in use) |

use std::path::Path;
use std::process::ExitCode;

use focusd_core::config::{Config, Source};

use crate::ipc::{create_node, IpcNode};

/// Why a binary stopped with an error: the exit code it maps to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// Failure while running.
    Runtime = 1,
    /// Bad configuration or command line.
    Config = 2,
    /// A device, or the daemon a tool talks to, is missing.
    Device = 3,
    /// Shared memory could not be set up.
    Ipc = 4,
}

/// A fatal error and the exit code it maps to.
#[derive(Debug)]
pub struct Failure {
    /// The exit code.
    pub exit: Exit,
    /// What went wrong, with its causes.
    pub error: anyhow::Error,
}

impl Failure {
    /// A failure with exit code `exit`.
    pub fn new(exit: Exit, error: impl Into<anyhow::Error>) -> Self {
        Self {
            exit,
            error: error.into(),
        }
    }
}

/// Attaches an exit code to an error.
pub trait OrExit<T> {
    /// Maps the error to a [`Failure`] with exit code `exit`.
    ///
    /// # Errors
    /// The mapped error.
    fn or_exit(self, exit: Exit) -> Result<T, Failure>;
}

impl<T, E: Into<anyhow::Error>> OrExit<T> for Result<T, E> {
    fn or_exit(self, exit: Exit) -> Result<T, Failure> {
        self.map_err(|e| Failure::new(exit, e))
    }
}

/// Runs a binary: installs logging (`RUST_LOG`, else `default_log`), runs `body`, and reports
/// a failure once.
pub fn main(default_log: &str, body: impl FnOnce() -> Result<(), Failure>) -> ExitCode {
    crate::logging::init(default_log);
    match body() {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            tracing::error!("{:#}", f.error);
            ExitCode::from(f.exit as u8)
        }
    }
}

/// The configuration every binary reads: `--config FILE`, else `/etc/focusd/focusd.toml` when
/// present, else the built-in defaults (said in the log); `prefix` overrides
/// `publish.prefix`.
///
/// # Errors
/// [`Exit::Config`] naming the file and key.
pub fn load_config(path: Option<&Path>, prefix: Option<&str>) -> Result<Config, Failure> {
    let (mut cfg, source) = Config::load_or_default(path).or_exit(Exit::Config)?;
    match source {
        Source::BuiltIn => tracing::info!(
            "no --config and no {}: using the built-in defaults (the simulator)",
            focusd_core::config::DEFAULT_PATH
        ),
        Source::Default(p) => tracing::debug!(file = %p.display(), "configuration"),
        Source::Given(_) => {}
    }
    if let Some(p) = prefix {
        p.clone_into(&mut cfg.publish.prefix);
        cfg.validate().or_exit(Exit::Config)?;
    }
    Ok(cfg)
}

/// This process's iceoryx2 node `name` under the configured root, after removing what dead
/// processes left behind (logged).
///
/// # Errors
/// [`Exit::Ipc`] when the node cannot be created.
pub fn node(name: &str, cfg: &Config) -> Result<IpcNode, Failure> {
    let (node, cleaned) = create_node(name, cfg).or_exit(Exit::Ipc)?;
    if cleaned > 0 {
        tracing::info!(
            cleaned,
            "removed the shared-memory leftovers of dead processes"
        );
    }
    Ok(node)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_codes_are_the_documented_ones() {
        assert_eq!(
            [Exit::Runtime, Exit::Config, Exit::Device, Exit::Ipc].map(|e| e as u8),
            [1, 2, 3, 4]
        );
        let f: Result<(), Failure> = Err::<(), _>(anyhow::anyhow!("bad key")).or_exit(Exit::Config);
        let f = f.unwrap_err();
        assert_eq!(f.exit, Exit::Config);
        assert_eq!(f.error.to_string(), "bad key");
    }
}
