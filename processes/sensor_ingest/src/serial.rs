//! Thin serialport adapter: open a sensor port and read what is available. All decisions
//! (when to open, what a silence means) are in [`crate::driver::PortDriver`].

use crate::driver::{PortAction, PortDriver};
use crate::protocol::SensorLine;
use serialport::SerialPort;
use std::io::Read;
use std::time::Duration;

/// Opening a port failed.
#[derive(Debug, thiserror::Error)]
#[error("cannot open serial port {path}: {source}")]
pub struct OpenError {
    /// Device path.
    pub path: String,
    /// Cause.
    #[source]
    pub source: serialport::Error,
}

/// An open sensor port.
pub struct SerialSource {
    port: serialport::TTYPort,
}

impl std::fmt::Debug for SerialSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialSource").field("port", &self.port.name()).finish()
    }
}

impl SerialSource {
    /// Open `path` at `baud_rate` (8N1), with a read timeout of `read_timeout`.
    pub fn open(path: &str, baud_rate: u32, read_timeout: Duration) -> Result<Self, OpenError> {
        let port = serialport::new(path, baud_rate)
            .timeout(read_timeout)
            .open_native()
            .map_err(|source| OpenError { path: path.to_string(), source })?;
        Ok(Self { port })
    }

    /// The port's descriptor (to wake the host when bytes arrive).
    pub fn raw_fd(&self) -> i32 {
        use std::os::fd::AsRawFd;
        self.port.as_raw_fd()
    }

    /// Read what is available into `buffer`: `Ok(0)` on a timeout, `Err` if the port is gone.
    pub fn read_available(&mut self, buffer: &mut [u8]) -> std::io::Result<usize> {
        match self.port.read(buffer) {
            Ok(0) => Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "serial port closed")),
            Ok(n) => Ok(n),
            Err(e)
                if matches!(e.kind(), std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted) =>
            {
                Ok(0)
            }
            Err(e) => Err(e),
        }
    }
}

/// One turn of a serial sensor: apply the driver's decision to `port`, read once, decode.
/// Returns whether the port was (re)opened in this turn. A port that is closed or replaced is
/// moved to `retired`, still open: the host may still watch its descriptor, and the caller
/// closes it once the host stopped (`runtime::Stage::release_descriptors`).
pub fn service_port(
    driver: &mut PortDriver,
    port: &mut Option<SerialSource>,
    path: &str,
    baud_rate: u32,
    now_ns: u64,
    out: &mut Vec<SensorLine>,
    retired: &mut Vec<SerialSource>,
) -> bool {
    let mut reopened = false;
    let mut retire = |port: &mut Option<SerialSource>| {
        if let Some(old) = port.take() {
            retired.push(old);
        }
    };
    match driver.poll(now_ns) {
        PortAction::Open => {
            retire(port);
            match SerialSource::open(path, baud_rate, Duration::from_millis(10)) {
                Ok(p) => {
                    *port = Some(p);
                    driver.on_opened(now_ns);
                    reopened = true;
                }
                Err(error) => {
                    tracing::warn!(%error, "sensor port open failed");
                    driver.on_open_failed(now_ns);
                }
            }
        }
        PortAction::Close => retire(port),
        PortAction::None => {}
    }
    let mut failed = false;
    if let Some(p) = port.as_mut() {
        let mut buffer = [0u8; 512];
        match p.read_available(&mut buffer) {
            Ok(n) => driver.on_bytes(buffer.get(..n).unwrap_or_default(), now_ns, out),
            Err(error) => {
                tracing::warn!(%error, "sensor port read failed");
                failed = true;
                driver.on_port_error(now_ns);
            }
        }
    }
    if failed {
        retire(port);
    }
    reopened
}
