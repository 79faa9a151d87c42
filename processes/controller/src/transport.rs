//! Thin byte transports for the MAVLink link: UDP (PX4 SITL, our simulator) and serial (hardware;
//! `serialport` without libudev). Both are non-blocking on receive.

use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::sync::{Arc, Mutex};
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

/// One end of an in-memory byte link (see [`memory_link_pair`]): for the in-process simulator
/// host and tests, where the autopilot is a value in the same process.
#[derive(Debug, Clone)]
pub struct MemoryLink {
    inbox: Arc<Mutex<VecDeque<u8>>>,
    outbox: Arc<Mutex<VecDeque<u8>>>,
    capacity_bytes: usize,
}

/// Bytes an in-memory link queues per direction before dropping the oldest: 1 MiB, ~10 s of
/// 50 Hz telemetry nobody reads (a real UDP socket buffer drops too, just sooner).
pub const MEMORY_LINK_CAPACITY_BYTES: usize = 1 << 20;

/// Two connected in-memory ends: what one sends the other receives, in order, without loss
/// (up to [`MEMORY_LINK_CAPACITY_BYTES`] queued per direction).
pub fn memory_link_pair() -> (MemoryLink, MemoryLink) {
    let a_to_b = Arc::new(Mutex::new(VecDeque::new()));
    let b_to_a = Arc::new(Mutex::new(VecDeque::new()));
    (
        MemoryLink { inbox: b_to_a.clone(), outbox: a_to_b.clone(), capacity_bytes: MEMORY_LINK_CAPACITY_BYTES },
        MemoryLink { inbox: a_to_b, outbox: b_to_a, capacity_bytes: MEMORY_LINK_CAPACITY_BYTES },
    )
}

impl MemoryLink {
    /// Bytes waiting to be received at this end.
    pub fn pending_bytes(&self) -> usize {
        self.inbox.lock().map_or(0, |q| q.len())
    }

    /// Receives everything waiting at this end.
    pub fn receive_all(&mut self) -> Vec<u8> {
        self.inbox.lock().map(|mut q| q.drain(..).collect()).unwrap_or_default()
    }
}

impl Link for MemoryLink {
    fn send(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        // A poisoned lock means the other end panicked mid-send; the queue itself is still valid.
        let mut queue = self.outbox.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        queue.extend(bytes.iter().copied());
        let excess = queue.len().saturating_sub(self.capacity_bytes);
        queue.drain(..excess);
        Ok(())
    }

    fn receive(&mut self, buffer: &mut [u8]) -> Result<usize, LinkError> {
        let mut queue = self.inbox.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let n = buffer.len().min(queue.len());
        for (dst, src) in buffer.iter_mut().zip(queue.drain(..n)) {
            *dst = src;
        }
        Ok(n)
    }
}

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

    #[test]
    fn memory_pair_is_an_ordered_duplex_byte_stream() {
        let (mut a, mut b) = memory_link_pair();
        a.send(b"abc").unwrap();
        a.send(b"def").unwrap();
        b.send(b"xy").unwrap();
        let mut buffer = [0u8; 4];
        assert_eq!(b.receive(&mut buffer).unwrap(), 4);
        assert_eq!(&buffer, b"abcd");
        assert_eq!(b.pending_bytes(), 2);
        assert_eq!(b.receive_all(), b"ef");
        assert_eq!(b.receive(&mut buffer).unwrap(), 0);
        assert_eq!(a.receive_all(), b"xy");
        assert!(a.raw_descriptor().is_none());
    }

    #[test]
    fn memory_link_drops_the_oldest_beyond_capacity() {
        let (mut a, mut b) = memory_link_pair();
        a.send(&vec![1u8; MEMORY_LINK_CAPACITY_BYTES]).unwrap();
        a.send(&[2u8; 10]).unwrap();
        let all = b.receive_all();
        assert_eq!(all.len(), MEMORY_LINK_CAPACITY_BYTES);
        assert_eq!(&all[all.len() - 10..], &[2u8; 10]);
    }
}
