//! Transports: the [`Link`] trait and thin UDP and XBee-over-serial adapters.

use crate::xbee::{
    delivery_status_text, encode_at_command, encode_transmit_request, XbeeCounters, XbeeDecoder, XbeeFrame, DELIVERY_PAYLOAD_TOO_LARGE,
};
use runtime::link::SendFailures;
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, UdpSocket};
use std::time::{Duration, Instant};

/// The XBee API mode this link speaks: 2, API with escaped bytes.
pub const REQUIRED_API_MODE: u8 = 2;

/// How long the module has to answer each AT query at start: it answers within milliseconds;
/// 1 s also covers a module still booting after power-up.
pub const AT_RESPONSE_TIMEOUT: Duration = Duration::from_secs(1);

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
    /// The XBee did not answer a local AT command.
    #[error(
        "the XBee did not answer AT {command} within {timeout_ms} ms: it is not in API mode (AP=0 is transparent mode), \
         not at this baud rate, or not connected"
    )]
    NoAtResponse {
        /// The command, e.g. `AP`.
        command: String,
        /// How long it waited (ms).
        timeout_ms: u64,
    },
    /// The XBee refused a local AT command.
    #[error("the XBee answered AT {command} with status {status} (1 error, 2 invalid command, 3 invalid parameter)")]
    AtCommandFailed {
        /// The command.
        command: String,
        /// Its status code.
        status: u8,
    },
    /// The XBee runs in another API mode than this gateway's.
    #[error(
        "the XBee is in API mode AP={0}; this gateway needs AP=2 (API mode with escaped bytes): set it with XCTU, or \
         with ATAP2 then ATWR in command mode"
    )]
    WrongApiMode(u8),
    /// The configured frame size exceeds what the module sends.
    #[error(
        "gateway.mtu_bytes = {configured} exceeds the XBee's maximum payload NP = {module} bytes: lower mtu_bytes to {module} or less"
    )]
    PayloadLimit {
        /// The module's `NP`.
        module: usize,
        /// The configured maximum payload.
        configured: usize,
    },
}

/// A datagram transport. Receiving never blocks.
pub trait Link {
    /// Send one datagram (a wire frame) to the team.
    fn send(&mut self, datagram: &[u8]) -> Result<(), LinkError>;
    /// The next received datagram, if any, at `now_ns` (used for inter-byte timeouts).
    fn try_receive(&mut self, now_ns: u64) -> Result<Option<Vec<u8>>, LinkError>;
    /// Datagrams sent earlier that the transport has since reported as not sent (each once).
    fn take_send_failures(&mut self) -> SendFailures {
        SendFailures::default()
    }
    /// The transport's own counters: `out(name, value)` for each.
    fn counters(&self, _out: &mut dyn FnMut(&'static str, u64)) {}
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
///
/// Every Transmit Request asks for a Transmit Status; a status other than success is counted
/// (`transmit_failures`, and `payload_too_large` for 0x74), logged, and reported once through
/// [`Link::take_send_failures`] with the length of the frame it names, so the gateway does not
/// count that frame as sent.
#[derive(Debug)]
pub struct XbeeLink<P> {
    port: P,
    decoder: XbeeDecoder,
    received: VecDeque<Vec<u8>>,
    frames: Vec<XbeeFrame>,
    next_frame_id: u8,
    max_payload: usize,
    /// RF payload bytes of the last Transmit Request sent with each frame id.
    sent_bytes: [u16; 256],
    transmit_failures: u64,
    payload_too_large: u64,
    unreported: SendFailures,
}

/// What the module reported about itself at start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModuleSettings {
    /// `AP`: 0 transparent, 1 API, 2 API with escaped bytes.
    pub api_mode: u8,
    /// `NP`: the largest RF payload it sends (bytes).
    pub max_payload_bytes: usize,
}

fn big_endian(value: &[u8]) -> u64 {
    value.iter().take(8).fold(0u64, |v, &b| (v << 8) | u64::from(b))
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
            sent_bytes: [0; 256],
            transmit_failures: 0,
            payload_too_large: 0,
            unreported: SendFailures::default(),
        }
    }

    /// Framing counters.
    pub fn decoder_counters(&self) -> XbeeCounters {
        self.decoder.counters()
    }

    /// Transmit Status frames reporting a failed delivery.
    pub fn transmit_failures(&self) -> u64 {
        self.transmit_failures
    }

    /// Transmit Status frames reporting 0x74: the payload was too large for the module.
    pub fn payload_too_large(&self) -> u64 {
        self.payload_too_large
    }

    /// The next frame id (never 0: frame id 0 disables the module's answer).
    fn take_frame_id(&mut self) -> u8 {
        let id = self.next_frame_id;
        self.next_frame_id = self.next_frame_id.wrapping_add(1).max(1);
        id
    }

    fn on_transmit_status(&mut self, frame_id: u8, delivery_status: u8) {
        if delivery_status == 0 {
            return;
        }
        self.transmit_failures += 1;
        if delivery_status == DELIVERY_PAYLOAD_TOO_LARGE {
            self.payload_too_large += 1;
        }
        self.unreported.datagrams += 1;
        self.unreported.bytes += u64::from(self.sent_bytes[usize::from(frame_id)]);
        // the 1st, 2nd, 4th, 8th … failure at warn: visible without flooding the log
        let status = delivery_status_text(delivery_status);
        if self.transmit_failures.is_power_of_two() {
            tracing::warn!(frame_id, delivery_status, status, failures = self.transmit_failures, "XBee transmit failed");
        } else {
            tracing::debug!(frame_id, delivery_status, status, failures = self.transmit_failures, "XBee transmit failed");
        }
    }

    /// Reads what the port has, at most 16 reads, into the decoder; stops early once a datagram
    /// or an AT response is queued. AT responses go to `at_responses`.
    fn read_port(&mut self, now_ns: u64, at_responses: &mut Vec<(u8, [u8; 2], u8, Vec<u8>)>) -> Result<(), LinkError> {
        let mut buffer = [0u8; 1024];
        for _ in 0..16 {
            let n = match self.port.read(&mut buffer) {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => break,
                Err(e) => return Err(e.into()),
            };
            let mut frames = std::mem::take(&mut self.frames);
            frames.clear();
            self.decoder.push(buffer.get(..n).unwrap_or_default(), now_ns, &mut frames);
            for f in frames.drain(..) {
                match f {
                    XbeeFrame::ReceivePacket { rf_data, .. } => self.received.push_back(rf_data),
                    // a host wired directly to another host (tests, bench) sends requests
                    XbeeFrame::TransmitRequest { rf_data, .. } => self.received.push_back(rf_data),
                    XbeeFrame::TransmitStatus { frame_id, delivery_status, .. } => self.on_transmit_status(frame_id, delivery_status),
                    XbeeFrame::AtCommandResponse { frame_id, command, status, value } => {
                        at_responses.push((frame_id, command, status, value))
                    }
                    XbeeFrame::Other { .. } => {}
                }
            }
            self.frames = frames;
            if !self.received.is_empty() || !at_responses.is_empty() {
                break;
            }
        }
        Ok(())
    }

    /// Sends the local AT query `command` and waits up to `timeout` for its value. Datagrams
    /// received meanwhile are kept for [`Link::try_receive`].
    pub fn query(&mut self, command: [u8; 2], timeout: Duration) -> Result<Vec<u8>, LinkError> {
        let name = String::from_utf8_lossy(&command).into_owned();
        let frame_id = self.take_frame_id();
        let mut out = Vec::with_capacity(16);
        encode_at_command(frame_id, command, &[], &mut out).map_err(|_| LinkError::TooLarge(0))?;
        self.port.write_all(&out)?;
        self.port.flush()?;
        let deadline = Instant::now() + timeout;
        let mut responses = Vec::new();
        loop {
            responses.clear();
            self.read_port(runtime::monotonic_ns(), &mut responses)?;
            if let Some((_, _, status, value)) = responses.iter().find(|(id, c, _, _)| *id == frame_id && *c == command) {
                if *status != 0 {
                    return Err(LinkError::AtCommandFailed { command: name, status: *status });
                }
                return Ok(value.clone());
            }
            if Instant::now() >= deadline {
                return Err(LinkError::NoAtResponse { command: name, timeout_ms: u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX) });
            }
            if responses.is_empty() && self.received.is_empty() {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }

    /// Asks the module for its API mode (`AP`) and maximum payload (`NP`).
    pub fn query_settings(&mut self, timeout: Duration) -> Result<ModuleSettings, LinkError> {
        let api_mode = self.query(*b"AP", timeout)?;
        let max_payload = self.query(*b"NP", timeout)?;
        Ok(ModuleSettings {
            api_mode: u8::try_from(big_endian(&api_mode)).unwrap_or(u8::MAX),
            max_payload_bytes: usize::try_from(big_endian(&max_payload)).unwrap_or(usize::MAX),
        })
    }

    /// Checks the module at start: it must answer in API mode 2 (escaped; this link's framing)
    /// and send payloads of this link's maximum size. A module in API mode 1 answers the
    /// query (it contains no byte that needs escaping) and is refused; one in transparent mode
    /// does not answer.
    pub fn check_module(&mut self, timeout: Duration) -> Result<ModuleSettings, LinkError> {
        let settings = self.query_settings(timeout)?;
        if settings.api_mode != REQUIRED_API_MODE {
            return Err(LinkError::WrongApiMode(settings.api_mode));
        }
        if self.max_payload > settings.max_payload_bytes {
            return Err(LinkError::PayloadLimit { module: settings.max_payload_bytes, configured: self.max_payload });
        }
        tracing::info!(api_mode = settings.api_mode, max_payload_bytes = settings.max_payload_bytes, "XBee settings checked");
        Ok(settings)
    }
}

impl<P: Read + Write> Link for XbeeLink<P> {
    fn send(&mut self, datagram: &[u8]) -> Result<(), LinkError> {
        if datagram.len() > self.max_payload {
            return Err(LinkError::TooLarge(datagram.len()));
        }
        let mut out = Vec::with_capacity(datagram.len() + 32);
        let frame_id = self.take_frame_id();
        encode_transmit_request(frame_id, datagram, &mut out).map_err(|_| LinkError::TooLarge(datagram.len()))?;
        self.sent_bytes[usize::from(frame_id)] = u16::try_from(datagram.len()).unwrap_or(u16::MAX);
        self.port.write_all(&out)?;
        self.port.flush()?;
        Ok(())
    }

    fn try_receive(&mut self, now_ns: u64) -> Result<Option<Vec<u8>>, LinkError> {
        if let Some(d) = self.received.pop_front() {
            return Ok(Some(d));
        }
        let mut responses = Vec::new();
        self.read_port(now_ns, &mut responses)?;
        if !responses.is_empty() {
            tracing::debug!(responses = responses.len(), "AT command response outside a query ignored");
        }
        Ok(self.received.pop_front())
    }

    fn take_send_failures(&mut self) -> SendFailures {
        std::mem::take(&mut self.unreported)
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = self.decoder.counters();
        out("xbee_frames_ok", c.frames_ok);
        out("xbee_checksum_errors", c.checksum_errors);
        out("xbee_resyncs", c.resyncs);
        out("xbee_timeouts", c.timeouts);
        out("xbee_oversized", c.oversized);
        out("xbee_malformed", c.malformed);
        out("xbee_junk_bytes", c.junk_bytes);
        out("xbee_transmit_failures", self.transmit_failures);
        out("xbee_payload_too_large", self.payload_too_large);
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
