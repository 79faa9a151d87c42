//! Transports: the [`Link`] trait and thin UDP and XBee-over-serial adapters.

use crate::xbee::{encode_transmit_request, XbeeCounters, XbeeDecoder, XbeeFrame};
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, UdpSocket};
use std::time::Duration;

/// A transport error.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The operating system refused.
    #[error("link i/o: {0}")]
    Io(#[from] std::io::Error),
    /// Opening the serial port failed.
    #[error("serial: {0}")]
    Serial(#[from] serialport::Error),
    /// The datagram does not fit the transport.
    #[error("datagram of {0} bytes too large for the link")]
    TooLarge(usize),
}

/// A datagram transport. Receiving never blocks.
pub trait Link {
    /// Send one datagram (a wire frame) to the team.
    fn send(&mut self, datagram: &[u8]) -> Result<(), LinkError>;
    /// The next received datagram, if any, at `now_ns` (used for inter-byte timeouts).
    fn try_receive(&mut self, now_ns: u64) -> Result<Option<Vec<u8>>, LinkError>;
}

/// UDP: unicast to a list of peers (the simulator's radio channel), or IPv4 multicast (Wi-Fi).
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    destinations: Vec<SocketAddr>,
    buffer: Vec<u8>,
}

impl UdpLink {
    /// Bind `local` and send every datagram to each of `peers`.
    pub fn unicast(local: SocketAddr, peers: Vec<SocketAddr>) -> Result<Self, LinkError> {
        let socket = UdpSocket::bind(local)?;
        socket.set_nonblocking(true)?;
        Ok(Self { socket, destinations: peers, buffer: vec![0; 65_536] })
    }

    /// Join `group:port` on `interface` (0.0.0.0 = default) and send to the group. Loopback is
    /// on so that several agents on one host hear each other; own frames are dropped by the
    /// gateway.
    pub fn multicast(group: Ipv4Addr, port: u16, interface: Ipv4Addr) -> Result<Self, LinkError> {
        let socket = UdpSocket::bind(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, port))?;
        socket.join_multicast_v4(&group, &interface)?;
        socket.set_multicast_loop_v4(true)?;
        socket.set_multicast_ttl_v4(1)?;
        socket.set_nonblocking(true)?;
        Ok(Self { socket, destinations: vec![SocketAddr::V4(SocketAddrV4::new(group, port))], buffer: vec![0; 65_536] })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<SocketAddr, LinkError> {
        Ok(self.socket.local_addr()?)
    }

    /// The socket's descriptor (to wake the host when a datagram arrives).
    pub fn raw_fd(&self) -> i32 {
        use std::os::fd::AsRawFd;
        self.socket.as_raw_fd()
    }
}

impl Link for UdpLink {
    fn send(&mut self, datagram: &[u8]) -> Result<(), LinkError> {
        for d in &self.destinations {
            match self.socket.send_to(datagram, d) {
                Ok(_) => {}
                // a full socket buffer is a dropped frame, as on a radio
                Err(e) if e.kind() == ErrorKind::WouldBlock => tracing::debug!("udp send would block"),
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    fn try_receive(&mut self, _now_ns: u64) -> Result<Option<Vec<u8>>, LinkError> {
        loop {
            match self.socket.recv_from(&mut self.buffer) {
                Ok((n, _)) => return Ok(Some(self.buffer.get(..n).unwrap_or_default().to_vec())),
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(None),
                // ICMP port unreachable from a peer not yet up: not our problem
                Err(e) if matches!(e.kind(), ErrorKind::ConnectionRefused | ErrorKind::Interrupted) => continue,
                Err(e) => return Err(e.into()),
            }
        }
    }
}

/// An XBee in API mode 2 on a byte stream (a serial port, or anything `Read + Write`).
/// `Read` must not block for long (a serial port with a short timeout, or non-blocking).
#[derive(Debug)]
pub struct XbeeLink<P> {
    port: P,
    decoder: XbeeDecoder,
    received: VecDeque<Vec<u8>>,
    frames: Vec<XbeeFrame>,
    next_frame_id: u8,
    max_payload: usize,
    transmit_failures: u64,
}

impl<P: Read + Write> XbeeLink<P> {
    /// Wrap `port`; RF payloads up to `max_payload` bytes (256 on the 900HP), inter-byte
    /// timeout `inter_byte_timeout_ns`.
    pub fn new(port: P, max_payload: usize, inter_byte_timeout_ns: u64) -> Self {
        Self {
            port,
            decoder: XbeeDecoder::new(max_payload + crate::xbee::TRANSMIT_REQUEST_HEADER, inter_byte_timeout_ns),
            received: VecDeque::new(),
            frames: Vec::new(),
            next_frame_id: 1,
            max_payload,
            transmit_failures: 0,
        }
    }

    /// Framing counters.
    pub fn counters(&self) -> XbeeCounters {
        self.decoder.counters()
    }

    /// Transmit Status frames reporting a failed delivery.
    pub fn transmit_failures(&self) -> u64 {
        self.transmit_failures
    }
}

impl<P: Read + Write> Link for XbeeLink<P> {
    fn send(&mut self, datagram: &[u8]) -> Result<(), LinkError> {
        if datagram.len() > self.max_payload {
            return Err(LinkError::TooLarge(datagram.len()));
        }
        let mut out = Vec::with_capacity(datagram.len() + 32);
        encode_transmit_request(self.next_frame_id, datagram, &mut out).map_err(|_| LinkError::TooLarge(datagram.len()))?;
        // frame id 0 would disable the status report
        self.next_frame_id = self.next_frame_id.wrapping_add(1).max(1);
        self.port.write_all(&out)?;
        self.port.flush()?;
        Ok(())
    }

    fn try_receive(&mut self, now_ns: u64) -> Result<Option<Vec<u8>>, LinkError> {
        if let Some(d) = self.received.pop_front() {
            return Ok(Some(d));
        }
        let mut buffer = [0u8; 1024];
        for _ in 0..16 {
            let n = match self.port.read(&mut buffer) {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => break,
                Err(e) => return Err(e.into()),
            };
            self.frames.clear();
            self.decoder.push(buffer.get(..n).unwrap_or_default(), now_ns, &mut self.frames);
            for f in self.frames.drain(..) {
                match f {
                    XbeeFrame::ReceivePacket { rf_data, .. } => self.received.push_back(rf_data),
                    // a host wired directly to another host (tests, bench) sends requests
                    XbeeFrame::TransmitRequest { rf_data, .. } => self.received.push_back(rf_data),
                    XbeeFrame::TransmitStatus { delivery_status, .. } if delivery_status != 0 => {
                        self.transmit_failures += 1;
                    }
                    _ => {}
                }
            }
            if !self.received.is_empty() {
                break;
            }
        }
        Ok(self.received.pop_front())
    }
}

/// Open a serial port as the platform's native port type (for its descriptor), 8N1 with a 1 ms
/// read timeout so reads do not block.
pub fn open_serial_native(path: &str, baud_rate: u32) -> Result<serialport::TTYPort, LinkError> {
    Ok(serialport::new(path, baud_rate).timeout(Duration::from_millis(1)).open_native()?)
}

/// Open a serial port for an [`XbeeLink`] (8N1, 1 ms read timeout so reads do not block).
pub fn open_serial(path: &str, baud_rate: u32) -> Result<Box<dyn serialport::SerialPort>, LinkError> {
    Ok(serialport::new(path, baud_rate).timeout(Duration::from_millis(1)).open()?)
}
