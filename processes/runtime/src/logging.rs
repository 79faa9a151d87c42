//! `tracing` setup for stage processes and tools.

/// Installs a stderr subscriber filtered by `RUST_LOG` (default `info`). Safe to call twice.
pub fn init(process_name: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).try_init();
    tracing::debug!(process = process_name, "logging initialised");
}
