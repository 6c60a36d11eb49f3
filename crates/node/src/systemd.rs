//! systemd notification for every focusd process (`Type=notify` units): READY=1 once the
//! services exist, WATCHDOG=1 from the main loop, STATUS= with current rates. Every call is a
//! no-op outside systemd.

use std::sync::Mutex;
use std::time::{Duration, Instant};

static LAST_WATCHDOG: Mutex<Option<Instant>> = Mutex::new(None);

/// Tells systemd the daemon is ready (services created).
pub fn ready() {
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
}

/// Tells systemd the daemon is stopping.
pub fn stopping() {
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
}

/// Pings the watchdog, at most every 500 ms (cheap to call per frame).
pub fn watchdog() {
    let Ok(mut last) = LAST_WATCHDOG.lock() else {
        return;
    };
    let now = Instant::now();
    if last.is_some_and(|t| now.duration_since(t) < Duration::from_millis(500)) {
        return;
    }
    *last = Some(now);
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
}

/// Sets the one-line status `systemctl status` shows.
pub fn status(line: &str) {
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Status(line)]);
}
