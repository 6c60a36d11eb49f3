//! `focus-ros2`: focusd's depth maps and obstacle scans on the robot's ROS 2 graph.
//!
//! For every `[[ros2.sources]]` entry it reads `{prefix}/depth/{method}` and
//! `{prefix}/obstacles/{method}` from shared memory and publishes, over DDS (`RustDDS`: no ROS
//! installation), `sensor_msgs/msg/Image` (`32FC1` metres), its `sensor_msgs/msg/CameraInfo`,
//! a `sensor_msgs/msg/LaserScan` from the obstacle bands and optionally the confidence image;
//! once at start, `/tf_static` (`frame-id → optical-frame-id`, and the configured mount).
//! The conventions are in `focus_ros2::convert`.
//!
//! Only the newest depth map waiting is sent (older ones are counted as superseded): a robot
//! avoiding obstacles wants the freshest. Every message is stamped with the middle of its
//! sweep on the wall clock (`CLOCK_REALTIME`, the offset to focusd's `CLOCK_MONOTONIC`
//! measured every second), and the statistics say how old that stamp was when sent — Nav2's
//! collision monitor ignores a source whose stamps are older than its `source_timeout`.
//!
//! Statistics on `{prefix}/stats/focus-ros2`; READY and WATCHDOG to systemd; SIGTERM stops it
//! with exit 0. Exit codes are `focusd_node::process`'s: 2 for a bad `[ros2]` section, 1 when
//! DDS cannot be set up (no network interface that takes multicast, say).
#![forbid(unsafe_code)]

mod bus;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::anyhow;
use clap::Parser;
use focus_ros2::convert::{self, ScanSkip};
use focus_ros2::msg::{CameraInfo, Header, Image, LaserScan, TfMessage};
use focusd_core::clock::{monotonic_nanos, realtime_nanos, RealtimeOffset};
use focusd_core::config::{Config, Ros2Config, Ros2Source};
use focusd_node::ipc::{termination_requested, IpcNode};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{
    systemd, ConsumerError, DepthSubscriber, Next, ObstacleSubscriber, RateLimiter,
    StackSubscriber, StatsPublisher, SubscriberCounters,
};
use focusd_shm_schema::{DepthHeader, DepthView, ObstacleScan, ServiceNames};
use ros2_client::qos::{Durability, History, QosProfile, WhenFull};

use crate::bus::{Bus, Outlet};

#[derive(Debug, Parser)]
#[command(
    name = "focus-ros2",
    version,
    about = "focusd's depth maps and obstacle scans as ROS 2 topics (DDS, no ROS installation)"
)]
struct Cli {
    /// Configuration file; without it, /etc/focusd/focusd.toml if present, else defaults.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long)]
    prefix: Option<String>,
    /// Override ros2.domain-id.
    #[arg(long)]
    domain_id: Option<u16>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // RustDDS logs every discovery step at info and every datagram over 1500 bytes at warn.
    process::main("info,rustdds=error", || {
        let mut cfg = process::load_config(cli.config.as_deref(), cli.prefix.as_deref())?;
        if let Some(d) = cli.domain_id {
            cfg.ros2.domain_id = d;
            cfg.validate().or_exit(Exit::Config)?;
        }
        run(&cfg)
    })
}

/// Counters of one source, reported in the statistics.
#[derive(Debug, Default)]
struct Counts {
    depth_received: u64,
    depth_superseded: u64,
    /// Depth maps and scans dropped as malformed.
    malformed: u64,
    images_sent: u64,
    scans_sent: u64,
    scans_unmatched: u64,
    scans_no_angles: u64,
    send_failed: u64,
    /// Wall-clock age of the last image's stamp when it was sent, ms.
    image_stamp_age_ms: f64,
    /// The largest such age since the start, ms.
    image_stamp_age_max_ms: f64,
    /// Wall-clock age of the last scan's stamp when it was sent, ms.
    scan_stamp_age_ms: f64,
    /// Depth published on shared memory → image sent on DDS, last, ms.
    bridge_ms: f64,
}

/// One depth producer and its topics.
struct Source {
    cfg: Ros2Source,
    /// The scan's frame (the camera's body frame).
    body_frame: String,
    depth: Option<DepthSubscriber>,
    obstacles: Option<ObstacleSubscriber>,
    image: Outlet<Image>,
    info: Outlet<CameraInfo>,
    scan: Option<Outlet<LaserScan>>,
    confidence: Option<Outlet<Image>>,
    /// Headers of the last depth maps sent, newest last: what a scan is matched with.
    recent: VecDeque<DepthHeader>,
    /// The source sequence of the last scan handled.
    last_scan_sequence: Option<u64>,
    counts: Counts,
    warn: RateLimiter,
}

/// Depth headers kept to match scans with.
const RECENT: usize = 8;

/// How long a depth map waits for its scan before the image goes out.
const SCAN_WAIT: Duration = Duration::from_millis(3);

fn age_ms(stamp: focus_ros2::msg::Time) -> f64 {
    #[expect(clippy::cast_precision_loss, reason = "milliseconds of age")]
    let ms = (realtime_nanos() - stamp.unix_nanos()) as f64 / 1e6;
    ms
}

fn ms_since(t_nanos: u64) -> f64 {
    #[expect(clippy::cast_precision_loss, reason = "milliseconds")]
    let ms = monotonic_nanos().saturating_sub(t_nanos) as f64 / 1e6;
    ms
}

impl Source {
    fn new(cfg: &Ros2Source, body_frame: &str, dds: &mut Bus) -> Result<Self, Failure> {
        let qos = dds.qos().clone();
        let optional = |t: &str| (!t.is_empty()).then(|| t.to_owned());
        let scan = match optional(&cfg.scan_topic) {
            Some(t) => Some(dds.publisher(&t, &qos)?),
            None => None,
        };
        let confidence = match optional(&cfg.confidence_topic) {
            Some(t) => Some(dds.publisher(&t, &qos)?),
            None => None,
        };
        Ok(Self {
            cfg: cfg.clone(),
            body_frame: body_frame.to_owned(),
            depth: None,
            obstacles: None,
            image: dds.publisher(&cfg.depth_topic, &qos)?,
            info: dds.publisher(&cfg.camera_info_topic, &qos)?,
            scan,
            confidence,
            recent: VecDeque::with_capacity(RECENT),
            last_scan_sequence: None,
            counts: Counts::default(),
            warn: RateLimiter::new(Duration::from_secs(5)),
        })
    }

    fn warn(&mut self, what: &str) {
        if let Some(suppressed) = self.warn.allow() {
            tracing::warn!(method = %self.cfg.method, suppressed, "{what}");
        }
    }

    /// Opens the producer's services once it has created them.
    fn connect(&mut self, node: &IpcNode, names: &ServiceNames) {
        if self.depth.is_none() {
            if let Ok(d) = DepthSubscriber::open(node, names, &self.cfg.method) {
                tracing::info!(method = %self.cfg.method, "depth producer found");
                self.depth = Some(d);
            }
        }
        if self.obstacles.is_none() && self.scan.is_some() {
            self.obstacles = ObstacleSubscriber::open(node, names, &self.cfg.method).ok();
        }
    }

    /// Waits up to `timeout` for depth maps and scans, and sends what came.
    fn poll(&mut self, cfg: &Ros2Config, clock: &RealtimeOffset, timeout: Duration) {
        let Some(sub) = &self.depth else {
            std::thread::sleep(timeout);
            return;
        };
        // The newest waiting map; the ones before it are superseded.
        let mut newest = None;
        let mut wait = timeout;
        loop {
            match sub.next(wait) {
                Ok(Some(s)) => {
                    self.counts.depth_received += 1;
                    if newest.replace(s).is_some() {
                        self.counts.depth_superseded += 1;
                    }
                    wait = Duration::ZERO;
                }
                Ok(None) => break,
                Err(e) => {
                    self.counts.malformed += 1;
                    self.warn(&format!("{e}"));
                    break;
                }
            }
        }
        if let Some(sample) = newest {
            // `next` validated it.
            if let Ok(view) = DepthView::new(sample.user_header(), sample.payload()) {
                self.send_depth(cfg, clock, &view);
            }
        }
        self.drain_scans(clock);
    }

    fn send_depth(&mut self, cfg: &Ros2Config, clock: &RealtimeOffset, view: &DepthView<'_>) {
        let h = *view.header();
        if self.recent.len() == RECENT {
            self.recent.pop_front();
        }
        self.recent.push_back(h);
        // The producer sends the map's scan right after the map: wait for it briefly, and send
        // it first, as the avoidance loop's smaller, more urgent message.
        if self.scan.is_some() && self.obstacles.is_some() {
            let deadline = Instant::now() + SCAN_WAIT;
            loop {
                self.drain_scans(clock);
                if self.last_scan_sequence == Some(h.source_sequence) || Instant::now() >= deadline
                {
                    break;
                }
                std::thread::sleep(Duration::from_micros(100));
            }
        }
        let stamp = convert::stamp(&h, clock);
        let header = Header {
            stamp,
            frame_id: cfg.optical_frame_id.clone(),
        };
        let (depth, conf) = (view.depth_m(), view.confidence());
        let image = convert::depth_image(header.clone(), &h, depth, conf, cfg.invalid_depth);
        let info = convert::camera_info(header.clone(), &h);
        let age = age_ms(stamp);
        let sent = self.image.publish(image).is_ok();
        let sent = self.info.publish(info).is_ok() && sent;
        if let Some(p) = &self.confidence {
            let c = convert::confidence_image(header, &h, conf);
            if p.publish(c).is_err() {
                self.counts.send_failed += 1;
            }
        }
        if sent {
            let c = &mut self.counts;
            c.images_sent += 1;
            c.image_stamp_age_ms = age;
            c.image_stamp_age_max_ms = c.image_stamp_age_max_ms.max(age);
            c.bridge_ms = ms_since(h.published_nanos);
        } else {
            self.counts.send_failed += 1;
            self.warn("a depth image or camera info could not be sent (a reliable subscriber's queue is full)");
        }
    }

    /// Sends every waiting scan whose depth map has been seen; a scan of a map never seen is
    /// dropped and counted.
    fn drain_scans(&mut self, clock: &RealtimeOffset) {
        let (Some(sub), Some(_)) = (&self.obstacles, &self.scan) else {
            return;
        };
        let mut scans: Vec<ObstacleScan> = Vec::new();
        loop {
            match sub.try_next() {
                Ok(Some(s)) => scans.push(s),
                Ok(None) => break,
                Err(e) => {
                    self.counts.malformed += 1;
                    self.warn(&format!("{e}"));
                    break;
                }
            }
        }
        for s in scans {
            self.send_scan(clock, &s);
        }
    }

    fn send_scan(&mut self, clock: &RealtimeOffset, s: &ObstacleScan) {
        let Some(h) = self
            .recent
            .iter()
            .rev()
            .find(|h| h.source_sequence == s.source_sequence)
            .copied()
        else {
            self.counts.scans_unmatched += 1;
            return;
        };
        self.last_scan_sequence = Some(s.source_sequence);
        let Some(publisher) = &self.scan else {
            return;
        };
        let stamp = convert::stamp(&h, clock);
        let header = Header {
            stamp,
            frame_id: self.body_frame.clone(),
        };
        match convert::laser_scan(header, &h, s, self.cfg.scan_intensities) {
            Ok(scan) => {
                let age = age_ms(stamp);
                if publisher.publish(scan).is_ok() {
                    self.counts.scans_sent += 1;
                    self.counts.scan_stamp_age_ms = age;
                } else {
                    self.counts.send_failed += 1;
                }
            }
            Err(ScanSkip::NoAngles | ScanSkip::NoBands) => {
                self.counts.scans_no_angles += 1;
                self.warn(
                    "an obstacle scan has no angles (the depth map carries no intrinsics): \
                     give the camera intrinsics ([camera] intrinsics-file) to get a LaserScan",
                );
            }
        }
    }

    fn stats(&self, out: &mut Vec<(String, f64)>) {
        prefixed(out, &self.cfg.method, &Self::stats_rows(&self.counts));
    }

    fn stats_rows(c: &Counts) -> [(&'static str, f64); 12] {
        #[expect(clippy::cast_precision_loss, reason = "counters as statistics")]
        let rows = [
            ("received", c.depth_received as f64),
            ("superseded", c.depth_superseded as f64),
            ("malformed", c.malformed as f64),
            ("images_sent", c.images_sent as f64),
            ("scans_sent", c.scans_sent as f64),
            ("scans_unmatched", c.scans_unmatched as f64),
            ("scans_no_angles", c.scans_no_angles as f64),
            ("send_failed", c.send_failed as f64),
            ("image_age_ms", c.image_stamp_age_ms),
            ("image_age_max_ms", c.image_stamp_age_max_ms),
            ("scan_age_ms", c.scan_stamp_age_ms),
            ("bridge_ms", c.bridge_ms),
        ];
        rows
    }
}

/// Each stack's sharpest slice as an image, with its camera info (`[ros2] image-topic`).
struct SliceImages {
    sub: StackSubscriber,
    image: Outlet<Image>,
    info: Option<Outlet<CameraInfo>>,
    frame_id: String,
    sent: u64,
    failed: u64,
    stamp_age_ms: f64,
    warn: RateLimiter,
}

impl SliceImages {
    fn new(cfg: &Config, names: &ServiceNames, dds: &mut Bus) -> Result<Option<Self>, Failure> {
        let r = &cfg.ros2;
        if r.image_topic.is_empty() {
            return Ok(None);
        }
        let qos = dds.qos().clone();
        let info = if r.image_camera_info_topic.is_empty() {
            None
        } else {
            Some(dds.publisher(&r.image_camera_info_topic, &qos)?)
        };
        Ok(Some(Self {
            sub: StackSubscriber::new(names, cfg.publish.subscriber_buffer),
            image: dds.publisher(&r.image_topic, &qos)?,
            info,
            frame_id: r.optical_frame_id.clone(),
            sent: 0,
            failed: 0,
            stamp_age_ms: 0.0,
            warn: RateLimiter::new(Duration::from_secs(5)),
        }))
    }

    /// Sends the newest waiting stack's sharpest slice, if a stack is waiting.
    fn poll(&mut self, node: &IpcNode, clock: &RealtimeOffset) {
        let stack = match self.sub.next_latest(node, Duration::ZERO) {
            Ok(Next::Stack(s)) => s,
            Ok(Next::Idle) | Err(ConsumerError::Terminated) => return,
            Err(e) => {
                if let Some(suppressed) = self.warn.allow() {
                    tracing::warn!(suppressed, "stack subscription: {e}");
                }
                return;
            }
        };
        let view = stack.view();
        let stamp = convert::stack_stamp(&view, clock);
        let header = Header {
            stamp,
            frame_id: self.frame_id.clone(),
        };
        let Some(image) = convert::sharpest_slice(&view)
            .and_then(|i| convert::slice_image(header.clone(), &view, i))
        else {
            return;
        };
        let h = view.header();
        let info = self.info.as_ref().map(|p| {
            let k = view.intrinsics().map(Into::into).unwrap_or_default();
            (p, convert::camera_info_of(header, h.width, h.height, &k))
        });
        let age = age_ms(stamp);
        let mut ok = self.image.publish(image).is_ok();
        if let Some((p, m)) = info {
            ok = p.publish(m).is_ok() && ok;
        }
        if ok {
            self.sent += 1;
            self.stamp_age_ms = age;
        } else {
            self.failed += 1;
        }
    }

    fn stats(&self, out: &mut Vec<(String, f64)>) {
        let rows = Self::stats_rows(
            &self.sub.counters(),
            self.sent,
            self.failed,
            self.stamp_age_ms,
        );
        prefixed(out, "slices", &rows);
    }

    fn stats_rows(
        c: &SubscriberCounters,
        sent: u64,
        failed: u64,
        age_ms: f64,
    ) -> [(&'static str, f64); 6] {
        #[expect(clippy::cast_precision_loss, reason = "counters as statistics")]
        let rows = [
            ("stacks_received", c.received as f64),
            ("stacks_superseded", c.superseded as f64),
            ("stacks_missed", c.missed as f64),
            ("images_sent", sent as f64),
            ("send_failed", failed as f64),
            ("image_age_ms", age_ms),
        ];
        rows
    }
}

/// The statistic of the wall-clock offset's uncertainty, µs.
const CLOCK_KEY: &str = "clock_uncertainty_us";

/// Appends `rows` as `{prefix}.{key}` statistics. The prefixes are the sources' methods (at
/// most `[ros2]`'s `MAX_SOURCE_METHOD_BYTES`) and `slices`, every key short enough that the
/// whole name fits a statistics key, and `MAX_SOURCES` sources' figures fit one message (the
/// test below checks both).
fn prefixed(out: &mut Vec<(String, f64)>, prefix: &str, rows: &[(&str, f64)]) {
    out.extend(rows.iter().map(|(k, v)| (format!("{prefix}.{k}"), *v)));
}

/// Publishes `/tf_static` (reliable, kept for subscribers that join later).
fn publish_static_transforms(
    dds: &mut Bus,
    cfg: &Ros2Config,
    clock: &RealtimeOffset,
) -> Result<Outlet<TfMessage>, Failure> {
    let qos = QosProfile::publisher_default()
        .reliability(ros2_client::qos::Reliability::Reliable {
            when_full: WhenFull::DEFAULT,
        })
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 });
    let p = dds.publisher::<TfMessage>("/tf_static", &qos)?;
    let now = focus_ros2::msg::Time::from_unix_nanos(clock.to_realtime_nanos(monotonic_nanos()));
    let tf = convert::static_transforms(
        now,
        &cfg.frame_id,
        &cfg.optical_frame_id,
        cfg.static_transform.as_ref(),
    );
    p.publish(tf)
        .map_err(|e| anyhow!("cannot publish /tf_static: {e}"))
        .or_exit(Exit::Runtime)?;
    Ok(p)
}

fn run(cfg: &Config) -> Result<(), Failure> {
    let r = &cfg.ros2;
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let node = process::node("focus-ros2", cfg)?;
    let stats = StatsPublisher::new(&node, &names, "focus-ros2").or_exit(Exit::Ipc)?;
    let mut dds = Bus::open(r)?;
    let mut sources = r
        .sources
        .iter()
        .map(|s| Source::new(s, &r.frame_id, &mut dds))
        .collect::<Result<Vec<_>, _>>()?;
    let mut slices = SliceImages::new(cfg, &names, &mut dds)?;
    let mut clock = RealtimeOffset::measure();
    let _tf = publish_static_transforms(&mut dds, r, &clock)?;
    tracing::info!(
        domain_id = r.domain_id,
        node = %r.node_name,
        sources = ?r.sources.iter().map(|s| s.method.as_str()).collect::<Vec<_>>(),
        "ROS 2 publishers up; waiting for depth maps"
    );
    systemd::ready();
    let interval = Duration::from_millis(cfg.publish.stats_interval_ms);
    let mut last_stats = Instant::now();
    let mut last_connect: Option<Instant> = None;
    #[expect(clippy::cast_possible_truncation, reason = "a handful of sources")]
    let slice = Duration::from_millis(100) / (sources.len().max(1) as u32);
    while !termination_requested(&node) {
        if last_connect.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            last_connect = Some(Instant::now());
            for s in &mut sources {
                s.connect(&node, &names);
            }
        }
        if clock.is_stale(monotonic_nanos()) {
            clock = RealtimeOffset::measure();
        }
        for s in &mut sources {
            s.poll(r, &clock, slice);
        }
        if let Some(s) = &mut slices {
            s.poll(&node, &clock);
        }
        systemd::watchdog();
        if last_stats.elapsed() >= interval {
            last_stats = Instant::now();
            publish_stats(&stats, &sources, slices.as_ref(), &clock);
        }
    }
    systemd::stopping();
    publish_stats(&stats, &sources, slices.as_ref(), &clock);
    for s in &sources {
        let c = &s.counts;
        tracing::info!(
            method = %s.cfg.method,
            received = c.depth_received,
            superseded = c.depth_superseded,
            images = c.images_sent,
            scans = c.scans_sent,
            unmatched = c.scans_unmatched,
            failed = c.send_failed,
            "focus-ros2 stopped"
        );
    }
    Ok(())
}

fn publish_stats(
    stats: &StatsPublisher,
    sources: &[Source],
    slices: Option<&SliceImages>,
    clock: &RealtimeOffset,
) {
    let mut rows = Vec::new();
    for s in sources {
        s.stats(&mut rows);
    }
    if let Some(s) = slices {
        s.stats(&mut rows);
    }
    #[expect(clippy::cast_precision_loss, reason = "microseconds")]
    rows.push((CLOCK_KEY.to_owned(), clock.uncertainty_nanos as f64 / 1e3));
    let entries: Vec<(&str, f64)> = rows.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    if let Err(e) = stats.publish(&entries) {
        tracing::warn!("cannot publish statistics: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use focusd_core::config::{MAX_SOURCES, MAX_SOURCE_METHOD_BYTES};
    use focusd_shm_schema::{StatEntry, MAX_STAT_ENTRIES};

    /// Every figure of the largest configuration fits one statistics message, each name whole.
    #[test]
    fn the_statistics_of_every_source_fit_one_message() {
        let mut rows = Vec::new();
        for i in 0..MAX_SOURCES {
            let method = format!("{i}").repeat(MAX_SOURCE_METHOD_BYTES);
            prefixed(&mut rows, &method, &Source::stats_rows(&Counts::default()));
        }
        let stacks = SubscriberCounters::default();
        prefixed(
            &mut rows,
            "slices",
            &SliceImages::stats_rows(&stacks, 0, 0, 0.0),
        );
        rows.push((CLOCK_KEY.to_owned(), 0.0));
        assert!(rows.len() <= MAX_STAT_ENTRIES, "{} figures", rows.len());
        let key_bytes = StatEntry::default().key.len();
        for (k, _) in &rows {
            assert!(
                k.len() <= key_bytes,
                "`{k}` is longer than {key_bytes} bytes"
            );
        }
    }
}
