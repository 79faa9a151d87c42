//! iceoryx2 configuration shared by every process of one mission.

use iceoryx2::prelude::*;

/// Environment variable naming the iceoryx2 resource prefix of a mission. Every process of one
/// mission (and every test) uses the same prefix; different missions and parallel tests use
/// different ones, so their shared-memory resources never meet.
pub const PREFIX_ENV: &str = "DEMAIT_IOX_PREFIX";

/// Why the iceoryx2 configuration could not be built.
#[derive(Debug, thiserror::Error)]
pub enum IoxConfigError {
    /// The prefix is not a valid file name.
    #[error("invalid iceoryx2 prefix {0:?} (use [a-zA-Z0-9_])")]
    InvalidPrefix(String),
}

/// The iceoryx2 config for a prefix (`None`: from [`PREFIX_ENV`], or iceoryx2's default).
pub fn config(prefix: Option<&str>) -> Result<Config, IoxConfigError> {
    let mut config = Config::default();
    let from_env = std::env::var(PREFIX_ENV).ok();
    if let Some(prefix) = prefix.map(str::to_string).or(from_env) {
        config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|_| IoxConfigError::InvalidPrefix(prefix.clone()))?;
    }
    Ok(config)
}

/// A prefix unique to this process and call, for isolated tests.
pub fn unique_prefix(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!("dm{}_{}_{}_", tag, std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed))
}
