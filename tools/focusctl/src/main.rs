//! `focusctl`: look into a running focusd from the command line.
//!
//! * `status`: the figures every focusd process publishes on `{prefix}/stats/*`;
//! * `dump`: receive one stack and write its slices, depth and ground truth as PNG plus the
//!   metadata as JSON;
//! * `demo`: the README's quick start — start the daemon on the simulator (and the depth
//!   consumers that are installed beside it), print live rates and drops, write pictures.
#![forbid(unsafe_code)]

mod demo;
mod dump;
mod status;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "focusctl", version, about = "Inspect a running focusd")]
struct Cli {
    /// Configuration file (for publish.prefix and publish.ipc-root).
    #[arg(long, short, global = true)]
    config: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long, global = true)]
    prefix: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the statistics of every focusd process on the prefix.
    Status {
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// Seconds to wait for every process's next report.
        #[arg(long, default_value_t = 4.0)]
        wait: f64,
    },
    /// Receive one stack and write it as PNG + JSON.
    Dump {
        /// Output directory (created).
        #[arg(long, short, default_value = "focusd-dump")]
        out: PathBuf,
        /// Seconds to wait for a stack.
        #[arg(long, default_value_t = 30.0)]
        timeout: f64,
    },
    /// Run the simulator demo (the README's quick start).
    Demo(demo::DemoArgs),
}

/// Loads the config named on the command line, else /etc/focusd/focusd.toml, else defaults.
fn load_config(cli: &Cli) -> anyhow::Result<focusd_core::config::Config> {
    use focusd_core::config::Config;
    let mut cfg = match &cli.config {
        Some(p) => Config::load(p)?,
        None if std::path::Path::new("/etc/focusd/focusd.toml").exists() => {
            Config::load(std::path::Path::new("/etc/focusd/focusd.toml"))?
        }
        None => Config::default(),
    };
    if let Some(p) = &cli.prefix {
        cfg.publish.prefix.clone_from(p);
    }
    Ok(cfg)
}

fn main() -> ExitCode {
    focusd_node::logging::init("warn");
    let cli = Cli::parse();
    let result = load_config(&cli).and_then(|cfg| match &cli.command {
        Command::Status { json, wait } => status::run(&cfg, *json, *wait),
        Command::Dump { out, timeout } => dump::run(&cfg, out, *timeout),
        Command::Demo(args) => demo::run(&cfg, cli.config.as_deref(), args),
    });
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("focusctl: {e:#}");
            ExitCode::from(1)
        }
    }
}
