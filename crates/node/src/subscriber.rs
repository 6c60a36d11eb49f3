//! Stack subscription: event wait, validation, gap counting, survival of daemon restarts.

use std::time::Duration;

use focusd_shm_schema::{ServiceNames, StackError, StackHeader, StackView};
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

/// Figures a subscriber keeps; published by its process on its stats service.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SubscriberCounters {
    /// Valid stacks received.
    pub received: u64,
    /// Stacks missed: sequence gaps from the same publisher (the subscriber's buffer
    /// overflowed and the oldest was replaced, or the daemon dropped them).
    pub missed: u64,
    /// Times a new publisher (a restarted daemon) appeared.
    pub publisher_restarts: u64,
    /// Messages rejected by `validate()`.
    pub malformed: u64,
    /// Times the subscriber (re)connected to the stack service.
    pub connects: u64,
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
    names: ServiceNames,
    buffer: usize,
    port: Option<StackPorts>,
    last: Option<(String, u64)>,
    counters: SubscriberCounters,
    malformed_log: RateLimiter,
    connect_log: RateLimiter,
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
    pub fn new(names: ServiceNames, buffer: usize) -> Self {
        Self {
            names,
            buffer: buffer.max(1),
            port: None,
            last: None,
            counters: SubscriberCounters::default(),
            malformed_log: RateLimiter::new(Duration::from_secs(5)),
            connect_log: RateLimiter::new(Duration::from_secs(10)),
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

    fn connect(&mut self, node: &Node<Ipc>) -> Result<(), OpenError> {
        let stack = self.names.stack();
        let svc = node
            .service_builder(&service_name(&stack)?)
            .publish_subscribe::<[u8]>()
            .user_header::<StackHeader>()
            .open()
            .map_err(|e| OpenError::Service {
                service: stack.clone(),
                detail: detail(e),
            })?;
        // Ask for no more than the daemon configured (publish.subscriber-buffer).
        let max = svc.static_config().subscriber_max_buffer_size();
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(self.buffer.min(max))
            .create()
            .map_err(|e| OpenError::Port {
                role: "subscribe to",
                service: stack.clone(),
                detail: detail(e),
                hint: "",
            })?;
        let ready = self.names.stack_ready();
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
                        service = %self.names.stack(),
                        "waiting for the focusd daemon to create its stack service ({e})"
                    );
                }
                node.wait(timeout.min(Duration::from_millis(100)))
                    .map_err(|_| ConsumerError::Terminated)?;
                return Ok(Next::Idle);
            }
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
                        service: self.names.stack(),
                        detail: detail(e),
                    })
                }
            };
            let received_nanos = monotonic_nanos();
            if let Err(e) = StackView::new(sample.user_header(), sample.payload()) {
                self.counters.malformed += 1;
                self.log_malformed(&e);
                continue;
            }
            let origin = format!("{:?}", sample.origin());
            let seq = sample.user_header().sequence;
            let missed_before = match &self.last {
                Some((o, last)) if *o == origin => seq.saturating_sub(last + 1),
                Some(_) => {
                    self.counters.publisher_restarts += 1;
                    tracing::warn!(
                        sequence = seq,
                        "the stack publisher changed (daemon restarted); continuing with its stacks"
                    );
                    0
                }
                None => 0,
            };
            self.counters.missed += missed_before;
            self.counters.received += 1;
            self.last = Some((origin, seq));
            return Ok(Some(ReceivedStack {
                sample,
                received_nanos,
                missed_before,
            }));
        }
    }

    fn log_malformed(&mut self, e: &StackError) {
        if let Some(suppressed) = self.malformed_log.allow() {
            tracing::warn!(
                suppressed,
                total = self.counters.malformed,
                "dropped a malformed stack message: {e}"
            );
        }
    }
}
