//! The errors of the runtime library, one enum per operation, each a sentence naming the
//! service and what to do.

use focusd_shm_schema::{DepthError, SampleError, ServiceNameError};

/// Why a service or one of its ports could not be opened or created.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The prefix or method does not make a valid service name.
    #[error(transparent)]
    Name(#[from] ServiceNameError),
    /// iceoryx2 refused the service (it may exist with another type or size).
    #[error("cannot open or create service {service}: {detail}")]
    Service {
        /// The service.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// iceoryx2 refused the publisher, subscriber, notifier or listener.
    #[error("cannot {role} {service}: {detail}{hint}")]
    Port {
        /// What was attempted ("publish on", "subscribe to", …).
        role: &'static str,
        /// The service.
        service: String,
        /// iceoryx2's error.
        detail: String,
        /// What to do, as a sentence starting with "; " (or empty).
        hint: &'static str,
    },
}

/// Why a message could not be sent.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// No sample could be loaned: every chunk is held by slow subscribers.
    #[error("cannot loan a sample on {service}: {detail}")]
    Loan {
        /// The service.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// The message's layout does not fit its sample (an internal error).
    #[error("internal: the depth message on {service} does not fit its sample: {source}")]
    Layout {
        /// The service.
        service: String,
        /// The validator's finding.
        source: DepthError,
    },
    /// The sample's layout does not fit its chunk (an internal error).
    #[error("internal: the sample on {service} does not fit its chunk: {source}")]
    SampleLayout {
        /// The service.
        service: String,
        /// The validator's finding.
        source: SampleError,
    },
    /// Delivery failed.
    #[error("cannot send on {service}: {detail}")]
    Send {
        /// The service.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
}

/// Why a message could not be received.
#[derive(Debug, thiserror::Error)]
pub enum ReceiveError {
    /// iceoryx2 failed.
    #[error("cannot receive from {service}: {detail}")]
    Ipc {
        /// The service.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A depth message failed validation.
    #[error("dropped a malformed message on {service}: {source}")]
    Malformed {
        /// The service.
        service: String,
        /// The validator's finding.
        source: DepthError,
    },
    /// An obstacle scan failed validation.
    #[error("dropped a malformed obstacle scan on {service}: magic {magic:#010x}, layout version {layout_version}, {band_count} bands (this reader reads version {supported}, at most {max_bands} bands)")]
    MalformedScan {
        /// The service.
        service: String,
        /// Its magic.
        magic: u32,
        /// Its layout version.
        layout_version: u32,
        /// Its band count.
        band_count: u32,
        /// The version this reader reads.
        supported: u32,
        /// The most bands a scan holds.
        max_bands: usize,
    },
    /// A sample failed validation.
    #[error("dropped a malformed sample on {service}: {source}")]
    MalformedSample {
        /// The service.
        service: String,
        /// The validator's finding.
        source: SampleError,
    },
}

/// iceoryx2's error, as text (its `Display` is only the variant name).
pub(crate) fn detail(e: impl core::fmt::Debug) -> String {
    format!("{e:?}")
}
