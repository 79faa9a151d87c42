//! Thin byte transports for the MAVLink link: UDP (PX4 SITL, our simulator) and serial (hardware;
//! `serialport` without libudev). Both are non-blocking on receive.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

/// Transport errors.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// Socket or port I/O failed.
    #[error("link I/O: {0}")]
    Io(#[from] std::io::Error),
    /// Opening the serial port failed.
    #[error("serial port: {0}")]
    Serial(#[from] serialport::Error),
    /// A UDP link has no peer yet to send to.
    #[error("no peer address known yet")]
    NoPeer,
}

/// Send bytes / receive bytes without blocking.
pub trait Link {
    /// Sends all of `bytes`.
    fn send(&mut self, bytes: &[u8]) -> Result<(), LinkError>;
    /// Receives whatever is available into `buffer` (0 when nothing is), never blocks.
    fn receive(&mut self, buffer: &mut [u8]) -> Result<usize, LinkError>;
    /// The OS descriptor whose readability means bytes are waiting (wakes the stage in flight);
    /// `None` for links without one (in-memory).
    fn raw_descriptor(&self) -> Option<i32> {
        None
    }
}

/// MAVLink over UDP. With no configured peer it answers the address the last datagram came from
/// (PX4 SITL sends to a known port and expects replies to its source address).
pub struct UdpLink {
    socket: UdpSocket,
    peer: Option<SocketAddr>,
}

impl UdpLink {
    /// Binds `local` (e.g. "0.0.0.0:14540"); `peer` is where to send, if known.
    pub fn bind(local: &str, peer: Option<SocketAddr>) -> Result<Self, LinkError> {
        let socket = UdpSocket::bind(local)?;
        socket.set_nonblocking(true)?;
        Ok(Self { socket, peer })
    }

    /// The bound local address.
    pub fn local_addr(&self) -> Result<SocketAddr, LinkError> {
        Ok(self.socket.local_addr()?)
    }
}

impl Link for UdpLink {
    fn send(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        if bytes.is_empty() {
            return Ok(());
        }
        let peer = self.peer.ok_or(LinkError::NoPeer)?;
        self.socket.send_to(bytes, peer)?;
        Ok(())
    }

    fn receive(&mut self, buffer: &mut [u8]) -> Result<usize, LinkError> {
        match self.socket.recv_from(buffer) {
            Ok((length, from)) => {
                self.peer.get_or_insert(from);
                Ok(length)
            }
            Err(error) if error.kind() == ErrorKind::WouldBlock => Ok(0),
            Err(error) => Err(error.into()),
        }
    }

    fn raw_descriptor(&self) -> Option<i32> {
        use std::os::fd::AsRawFd;
        Some(self.socket.as_raw_fd())
    }
}

/// MAVLink over a serial port (telemetry radio or the autopilot's TELEM port).
pub struct SerialLink {
    port: serialport::TTYPort,
}

impl SerialLink {
    /// Opens `path` at `baud_rate` (PX4 TELEM2 default: 921600 for companions, 57600 for radios).
    pub fn open(path: &str, baud_rate: u32) -> Result<Self, LinkError> {
        let port = serialport::new(path, baud_rate).timeout(Duration::from_millis(0)).open_native()?;
        Ok(Self { port })
    }
}

impl Link for SerialLink {
    fn send(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.port.write_all(bytes)?;
        Ok(())
    }

    fn raw_descriptor(&self) -> Option<i32> {
        use std::os::fd::AsRawFd;
        Some(self.port.as_raw_fd())
    }

    fn receive(&mut self, buffer: &mut [u8]) -> Result<usize, LinkError> {
        use serialport::SerialPort;
        let available = self.port.bytes_to_read()? as usize;
        if available == 0 {
            return Ok(0);
        }
        let length = available.min(buffer.len());
        let Some(target) = buffer.get_mut(..length) else { return Ok(0) };
        match self.port.read(target) {
            Ok(n) => Ok(n),
            Err(error) if matches!(error.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => Ok(0),
            Err(error) => Err(error.into()),
        }
    }
}

/// The in-memory pair the in-process hosts use (the runtime's, shared with the simulator's
/// stage): `memory_link_pair()` gives two connected [`MemoryLink`] ends.
pub use runtime::link::{memory_pair as memory_link_pair, MemoryLink};

/// A byte-stream link seen as the runtime's datagram link: each receive is one "datagram" of
/// whatever bytes were waiting (MAVLink frames are reassembled by the decoder either way).
impl<L: Link> runtime::link::DatagramLink for StreamAsDatagrams<L> {
    fn send(&mut self, datagram: &[u8]) -> std::io::Result<()> {
        self.0.send(datagram).map_err(std::io::Error::other)
    }

    fn try_recv(&mut self) -> std::io::Result<Option<Vec<u8>>> {
        let mut buffer = [0u8; 1024];
        match self.0.receive(&mut buffer).map_err(std::io::Error::other)? {
            0 => Ok(None),
            n => Ok(buffer.get(..n).map(<[u8]>::to_vec)),
        }
    }

    fn raw_fd(&self) -> Option<i32> {
        self.0.raw_descriptor()
    }
}

/// Adapter: a [`Link`] (serial port) used where a `runtime::link::DatagramLink` is expected.
pub struct StreamAsDatagrams<L: Link>(pub L);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn udp_round_trip_learns_peer() {
        let mut a = UdpLink::bind("127.0.0.1:0", None).unwrap();
        let a_addr = a.local_addr().unwrap();
        let mut b = UdpLink::bind("127.0.0.1:0", Some(a_addr)).unwrap();
        let mut buffer = [0u8; 64];
        assert_eq!(a.receive(&mut buffer).unwrap(), 0);
        assert!(matches!(a.send(b"x"), Err(LinkError::NoPeer)));
        b.send(b"hello").unwrap();
        let mut received = 0;
        for _ in 0..100 {
            received = a.receive(&mut buffer).unwrap();
            if received > 0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(&buffer[..received], b"hello");
        a.send(b"back").unwrap();
    }
}
