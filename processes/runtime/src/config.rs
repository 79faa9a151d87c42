//! Strict TOML configuration: unknown keys, wrong types and missing files are errors that name
//! the file, the line and the key, and a process exits with [`CONFIG_EXIT_CODE`] on them.

use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

/// Exit code of a process whose configuration is invalid.
pub const CONFIG_EXIT_CODE: i32 = 2;

/// Why a configuration could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not valid for this stage (syntax, unknown key, wrong type).
    #[error("invalid config file {path}, line {line}, column {column} (`{snippet}`): {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// 1-based line of the offending key or value (0 when unknown).
        line: usize,
        /// 1-based column (0 when unknown).
        column: usize,
        /// The parser's message.
        message: String,
        /// The offending line, which names the key.
        snippet: String,
    },
}

/// Parses TOML text into a config, reporting positions relative to `path`.
pub fn parse_config<T: DeserializeOwned>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|error| {
        let (line, column) = error.span().map(|span| line_column(text, span.start)).unwrap_or((0, 0));
        let snippet = text.lines().nth(line.saturating_sub(1)).unwrap_or("").trim().chars().take(80).collect();
        ConfigError::Invalid { path: path.to_path_buf(), line, column, message: error.message().trim().to_string(), snippet }
    })
}

/// Reads and parses a TOML config file.
pub fn load_config<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
    parse_config(path, &text)
}

fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map_or(before.len(), |nl| before.len() - nl - 1) + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Sample {
        rate_hz: f64,
        #[serde(default)]
        name: String,
    }

    #[test]
    fn unknown_key_names_line_and_key() {
        let err = parse_config::<Sample>(Path::new("x.toml"), "rate_hz = 2.0\nbogus = 1\n").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("x.toml"), "{text}");
        assert!(text.contains("line 2"), "{text}");
        assert!(text.contains("bogus"), "{text}");
    }

    #[test]
    fn wrong_type_names_line() {
        let err = parse_config::<Sample>(Path::new("y.toml"), "name = \"a\"\nrate_hz = \"fast\"\n").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("line 2"), "{text}");
    }

    #[test]
    fn missing_file_is_a_read_error() {
        let err = load_config::<Sample>(Path::new("/nonexistent/demait.toml")).unwrap_err();
        assert!(matches!(err, ConfigError::Read { .. }));
    }

    #[test]
    fn valid_config_parses() {
        let ok: Sample = parse_config(Path::new("z.toml"), "rate_hz = 2.0").unwrap();
        assert_eq!(ok, Sample { rate_hz: 2.0, name: String::new() });
    }
}
