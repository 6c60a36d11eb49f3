//! The loop every stack consumer runs: `READY=1`, then stacks in (each validated and counted by
//! the subscriber), a watchdog ping per stack or idle second, statistics every interval, and a
//! clean stop on SIGTERM with a last report.

use std::time::{Duration, Instant};

use crate::ipc::IpcNode;
use crate::process::{Exit, Failure};
use crate::{systemd, ConsumerError, Next, ReceivedStack, StackSubscriber, StatsPublisher};

/// A process that turns stacks into something.
pub trait StackConsumer {
    /// Handles one validated stack; `Err` ends the process.
    ///
    /// # Errors
    /// A failure retrying cannot fix.
    fn process(&mut self, stack: &ReceivedStack) -> Result<(), Failure>;

    /// The figures to publish, the subscriber's counters among them.
    fn stats(&self, sub: &StackSubscriber) -> Vec<(&'static str, f64)>;

    /// Called when the wait ended without a stack (a slice arrived, or a second passed with
    /// nothing); `Err` ends the process.
    ///
    /// # Errors
    /// A failure retrying cannot fix.
    fn idle(&mut self) -> Result<(), Failure> {
        Ok(())
    }

    /// Whether only the newest waiting stack matters
    /// ([`StackSubscriber::next_latest`]: older ones are skipped and counted); otherwise
    /// every buffered stack is processed in order.
    fn latest_wins(&self) -> bool {
        false
    }
}

/// Runs `consumer` on the stacks of `sub` until SIGTERM/SIGINT (`Ok`) or a failure, publishing
/// its statistics on `stats` every `interval` and once more at the end.
///
/// # Errors
/// What `consumer` failed with, or [`Exit::Runtime`] when the subscription fails.
pub fn consume(
    node: &IpcNode,
    sub: &mut StackSubscriber,
    stats: &StatsPublisher,
    interval: Duration,
    consumer: &mut impl StackConsumer,
) -> Result<(), Failure> {
    systemd::ready();
    let mut last_stats = Instant::now();
    let result = loop {
        let next = if consumer.latest_wins() {
            sub.next_latest(node, Duration::from_secs(1))
        } else {
            sub.next(node, Duration::from_secs(1))
        };
        match next {
            Ok(Next::Stack(s)) => {
                if let Err(f) = consumer.process(&s) {
                    break Err(f);
                }
            }
            Ok(Next::Idle) => {
                if let Err(f) = consumer.idle() {
                    break Err(f);
                }
            }
            Err(ConsumerError::Terminated) => break Ok(()),
            Err(e) => break Err(Failure::new(Exit::Runtime, e)),
        }
        systemd::watchdog();
        if last_stats.elapsed() >= interval {
            last_stats = Instant::now();
            if let Err(e) = stats.publish(&consumer.stats(sub)) {
                tracing::warn!("cannot publish statistics: {e}");
            }
        }
    };
    systemd::stopping();
    let _ = stats.publish(&consumer.stats(sub));
    result
}
