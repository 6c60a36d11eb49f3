//! Statistics publication and rate-limited logging.

use std::time::{Duration, Instant};

use focusd_shm_schema::{ServiceNames, StatsMessage};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;

use focusd_core::clock::monotonic_nanos;

use crate::error::detail;
use crate::ipc::{service_name, Ipc};
use crate::{OpenError, SendError};

/// Publishes a process's named counters on `{prefix}/stats/{name}`. The service keeps the
/// latest message as history, so `focusctl status` sees it as soon as it subscribes.
#[derive(Debug)]
pub struct StatsPublisher {
    name: String,
    publisher: Publisher<Ipc, StatsMessage, ()>,
    started: Instant,
}

impl StatsPublisher {
    /// Creates (or opens) the stats service for process `name`.
    ///
    /// # Errors
    /// [`OpenError`] naming the service when iceoryx2 refuses.
    pub fn new(node: &Node<Ipc>, names: &ServiceNames, name: &str) -> Result<Self, OpenError> {
        let svc_name = names.stats(name)?;
        let publisher = node
            .service_builder(&service_name(&svc_name)?)
            .publish_subscribe::<StatsMessage>()
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .max_subscribers(16)
            .open_or_create()
            .map_err(|e| OpenError::Service {
                service: svc_name.clone(),
                detail: detail(e),
            })?
            .publisher_builder()
            .create()
            .map_err(|e| OpenError::Port {
                role: "publish on",
                service: svc_name.clone(),
                detail: detail(e),
                hint: "",
            })?;
        Ok(Self {
            name: name.to_owned(),
            publisher,
            started: Instant::now(),
        })
    }

    /// Sends one message with `entries`.
    ///
    /// # Errors
    /// [`SendError::Send`] when the send fails.
    pub fn publish(&self, entries: &[(&str, f64)]) -> Result<(), SendError> {
        let mut m = StatsMessage::new(&self.name, entries);
        m.process_id = std::process::id();
        m.timestamp_nanos = monotonic_nanos();
        m.uptime_s = self.started.elapsed().as_secs_f64();
        self.publisher
            .send_copy(m)
            .map(|_| ())
            .map_err(|e| SendError::Send {
                service: self.publisher_service(),
                detail: detail(e),
            })
    }

    fn publisher_service(&self) -> String {
        format!("the stats service of {}", self.name)
    }
}

/// A depth producer's running score against the stacks' ground truth (the simulator's), as
/// every producer publishes it: `gt_abs_rel` (the last map), `gt_abs_rel_mean` and
/// `gt_coverage_mean` (over the maps scored so far). A map with nothing to score (no valid
/// truth under it) is left out rather than turning the means into NaN.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TruthScores {
    maps: u64,
    last_abs_rel: f64,
    abs_rel_sum: f64,
    coverage_sum: f64,
}

impl TruthScores {
    /// Adds one map's score.
    pub fn record(&mut self, s: &focusd_core::depthmap::Score) {
        if s.abs_rel.is_finite() {
            self.maps += 1;
            self.last_abs_rel = s.abs_rel;
            self.abs_rel_sum += s.abs_rel;
            self.coverage_sum += s.coverage;
        }
    }

    /// The statistics entries; none before the first scored map.
    #[must_use]
    pub fn entries(&self) -> Vec<(&'static str, f64)> {
        if self.maps == 0 {
            return Vec::new();
        }
        #[expect(clippy::cast_precision_loss, reason = "a map count")]
        let n = self.maps as f64;
        vec![
            ("gt_abs_rel", self.last_abs_rel),
            ("gt_abs_rel_mean", self.abs_rel_sum / n),
            ("gt_coverage_mean", self.coverage_sum / n),
        ]
    }
}

/// Lets an event through at most once per interval and counts what it held back, so a
/// per-frame warning cannot flood the journal.
#[derive(Debug, Clone)]
pub struct RateLimiter {
    interval: Duration,
    last: Option<Instant>,
    suppressed: u64,
}

impl RateLimiter {
    /// At most once per `interval`.
    #[must_use]
    pub fn new(interval: Duration) -> Self {
        Self {
            interval,
            last: None,
            suppressed: 0,
        }
    }

    /// `Some(n)` when the event may be logged now (`n` = events held back since the last one),
    /// `None` when it must be suppressed.
    pub fn allow(&mut self) -> Option<u64> {
        let now = Instant::now();
        match self.last {
            Some(t) if now.duration_since(t) < self.interval => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last = Some(now);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_scores_leave_out_maps_with_nothing_to_score() {
        use focusd_core::depthmap::Score;
        let mut t = TruthScores::default();
        assert!(t.entries().is_empty());
        let score = |abs_rel, coverage| Score {
            abs_rel,
            coverage,
            ..Score::default()
        };
        t.record(&score(0.2, 0.5));
        t.record(&score(f64::NAN, 0.0));
        t.record(&score(0.4, 1.0));
        let e = t.entries();
        assert_eq!(e[0], ("gt_abs_rel", 0.4));
        assert!(
            (e[1].1 - 0.3).abs() < 1e-12 && (e[2].1 - 0.75).abs() < 1e-12,
            "{e:?}"
        );
    }

    #[test]
    fn rate_limiter_counts_what_it_suppresses() {
        let mut r = RateLimiter::new(Duration::from_hours(1));
        assert_eq!(r.allow(), Some(0));
        assert_eq!(r.allow(), None);
        assert_eq!(r.allow(), None);
        r.last = Some(Instant::now().checked_sub(Duration::from_hours(2)).unwrap());
        assert_eq!(r.allow(), Some(2));
    }
}
