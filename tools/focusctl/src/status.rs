//! `focusctl status`.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use focusd_core::config::Config;
use focusd_node::ipc::{iceoryx_config, service_name, Ipc};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_shm_schema::{printable, StatsMessage};
use iceoryx2::prelude::*;

/// Every `{prefix}/stats/{name}` service that exists now.
pub fn stats_services(cfg: &Config) -> Result<Vec<String>> {
    let ice = iceoryx_config(cfg)?;
    let stats_prefix = format!("{}/stats/", cfg.publish.prefix);
    let mut found = Vec::new();
    Ipc::list(&ice, |details| {
        let name = details.static_details.name().to_string();
        if name.starts_with(&stats_prefix)
            && matches!(
                details.static_details.messaging_pattern(),
                iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(_)
            )
        {
            found.push(name);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list iceoryx2 services: {e:?}"))?;
    found.sort();
    Ok(found)
}

/// Subscribes to every stats service and collects one message from each (or times out).
/// What one statistics service said.
#[derive(Debug, Clone)]
pub enum Report {
    /// Its latest message.
    Message(Box<StatsMessage>),
    /// Nothing within the wait.
    Silent,
    /// It cannot be read as focusd statistics (another type, or refused): why.
    Unreadable(String),
}

/// Subscribes to every stats service and collects one message from each (or times out); a
/// service that cannot be read is reported as such, not fatal.
///
/// # Errors
/// When the node cannot be created or the services cannot be listed.
pub fn collect(cfg: &Config, wait: Duration) -> Result<BTreeMap<String, Report>, Failure> {
    let node = process::node(&format!("focusctl-{}", std::process::id()), cfg)?;
    let services = stats_services(cfg).or_exit(Exit::Ipc)?;
    collect_from(&node, &services, wait).or_exit(Exit::Runtime)
}

pub fn collect_from(
    node: &focusd_node::ipc::IpcNode,
    services: &[String],
    wait: Duration,
) -> Result<BTreeMap<String, Report>> {
    let mut subs = Vec::new();
    let mut out: BTreeMap<String, Report> = BTreeMap::new();
    for s in services {
        let sub = node
            .service_builder(&service_name(s)?)
            .publish_subscribe::<StatsMessage>()
            .open()
            .map_err(|e| format!("{e:?}"))
            .and_then(|svc| {
                svc.subscriber_builder()
                    .create()
                    .map_err(|e| format!("{e:?}"))
            });
        match sub {
            Ok(sub) => {
                out.insert(s.clone(), Report::Silent);
                subs.push((s.clone(), sub));
            }
            Err(e) => {
                out.insert(
                    s.clone(),
                    Report::Unreadable(format!(
                        "not focusd statistics ({e}): another program uses this prefix"
                    )),
                );
            }
        }
    }
    let deadline = Instant::now() + wait;
    while Instant::now() < deadline && out.values().any(|r| matches!(r, Report::Silent)) {
        for (name, sub) in &subs {
            while let Ok(Some(sample)) = sub.receive() {
                if sample.is_valid() {
                    out.insert(name.clone(), Report::Message(Box::new(*sample)));
                } else {
                    out.insert(
                        name.clone(),
                        Report::Unreadable("sent a malformed statistics message".into()),
                    );
                }
            }
        }
        if focusd_node::ipc::wait(node, Duration::from_millis(50)).is_err() {
            break;
        }
    }
    Ok(out)
}

pub fn run(cfg: &Config, json: bool, wait_s: f64) -> Result<(), Failure> {
    let wait = crate::seconds("--wait", wait_s)?;
    let all = collect(cfg, wait)?;
    if all.is_empty() {
        return Err(Failure::new(
            Exit::Device,
            anyhow::anyhow!(
                "no focusd process publishes on prefix {:?} (is focusd running? `systemctl \
                 status focusd`; run as the focusd user or root, the shared memory is private)",
                cfg.publish.prefix
            ),
        ));
    }
    if json {
        let v: BTreeMap<String, serde_json::Value> = all
            .iter()
            .map(|(k, r)| {
                let v = match r {
                    Report::Message(m) => {
                        let mut o = serde_json::Map::new();
                        o.insert("pid".into(), m.process_id.into());
                        o.insert("uptime_s".into(), m.uptime_s.into());
                        for (k, v) in m.entries() {
                            o.insert(k, v.into());
                        }
                        serde_json::Value::Object(o)
                    }
                    Report::Silent => serde_json::Value::Null,
                    Report::Unreadable(why) => serde_json::json!({ "error": why }),
                };
                (k.clone(), v)
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&v)
                .context("statistics as JSON")
                .or_exit(Exit::Runtime)?
        );
        return Ok(());
    }
    for (service, r) in &all {
        let service = printable(service);
        match r {
            Report::Silent => {
                println!("{service}: no report within {wait_s} s (process stalled or gone)");
            }
            Report::Unreadable(why) => println!("{service}: cannot be read: {}", printable(why)),
            Report::Message(m) => {
                println!(
                    "{} (pid {}, up {:.0} s)",
                    printable(&m.name()),
                    m.process_id,
                    m.uptime_s
                );
                for (k, v) in m.entries() {
                    println!("  {:<22} {}", printable(&k), format_value(v));
                }
            }
        }
    }
    Ok(())
}

fn format_value(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else {
        format!("{v:.4}")
    }
}
