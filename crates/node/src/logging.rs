//! Logging bootstrap shared by every focusd binary: tracing to stderr, `RUST_LOG` filter
//! (default `info`), no timestamps under systemd (the journal adds its own).

/// Installs the global subscriber. Call once, first thing in `main`.
pub fn init(default_filter: &str) {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_filter));
    let journald = std::env::var_os("JOURNAL_STREAM").is_some();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .with_target(false);
    if journald {
        builder.without_time().init();
    } else {
        builder.init();
    }
}
