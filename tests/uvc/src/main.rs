//! `focusd-uvc-camera`: the emulated UVC webcam as a process.
//!
//! ```text
//! focusd-uvc-camera serve [--listen ADDR] [--attach] [--serial S] [--settle-frames N]
//!                         [--control-latency-ms MS] [--prewarm V,V,...] [--events FILE]
//!                         [--seed N] [--focus-breathing FRACTION]
//! focusd-uvc-camera attach [--to ADDR] [--port N]    plug the camera in (vhci-hcd)
//! focusd-uvc-camera detach [--port N]                pull it out
//! ```
//!
//! `serve` listens on `ADDR` (default `127.0.0.1:3240`) and serves one attachment after
//! another (each a fresh power-up); `--attach` plugs it in once it is listening. `attach`
//! connects to the server and hands the connection to `vhci-hcd`
//! (`/sys/devices/platform/vhci_hcd.0/attach`, high speed, on virtual port `N`, default 0);
//! `detach` writes the port to `.../detach`, which is what unplugging the cable does to the
//! host. `--focus-breathing` is how much larger the image is at the far end of the focus
//! range than at the near end (0.01: 1 %). Exit codes: 0 done, 1 failure (the message names what and why), 2 bad usage.

use std::net::{TcpListener, TcpStream};
use std::os::fd::AsRawFd as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use focusd_sim::SimRig;
use focusd_uvc_camera::device::{serve_connection, EventLog, Options, Renderers};
use focusd_uvc_camera::model::CameraModel;

const VHCI: &str = "/sys/devices/platform/vhci_hcd.0";
/// `USB_SPEED_HIGH`.
const HIGH_SPEED: u32 = 3;
const USAGE: &str = "usage: focusd-uvc-camera serve [--listen ADDR] [--attach] [--serial S] [--settle-frames N] [--control-latency-ms MS] [--prewarm V,V,...] [--events FILE] [--seed N] [--focus-breathing FRACTION] | attach [--to ADDR] [--port N] | detach [--port N]";

struct Serve {
    listen: String,
    attach: bool,
    opts: Options,
    events: Option<PathBuf>,
}

fn value<T: std::str::FromStr>(it: &mut impl Iterator<Item = String>, flag: &str) -> Result<T>
where
    T::Err: std::fmt::Display,
{
    let v = it
        .next()
        .with_context(|| format!("{flag} needs a value; {USAGE}"))?;
    v.parse()
        .map_err(|e| anyhow::anyhow!("{flag} {v:?} is not valid: {e}"))
}

fn parse_serve(mut it: impl Iterator<Item = String>) -> Result<Serve> {
    let mut s = Serve {
        listen: "127.0.0.1:3240".into(),
        attach: false,
        opts: Options {
            model: CameraModel::default(),
            rig: SimRig {
                fps: 10.0,
                ..SimRig::default()
            },
            control_latency: Duration::from_millis(2),
            prewarm: Vec::new(),
            jpeg_quality: 90,
        },
        events: None,
    };
    while let Some(a) = it.next() {
        match a.as_str() {
            "--listen" => s.listen = value(&mut it, &a)?,
            "--attach" => s.attach = true,
            "--serial" => s.opts.model.serial = value(&mut it, &a)?,
            "--settle-frames" => s.opts.rig.settle_frames = value(&mut it, &a)?,
            "--control-latency-ms" => {
                s.opts.control_latency = Duration::from_millis(value(&mut it, &a)?);
            }
            "--seed" => s.opts.rig.seed = value(&mut it, &a)?,
            "--focus-breathing" => s.opts.rig.focus_breathing = value(&mut it, &a)?,
            "--events" => s.events = Some(value(&mut it, &a)?),
            "--prewarm" => {
                let list: String = value(&mut it, &a)?;
                s.opts.prewarm = list
                    .split(',')
                    .map(|v| {
                        v.trim()
                            .parse::<i32>()
                            .with_context(|| format!("--prewarm value {v:?} is not an integer"))
                    })
                    .collect::<Result<_>>()?;
            }
            other => bail!("unknown argument {other}; {USAGE}"),
        }
    }
    Ok(s)
}

fn port_of(mut it: impl Iterator<Item = String>, to: &mut String) -> Result<u32> {
    let mut port = 0;
    while let Some(a) = it.next() {
        match a.as_str() {
            "--port" => port = value(&mut it, &a)?,
            "--to" => *to = value(&mut it, &a)?,
            other => bail!("unknown argument {other}; {USAGE}"),
        }
    }
    Ok(port)
}

/// Connects to the camera at `to` and hands the connection to `vhci-hcd` on `port`.
fn attach(to: &str, port: u32) -> Result<()> {
    let stream = TcpStream::connect(to).with_context(|| {
        format!("connecting to the emulated camera at {to} (is `focusd-uvc-camera serve` running?)")
    })?;
    let file = format!("{VHCI}/attach");
    let line = format!(
        "{port} {} {} {HIGH_SPEED}",
        stream.as_raw_fd(),
        (1 << 16) | (port + 2)
    );
    std::fs::write(&file, &line).with_context(|| {
        format!(
            "writing {line:?} to {file} (is vhci-hcd loaded, port {port} free, and are we root?)"
        )
    })?;
    // vhci-hcd holds its own reference to the socket; ours can go.
    drop(stream);
    Ok(())
}

fn detach(port: u32) -> Result<()> {
    let file = format!("{VHCI}/detach");
    std::fs::write(&file, port.to_string())
        .with_context(|| format!("writing {port} to {file} (is the camera attached on that port?)"))
}

fn serve(s: &Serve) -> Result<()> {
    let events = match &s.events {
        Some(p) => {
            EventLog::open(p).with_context(|| format!("opening the event log {}", p.display()))?
        }
        None => EventLog::default(),
    };
    let mut renderers = Renderers::new(&s.opts).context("building the simulated camera")?;
    let listener =
        TcpListener::bind(&s.listen).with_context(|| format!("listening on {}", s.listen))?;
    eprintln!(
        "focusd-uvc-camera: serving {} (serial {}) on {}",
        s.opts.model.product, s.opts.model.serial, s.listen
    );
    if s.attach {
        let to = listener.local_addr()?.to_string();
        std::thread::spawn(move || {
            if let Err(e) = attach(&to, 0) {
                eprintln!("focusd-uvc-camera: {e:#}");
            }
        });
    }
    for conn in listener.incoming() {
        let conn = conn.context("accepting a USB/IP connection")?;
        if let Err(e) = serve_connection(conn, &s.opts, &mut renderers, &events) {
            eprintln!("focusd-uvc-camera: the attachment ended: {e}");
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let cmd = args.next().unwrap_or_default();
    let mut to = "127.0.0.1:3240".to_owned();
    let result = match cmd.as_str() {
        "serve" => match parse_serve(args) {
            Ok(s) => serve(&s),
            Err(e) => {
                eprintln!("focusd-uvc-camera: {e:#}");
                return ExitCode::from(2);
            }
        },
        "attach" | "detach" => match port_of(args, &mut to) {
            Ok(port) if cmd == "attach" => attach(&to, port),
            Ok(port) => detach(port),
            Err(e) => {
                eprintln!("focusd-uvc-camera: {e:#}");
                return ExitCode::from(2);
            }
        },
        _ => {
            eprintln!("focusd-uvc-camera: {USAGE}");
            return ExitCode::from(2);
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("focusd-uvc-camera: {e:#}");
            ExitCode::FAILURE
        }
    }
}
