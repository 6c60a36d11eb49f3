//! The client library of focusd's shared-memory services.
//!
//! Every consumer process (depth from focus, registration, dataset writer, inference,
//! `focusctl`) and the daemon itself use it, so that node setup, the iceoryx2 root directory,
//! dead-node cleanup, the time base, sequence-gap counting and statistics are done one way.
//!
//! * [`ipc`]: node creation under the configured root, cleanup.
//! * [`StackSubscriber`]: blocks on the stack event, validates every message, counts sequence
//!   gaps and publisher restarts, keeps working across a daemon restart.
//! * [`StatsPublisher`]: named counters on `{prefix}/stats/{name}`.
//! * [`DepthPublisher`]: the depth message every depth producer sends.
//! * [`process`]: logging, configuration, exit codes and error reporting for every binary.
#![forbid(unsafe_code)]

mod consumer;
mod depth;
mod error;
pub mod ipc;
pub mod logging;
pub mod process;
mod sample;
mod stats;
mod subscriber;
pub mod systemd;

pub use consumer::{consume, StackConsumer};
pub use depth::{DepthPublisher, DepthSubscriber, ObstacleSubscriber};
pub use error::{OpenError, ReceiveError, SendError};
pub use sample::{SamplePublisher, SampleSubscriber};
pub use stats::{RateLimiter, StatsPublisher, TruthScores};
pub use subscriber::{
    ConsumerError, Next, ReceivedStack, StackSubscriber, SubscriberCounters, MAX_GAP,
};
