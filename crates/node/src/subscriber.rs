//! Stack subscription: event wait, validation, gap counting, survival of daemon restarts.

use std::time::{Duration, Instant};

use focusd_shm_schema::{ServiceNames, StackHeader, StackView, FLAG_CHECKSUM};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use focusd_core::clock::monotonic_nanos;

use crate::error::detail;
use crate::ipc::{service_name, termination_requested, Ipc};
use crate::stats::RateLimiter;
use crate::OpenError;

/// Why a consumer stopped.
#[derive(Debug, thiserror::Error)]
pub enum ConsumerError {
    /// SIGTERM or SIGINT arrived: shut down cleanly.
    #[error("termination requested (SIGTERM/SIGINT)")]
    Terminated,
    /// iceoryx2 failed in a way retrying cannot fix.
    #[error("shared-memory service {service} failed: {detail}")]
    Ipc {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
}

/// Figures a subscriber keeps; published by its process on its stats service. Every message
/// counts in exactly one of `received`, `malformed` and `checksum_mismatches`; `missed` counts
/// sequence numbers that never arrived at all. All saturate.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SubscriberCounters {
    /// Valid stacks received.
    pub received: u64,
    /// Stacks missed: sequence gaps from the same publisher (the subscriber's buffer
    /// overflowed and the oldest was replaced, or the daemon dropped them), not counting the
    /// messages that arrived but were refused.
    pub missed: u64,
    /// Times a new publisher (a restarted daemon) appeared.
    pub publisher_restarts: u64,
    /// Messages rejected by `validate()`.
    pub malformed: u64,
    /// Messages whose payload does not match the CRC-32 their header carries
    /// (`FLAG_CHECKSUM`); refused.
    pub checksum_mismatches: u64,
    /// Sequence numbers that went backwards within one publisher.
    pub sequence_regressions: u64,
    /// Sequence numbers that jumped forward by more than [`MAX_GAP`] within one publisher
    /// (counted here, not as missed: no publisher drops that many).
    pub sequence_jumps: u64,
    /// Times the subscriber (re)connected to the stack service.
    pub connects: u64,
    /// Valid stacks (counted in `received` too) passed over because a newer one had arrived
    /// by the time the consumer was ready for the next ([`StackSubscriber::next_latest`]).
    pub superseded: u64,
}

impl SubscriberCounters {
    /// The counters every stack consumer publishes, under the names `focusctl status` shows.
    #[must_use]
    pub fn stats_entries(&self) -> Vec<(&'static str, f64)> {
        #[expect(clippy::cast_precision_loss, reason = "counters stay far below 2^52")]
        let f = |v: u64| v as f64;
        vec![
            ("stacks_received", f(self.received)),
            ("stacks_missed", f(self.missed)),
            ("stacks_superseded", f(self.superseded)),
            ("publisher_restarts", f(self.publisher_restarts)),
            ("malformed", f(self.malformed)),
            ("checksum_mismatches", f(self.checksum_mismatches)),
            ("sequence_regressions", f(self.sequence_regressions)),
            ("sequence_jumps", f(self.sequence_jumps)),
        ]
    }
}

/// The largest forward jump of the sequence counted as missed stacks (about nine hours of
/// stacks at 30 Hz); larger ones are [`SubscriberCounters::sequence_jumps`].
pub const MAX_GAP: u64 = 1 << 20;

/// Sequence bookkeeping of one stream, free of I/O: what a valid message's sequence says
/// about the stacks before it.
#[derive(Debug, Clone, Default)]
struct Sequence {
    last: Option<u64>,
    refused_since: u64,
}

impl Sequence {
    /// A message was refused (malformed or failing its checksum): it is no missed stack.
    fn refused(&mut self) {
        self.refused_since = self.refused_since.saturating_add(1);
    }

    /// A valid message with sequence `seq`; a new publisher starts counting afresh. Returns the
    /// stacks missed just before it.
    fn valid(&mut self, seq: u64, new_publisher: bool, c: &mut SubscriberCounters) -> u64 {
        let refused = std::mem::take(&mut self.refused_since);
        let missed = match self.last {
            Some(last) if !new_publisher => {
                if seq <= last {
                    c.sequence_regressions = c.sequence_regressions.saturating_add(1);
                    0
                } else {
                    let gap = seq - last - 1;
                    if gap > MAX_GAP {
                        c.sequence_jumps = c.sequence_jumps.saturating_add(1);
                        0
                    } else {
                        gap.saturating_sub(refused)
                    }
                }
            }
            _ => 0,
        };
        c.missed = c.missed.saturating_add(missed);
        c.received = c.received.saturating_add(1);
        self.last = Some(seq);
        missed
    }
}

/// One received, validated stack. Holds the shared-memory sample: drop it promptly, since
/// each subscriber may hold only `publish.subscriber-borrowed` at once.
#[derive(Debug)]
pub struct ReceivedStack {
    sample: Sample<Ipc, [u8], StackHeader>,
    /// `CLOCK_MONOTONIC` ns when it was taken from the queue.
    pub received_nanos: u64,
    /// Stacks missed just before this one (sequence gap).
    pub missed_before: u64,
}

impl ReceivedStack {
    /// The validated view (header, slices, depth, ground truth).
    ///
    /// # Panics
    /// Never: the sample was validated when received and shared memory is read-only here.
    #[must_use]
    pub fn view(&self) -> StackView<'_> {
        match StackView::new(self.sample.user_header(), self.sample.payload()) {
            Ok(v) => v,
            Err(e) => unreachable!("validated at receive time: {e}"),
        }
    }

    /// The header.
    #[must_use]
    pub fn header(&self) -> &StackHeader {
        self.sample.user_header()
    }
}

/// The subscriber and the event listener of a connected [`StackSubscriber`].
type StackPorts = (Subscriber<Ipc, [u8], StackHeader>, Listener<Ipc>);

/// Subscribes to `{prefix}/stack`, waiting on `{prefix}/stack/ready` instead of spinning.
///
/// If the daemon is not running yet, [`StackSubscriber::next`] keeps trying to connect; if it
/// dies and restarts, the subscriber keeps receiving from the new one and counts a
/// publisher restart.
#[derive(Debug)]
pub struct StackSubscriber {
    /// The stack service (or the slice service).
    service: String,
    /// The event it waits on.
    ready: String,
    buffer: usize,
    port: Option<StackPorts>,
    not_connected: Option<String>,
    origin: Option<String>,
    sequence: Sequence,
    counters: SubscriberCounters,
    malformed_log: RateLimiter,
    connect_log: RateLimiter,
    /// Stacks the service lets this subscriber hold at once.
    max_borrowed: usize,
    /// When [`StackSubscriber::poll`] last tried to connect.
    last_attempt: Option<Instant>,
}

/// What [`StackSubscriber::next`] produced.
#[derive(Debug)]
pub enum Next {
    /// A stack.
    Stack(ReceivedStack),
    /// Nothing within the timeout.
    Idle,
}

impl StackSubscriber {
    /// A subscriber on `names`' stack service with a queue of `buffer` stacks.
    #[must_use]
    pub fn new(names: &ServiceNames, buffer: usize) -> Self {
        Self::on(names.stack(), names.stack_ready(), buffer)
    }

    /// A subscriber on `names`' slice service (each slice of a sweep as it is captured, a
    /// one-slice stack message; see `focusd_shm_schema`), read with
    /// [`StackSubscriber::poll`] beside a stack subscriber made
    /// [`StackSubscriber::waking_on_slices`].
    #[must_use]
    pub fn slices(names: &ServiceNames, buffer: usize) -> Self {
        Self::on(names.slice(), names.slice_ready(), buffer)
    }

    /// Waits on `{prefix}/slice/ready` instead of `{prefix}/stack/ready`: the daemon notifies
    /// it after every stack and every slice, so [`StackSubscriber::next`] also returns
    /// ([`Next::Idle`]) when a slice arrived.
    #[must_use]
    pub fn waking_on_slices(mut self, names: &ServiceNames) -> Self {
        self.ready = names.slice_ready();
        self
    }

    fn on(service: String, ready: String, buffer: usize) -> Self {
        Self {
            service,
            ready,
            buffer: buffer.max(1),
            port: None,
            not_connected: None,
            origin: None,
            sequence: Sequence::default(),
            counters: SubscriberCounters::default(),
            malformed_log: RateLimiter::new(Duration::from_secs(5)),
            connect_log: RateLimiter::new(Duration::from_secs(10)),
            max_borrowed: 1,
            last_attempt: None,
        }
    }

    /// Counters so far.
    #[must_use]
    pub fn counters(&self) -> SubscriberCounters {
        self.counters
    }

    /// Whether connected to the stack service.
    #[must_use]
    pub fn is_connected(&self) -> bool {
        self.port.is_some()
    }

    /// Why the subscriber is not connected, as a sentence: after [`StackSubscriber::next`]
    /// returned [`Next::Idle`] without a connection.
    #[must_use]
    pub fn not_connected_because(&self) -> Option<&str> {
        self.not_connected.as_deref()
    }

    fn connect(&mut self, node: &Node<Ipc>) -> Result<(), OpenError> {
        use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as E;
        let stack = self.service.clone();
        // iceoryx2 writes a connection segment into /dev/shm while connecting; on a full one
        // that write would be a SIGBUS. Wait for room instead (and say so).
        if let Some(free) = crate::ipc::shm_free_bytes() {
            if free < crate::ipc::CONNECT_SHM_BYTES {
                return Err(OpenError::Service {
                    service: stack,
                    detail: format!(
                        "{} has only {free} bytes free, too little to connect; free some of it",
                        crate::ipc::SHM_DIR
                    ),
                });
            }
        }
        let svc = node
            .service_builder(&service_name(&stack)?)
            .publish_subscribe::<[u8]>()
            .user_header::<StackHeader>()
            .open()
            .map_err(|e| OpenError::Service {
                service: stack.clone(),
                detail: match e {
                    E::DoesNotExist => "it does not exist: is focusd running on this prefix and iceoryx2 root?".into(),
                    E::IncompatibleTypes | E::IncompatibleMessagingPattern | E::IncompatibleAttributes => format!(
                        "it exists but carries something else than focusd stacks ({e:?}): another program uses this publish.prefix; give focusd another one"
                    ),
                    E::InsufficientPermissions => "it belongs to another user: run as the user focusd runs as (sudo -u focusd …) or as root".into(),
                    E::ExceedsMaxNumberOfNodes => "it admits no more processes: stop one of its readers".into(),
                    other => detail(other),
                },
            })?;
        // Ask for no more than the daemon configured (publish.subscriber-buffer).
        let max = svc.static_config().subscriber_max_buffer_size();
        self.max_borrowed = svc.static_config().subscriber_max_borrowed_samples();
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(self.buffer.min(max))
            .create()
            .map_err(|e| OpenError::Port {
                role: "subscribe to",
                service: stack.clone(),
                detail: detail(e),
                hint: "; it admits no more subscribers (publish.max-subscribers of the daemon): stop one of its readers or raise the key",
            })?;
        let ready = self.ready.clone();
        let listener = node
            .service_builder(&service_name(&ready)?)
            .event()
            .open_or_create()
            .map_err(|e| OpenError::Service {
                service: ready.clone(),
                detail: detail(e),
            })?
            .listener_builder()
            .create()
            .map_err(|e| OpenError::Port {
                role: "listen on",
                service: ready.clone(),
                detail: detail(e),
                hint: "",
            })?;
        self.port = Some((subscriber, listener));
        self.counters.connects += 1;
        Ok(())
    }

    /// Waits up to `timeout` for the next valid stack.
    ///
    /// # Errors
    /// [`ConsumerError::Terminated`] on SIGTERM/SIGINT.
    pub fn next(&mut self, node: &Node<Ipc>, timeout: Duration) -> Result<Next, ConsumerError> {
        if termination_requested(node) {
            return Err(ConsumerError::Terminated);
        }
        if self.port.is_none() {
            if let Err(e) = self.connect(node) {
                if self.connect_log.allow().is_some() {
                    tracing::info!(
                        connected_before = self.counters.connects,
                        "waiting for the stack service: {e}"
                    );
                }
                self.not_connected = Some(e.to_string());
                crate::ipc::wait(node, timeout.min(Duration::from_millis(100)))
                    .map_err(|_| ConsumerError::Terminated)?;
                return Ok(Next::Idle);
            }
            self.not_connected = None;
        }
        if let Some(s) = self.try_receive()? {
            return Ok(Next::Stack(s));
        }
        if let Some((_, listener)) = &self.port {
            // Wake on the daemon's event; a timeout just means no stack yet. iceoryx2 0.10
            // treats a zero timeout as "wait forever", so a zero timeout only polls.
            if timeout.is_zero() {
                let _ = listener.try_wait(|_| {});
            } else {
                let _ = listener.timed_wait(|_| {}, timeout);
            }
        }
        if termination_requested(node) {
            return Err(ConsumerError::Terminated);
        }
        Ok(self.try_receive()?.map_or(Next::Idle, Next::Stack))
    }

    /// The next valid message already waiting, without blocking; while not connected it
    /// tries to connect at most once a second, quietly (a daemon in rolling mode or with
    /// `publish.slices = false` has no slice service, and nothing is wrong).
    ///
    /// # Errors
    /// When the subscription fails.
    pub fn poll(&mut self, node: &Node<Ipc>) -> Result<Option<ReceivedStack>, ConsumerError> {
        if self.port.is_none() {
            if self
                .last_attempt
                .is_some_and(|t| t.elapsed() < Duration::from_secs(1))
            {
                return Ok(None);
            }
            self.last_attempt = Some(Instant::now());
            if let Err(e) = self.connect(node) {
                self.not_connected = Some(e.to_string());
                return Ok(None);
            }
            self.not_connected = None;
        }
        self.try_receive()
    }

    /// [`StackSubscriber::next`], then the newest of the stacks already waiting behind it:
    /// latest wins. Each one passed over is counted in
    /// [`SubscriberCounters::superseded`]. A consumer slower than the daemon thus always
    /// works on the freshest stack instead of the oldest in its queue. Needs the service to
    /// let a subscriber hold two stacks (`publish.subscriber-borrowed` ≥ 2, the default);
    /// with one it is [`StackSubscriber::next`].
    ///
    /// # Errors
    /// [`ConsumerError::Terminated`] on SIGTERM/SIGINT.
    pub fn next_latest(
        &mut self,
        node: &Node<Ipc>,
        timeout: Duration,
    ) -> Result<Next, ConsumerError> {
        let mut next = self.next(node, timeout)?;
        if let Next::Stack(current) = &mut next {
            while self.max_borrowed >= 2 {
                let Some(newer) = self.try_receive()? else {
                    break;
                };
                self.counters.superseded = self.counters.superseded.saturating_add(1);
                *current = newer;
            }
        }
        Ok(next)
    }

    fn try_receive(&mut self) -> Result<Option<ReceivedStack>, ConsumerError> {
        loop {
            let Some((subscriber, _)) = &self.port else {
                return Ok(None);
            };
            let sample = match subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return Ok(None),
                Err(e) => {
                    return Err(ConsumerError::Ipc {
                        service: self.service.clone(),
                        detail: detail(e),
                    })
                }
            };
            let received_nanos = monotonic_nanos();
            let h = sample.user_header();
            if let Err(e) = StackView::new(h, sample.payload()) {
                self.counters.malformed = self.counters.malformed.saturating_add(1);
                self.sequence.refused();
                self.log_malformed(&e.to_string());
                continue;
            }
            if h.flags & FLAG_CHECKSUM != 0 {
                let crc = crc32fast::hash(sample.payload());
                if crc != h.payload_crc32 {
                    self.counters.checksum_mismatches =
                        self.counters.checksum_mismatches.saturating_add(1);
                    self.sequence.refused();
                    self.log_malformed(&format!(
                        "stack {} fails its checksum (payload CRC-32 {crc:08x}, header says {:08x}): \
                         the payload changed after it was sent",
                        h.sequence, h.payload_crc32
                    ));
                    continue;
                }
            }
            let origin = format!("{:?}", sample.origin());
            let seq = h.sequence;
            let new_publisher = self.origin.as_ref().is_some_and(|o| *o != origin);
            if new_publisher {
                self.counters.publisher_restarts =
                    self.counters.publisher_restarts.saturating_add(1);
                tracing::warn!(
                    sequence = seq,
                    "the stack publisher changed (daemon restarted); continuing with its stacks"
                );
            }
            let missed_before = self.sequence.valid(seq, new_publisher, &mut self.counters);
            self.origin = Some(origin);
            return Ok(Some(ReceivedStack {
                sample,
                received_nanos,
                missed_before,
            }));
        }
    }

    fn log_malformed(&mut self, e: &str) {
        if let Some(suppressed) = self.malformed_log.allow() {
            tracing::warn!(
                suppressed,
                malformed = self.counters.malformed,
                checksum_mismatches = self.counters.checksum_mismatches,
                "dropped a stack message: {e}"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(events: &[(Option<u64>, bool)]) -> SubscriberCounters {
        // (Some(seq), new publisher) for a valid message, (None, _) for a refused one.
        let mut s = Sequence::default();
        let mut c = SubscriberCounters::default();
        for &(seq, new) in events {
            match seq {
                Some(q) => {
                    s.valid(q, new, &mut c);
                }
                None => s.refused(),
            }
        }
        c
    }

    #[test]
    fn gaps_are_missed_but_refused_messages_are_not() {
        let c = run(&[
            (Some(0), false),
            (Some(3), false),
            (None, false),
            (Some(5), false),
        ]);
        // 1 and 2 never arrived; 4 arrived malformed.
        assert_eq!((c.received, c.missed), (3, 2));
    }

    #[test]
    fn a_huge_jump_and_a_regression_are_counted_apart_from_missed() {
        let c = run(&[
            (Some(10), false),
            (Some(1 << 62), false),
            (Some(3), false),
            (Some(4), false),
        ]);
        assert_eq!(
            (c.missed, c.sequence_jumps, c.sequence_regressions),
            (0, 1, 1)
        );
        let restart = run(&[(Some(100), false), (Some(0), true), (Some(1), false)]);
        assert_eq!(
            (restart.missed, restart.sequence_regressions),
            (0, 0),
            "a restarted daemon starts again at 0"
        );
    }
}
