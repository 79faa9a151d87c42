//! XBee API mode 2 (escaped) framing: encoder and a streaming, total decoder.
//!
//! ```text
//! 0x7E | length (u16 BE, unescaped frame-data bytes) | frame data (API id + fields) | checksum
//! checksum = 0xFF − (sum of frame-data bytes mod 256)
//! ```
//!
//! After the start delimiter every byte equal to 0x7E, 0x7D, 0x11 or 0x13 is sent as 0x7D
//! followed by the byte XOR 0x20. An unescaped 0x7E therefore always starts a frame: the decoder
//! resynchronizes on every one, abandoning a partial frame (counted). A partial frame whose next
//! byte is later than the inter-byte timeout is dropped as well.
//!
//! Frames used: Transmit Request 0x10 (broadcast 0x000000000000FFFF / 0xFFFE), Transmit Status
//! 0x8B, Receive Packet 0x90, and at start the local AT Command 0x08 with its response 0x88
//! (the module's API mode `AP` and maximum payload `NP`).
//!
//! ```text
//! AT Command          0x08 | frame id | command (2 ASCII) | parameter (none: a query)
//! AT Command Response 0x88 | frame id | command (2 ASCII) | status (0 = OK) | value
//! ```

use serde::{Deserialize, Serialize};

/// Start delimiter.
pub const START: u8 = 0x7E;
/// Escape byte.
pub const ESCAPE: u8 = 0x7D;
/// XON.
pub const XON: u8 = 0x11;
/// XOFF.
pub const XOFF: u8 = 0x13;
/// Transmit Request API id.
pub const API_TRANSMIT_REQUEST: u8 = 0x10;
/// Transmit Status API id.
pub const API_TRANSMIT_STATUS: u8 = 0x8B;
/// Receive Packet API id.
pub const API_RECEIVE_PACKET: u8 = 0x90;
/// Local AT Command API id.
pub const API_AT_COMMAND: u8 = 0x08;
/// Local AT Command Response API id.
pub const API_AT_COMMAND_RESPONSE: u8 = 0x88;
/// Transmit Status delivery status: the RF payload is larger than the module accepts (its `NP`).
pub const DELIVERY_PAYLOAD_TOO_LARGE: u8 = 0x74;

/// What a Transmit Status delivery status means (Digi's table, the codes a broadcasting 900HP
/// or XBee 3 reports).
pub fn delivery_status_text(status: u8) -> &'static str {
    match status {
        0x00 => "success",
        0x01 => "MAC ACK failure",
        0x02 => "CCA / LBT failure",
        0x03 => "indirect message unrequested",
        0x15 => "invalid destination endpoint",
        0x21 => "network ACK failure",
        0x22 => "not joined to network",
        0x31 => "internal resource error",
        0x32 => "resource error (lack of free buffers, timers, …)",
        DELIVERY_PAYLOAD_TOO_LARGE => "data payload too large",
        _ => "other delivery failure",
    }
}
/// 64-bit broadcast address.
pub const BROADCAST_64: u64 = 0x0000_0000_0000_FFFF;
/// 16-bit "unknown / broadcast" address.
pub const BROADCAST_16: u16 = 0xFFFE;
/// Bytes of a Transmit Request before the RF data (API id … options).
pub const TRANSMIT_REQUEST_HEADER: usize = 14;
/// Bytes of a Receive Packet before the RF data.
pub const RECEIVE_PACKET_HEADER: usize = 12;
/// Unescaped overhead of a Transmit Request on the UART: delimiter, length, header, checksum.
pub const TRANSMIT_REQUEST_OVERHEAD: usize = 1 + 2 + TRANSMIT_REQUEST_HEADER + 1;

fn needs_escape(b: u8) -> bool {
    matches!(b, START | ESCAPE | XON | XOFF)
}

fn push_escaped(out: &mut Vec<u8>, b: u8) {
    if needs_escape(b) {
        out.push(ESCAPE);
        out.push(b ^ 0x20);
    } else {
        out.push(b);
    }
}

/// Why a frame could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum XbeeEncodeError {
    /// Frame data longer than 65535 bytes.
    #[error("frame data too long: {0} bytes")]
    TooLong(usize),
}

/// Appends `bytes` escaped: runs of bytes that need no escape are copied in one go.
fn extend_escaped(out: &mut Vec<u8>, bytes: &[u8]) {
    let mut rest = bytes;
    while !rest.is_empty() {
        let run = rest.iter().position(|&b| needs_escape(b)).unwrap_or(rest.len());
        out.extend_from_slice(&rest[..run]);
        if let Some(&b) = rest.get(run) {
            out.push(ESCAPE);
            out.push(b ^ 0x20);
            rest = &rest[run + 1..];
        } else {
            rest = &[];
        }
    }
}

/// One escaped API frame whose frame data is the concatenation of `parts`.
fn encode_api_frame_parts(parts: &[&[u8]], out: &mut Vec<u8>) -> Result<(), XbeeEncodeError> {
    let total: usize = parts.iter().map(|p| p.len()).sum();
    let len = u16::try_from(total).map_err(|_| XbeeEncodeError::TooLong(total))?;
    out.reserve(total + total / 8 + 8);
    out.push(START);
    extend_escaped(out, &len.to_be_bytes());
    let mut sum: u8 = 0;
    for part in parts {
        sum = part.iter().fold(sum, |s, &b| s.wrapping_add(b));
        extend_escaped(out, part);
    }
    push_escaped(out, 0xFF - sum);
    Ok(())
}

/// Append one escaped API frame carrying `frame_data` (API id first) to `out`.
pub fn encode_api_frame(frame_data: &[u8], out: &mut Vec<u8>) -> Result<(), XbeeEncodeError> {
    encode_api_frame_parts(&[frame_data], out)
}

/// Append a broadcast Transmit Request (0x10) with `rf_data` to `out`. `frame_id` 0 asks for no
/// Transmit Status.
pub fn encode_transmit_request(frame_id: u8, rf_data: &[u8], out: &mut Vec<u8>) -> Result<(), XbeeEncodeError> {
    let mut header = [0u8; TRANSMIT_REQUEST_HEADER];
    header[0] = API_TRANSMIT_REQUEST;
    header[1] = frame_id;
    header[2..10].copy_from_slice(&BROADCAST_64.to_be_bytes());
    header[10..12].copy_from_slice(&BROADCAST_16.to_be_bytes());
    header[12] = 0; // broadcast radius: maximum hops
    header[13] = 0; // transmit options: module default
    encode_api_frame_parts(&[&header, rf_data], out)
}

/// Append a local AT Command (0x08) `command` with `parameter` (empty: a query) to `out`.
pub fn encode_at_command(frame_id: u8, command: [u8; 2], parameter: &[u8], out: &mut Vec<u8>) -> Result<(), XbeeEncodeError> {
    encode_api_frame_parts(&[&[API_AT_COMMAND, frame_id, command[0], command[1]], parameter], out)
}

/// A decoded API frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum XbeeFrame {
    /// 0x10, as sent by a host (seen when two hosts are wired back to back).
    TransmitRequest {
        /// Frame id.
        frame_id: u8,
        /// Destination 64-bit address.
        destination_64: u64,
        /// Destination 16-bit address.
        destination_16: u16,
        /// Broadcast radius.
        radius: u8,
        /// Options.
        options: u8,
        /// Payload.
        rf_data: Vec<u8>,
    },
    /// 0x8B.
    TransmitStatus {
        /// Frame id of the request.
        frame_id: u8,
        /// 16-bit destination.
        destination_16: u16,
        /// Retries.
        retry_count: u8,
        /// 0 = success.
        delivery_status: u8,
        /// Discovery status.
        discovery_status: u8,
    },
    /// 0x90.
    ReceivePacket {
        /// Source 64-bit address.
        source_64: u64,
        /// Source 16-bit address.
        source_16: u16,
        /// Receive options.
        options: u8,
        /// Payload.
        rf_data: Vec<u8>,
    },
    /// 0x88: the answer to a local AT command.
    AtCommandResponse {
        /// Frame id of the command.
        frame_id: u8,
        /// The two-letter command.
        command: [u8; 2],
        /// 0 = OK, 1 = error, 2 = invalid command, 3 = invalid parameter.
        status: u8,
        /// The value read (big-endian for numbers), empty for a set.
        value: Vec<u8>,
    },
    /// Any other API id (valid checksum), passed through.
    Other {
        /// API id.
        api_id: u8,
        /// The rest of the frame data.
        data: Vec<u8>,
    },
}

/// Frame data (API id first, checksum removed) → frame. `None` if too short for its type.
pub fn parse_frame_data(data: &[u8]) -> Option<XbeeFrame> {
    let (&api_id, rest) = data.split_first()?;
    let u64_at = |s: &[u8], i: usize| s.get(i..i + 8).and_then(|b| b.try_into().ok()).map(u64::from_be_bytes);
    let u16_at = |s: &[u8], i: usize| s.get(i..i + 2).and_then(|b| b.try_into().ok()).map(u16::from_be_bytes);
    Some(match api_id {
        API_TRANSMIT_REQUEST => XbeeFrame::TransmitRequest {
            frame_id: *rest.first()?,
            destination_64: u64_at(rest, 1)?,
            destination_16: u16_at(rest, 9)?,
            radius: *rest.get(11)?,
            options: *rest.get(12)?,
            rf_data: rest.get(13..)?.to_vec(),
        },
        API_TRANSMIT_STATUS => {
            if rest.len() != 6 {
                return None;
            }
            XbeeFrame::TransmitStatus {
                frame_id: *rest.first()?,
                destination_16: u16_at(rest, 1)?,
                retry_count: *rest.get(3)?,
                delivery_status: *rest.get(4)?,
                discovery_status: *rest.get(5)?,
            }
        }
        API_RECEIVE_PACKET => XbeeFrame::ReceivePacket {
            source_64: u64_at(rest, 0)?,
            source_16: u16_at(rest, 8)?,
            options: *rest.get(10)?,
            rf_data: rest.get(11..)?.to_vec(),
        },
        API_AT_COMMAND_RESPONSE => XbeeFrame::AtCommandResponse {
            frame_id: *rest.first()?,
            command: [*rest.get(1)?, *rest.get(2)?],
            status: *rest.get(3)?,
            value: rest.get(4..)?.to_vec(),
        },
        _ => XbeeFrame::Other { api_id, data: rest.to_vec() },
    })
}

/// Decoder counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct XbeeCounters {
    /// Frames decoded.
    pub frames_ok: u64,
    /// Frames with a wrong checksum.
    pub checksum_errors: u64,
    /// Partial frames abandoned at an unescaped 0x7E.
    pub resyncs: u64,
    /// Partial frames dropped after the inter-byte timeout.
    pub timeouts: u64,
    /// Frames announcing more than the maximum length.
    pub oversized: u64,
    /// Valid-checksum frames too short for their API id (or zero length).
    pub malformed: u64,
    /// Bytes outside any frame.
    pub junk_bytes: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    LengthHigh,
    LengthLow(u8),
    Data { length: u16 },
    Checksum,
}

/// Streaming API-mode-2 decoder: feed chunks of any size with the time they arrived.
#[derive(Debug, Clone)]
pub struct XbeeDecoder {
    state: State,
    escaped: bool,
    data: Vec<u8>,
    sum: u8,
    max_frame_data: usize,
    inter_byte_timeout_ns: u64,
    last_byte_ns: Option<u64>,
    counters: XbeeCounters,
}

impl XbeeDecoder {
    /// A decoder accepting frame data up to `max_frame_data` bytes, dropping partial frames
    /// whose bytes are more than `inter_byte_timeout_ns` apart.
    pub fn new(max_frame_data: usize, inter_byte_timeout_ns: u64) -> Self {
        Self {
            state: State::Idle,
            escaped: false,
            data: Vec::with_capacity(max_frame_data.min(4096)),
            sum: 0,
            max_frame_data,
            inter_byte_timeout_ns,
            last_byte_ns: None,
            counters: XbeeCounters::default(),
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> XbeeCounters {
        self.counters
    }

    fn restart(&mut self, state: State) {
        self.state = state;
        self.escaped = false;
        self.data.clear();
        self.sum = 0;
    }

    /// Feed `bytes` received at `now_ns`; complete frames are appended to `out`.
    pub fn push(&mut self, bytes: &[u8], now_ns: u64, out: &mut Vec<XbeeFrame>) {
        if bytes.is_empty() {
            return;
        }
        if self.state != State::Idle {
            if let Some(last) = self.last_byte_ns {
                if now_ns.saturating_sub(last) > self.inter_byte_timeout_ns {
                    self.counters.timeouts += 1;
                    self.restart(State::Idle);
                }
            }
        }
        self.last_byte_ns = Some(now_ns);
        let mut position = 0;
        while position < bytes.len() {
            // Fast paths, byte for byte the same as the state machine below: outside a frame skip
            // junk up to the next delimiter; inside the frame data copy the run of plain bytes
            // (no delimiter, no escape) the frame still needs in one go.
            let rest = &bytes[position..];
            match self.state {
                State::Idle => {
                    let run = rest.iter().position(|&b| b == START).unwrap_or(rest.len());
                    if run > 0 {
                        self.counters.junk_bytes += run as u64;
                        position += run;
                        continue;
                    }
                }
                State::Data { length } if !self.escaped => {
                    let need = usize::from(length).saturating_sub(self.data.len());
                    let window = &rest[..rest.len().min(need)];
                    let run = window.iter().position(|&b| b == START || b == ESCAPE).unwrap_or(window.len());
                    if run > 0 {
                        let plain = &window[..run];
                        self.data.extend_from_slice(plain);
                        self.sum = plain.iter().fold(self.sum, |s, &b| s.wrapping_add(b));
                        if self.data.len() == usize::from(length) {
                            self.state = State::Checksum;
                        }
                        position += run;
                        continue;
                    }
                }
                _ => {}
            }
            let raw = bytes[position];
            position += 1;
            if raw == START {
                if self.state != State::Idle {
                    self.counters.resyncs += 1;
                }
                self.restart(State::LengthHigh);
                continue;
            }
            if self.state == State::Idle {
                self.counters.junk_bytes += 1;
                continue;
            }
            if raw == ESCAPE && !self.escaped {
                self.escaped = true;
                continue;
            }
            let b = if self.escaped { raw ^ 0x20 } else { raw };
            self.escaped = false;
            match self.state {
                State::Idle => {}
                State::LengthHigh => self.state = State::LengthLow(b),
                State::LengthLow(high) => {
                    let length = u16::from_be_bytes([high, b]);
                    if length == 0 {
                        self.counters.malformed += 1;
                        self.restart(State::Idle);
                    } else if usize::from(length) > self.max_frame_data {
                        self.counters.oversized += 1;
                        self.restart(State::Idle);
                    } else {
                        self.state = State::Data { length };
                    }
                }
                State::Data { length } => {
                    self.data.push(b);
                    self.sum = self.sum.wrapping_add(b);
                    if self.data.len() == usize::from(length) {
                        self.state = State::Checksum;
                    }
                }
                State::Checksum => {
                    if self.sum.wrapping_add(b) == 0xFF {
                        match parse_frame_data(&self.data) {
                            Some(f) => {
                                self.counters.frames_ok += 1;
                                out.push(f);
                            }
                            None => self.counters.malformed += 1,
                        }
                    } else {
                        self.counters.checksum_errors += 1;
                    }
                    self.restart(State::Idle);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digi_reference_transmit_request() {
        // Digi's documented 0x10 example (API mode 1): frame id 1 to 0013A200400A0127, 0xFFFE,
        // "TxData0A": 7E 00 16 10 01 00 13 A2 00 40 0A 01 27 FF FE 00 00 54 78 44 61 74 61 30 41 13.
        // In mode 2 the address byte 0x13 and the checksum 0x13 are escaped to 7D 33.
        let mut data = vec![0x10, 0x01, 0x00, 0x13, 0xA2, 0x00, 0x40, 0x0A, 0x01, 0x27, 0xFF, 0xFE, 0x00, 0x00];
        data.extend_from_slice(b"TxData0A");
        let mut out = Vec::new();
        encode_api_frame(&data, &mut out).unwrap();
        let expected = [
            0x7E, 0x00, 0x16, 0x10, 0x01, 0x00, 0x7D, 0x33, 0xA2, 0x00, 0x40, 0x0A, 0x01, 0x27, 0xFF, 0xFE, 0x00, 0x00, 0x54, 0x78, 0x44,
            0x61, 0x74, 0x61, 0x30, 0x41, 0x7D, 0x33,
        ];
        assert_eq!(out, expected);
        // the broadcast request: same fields with 000000000000FFFF; checksum 0x3C (by hand)
        let mut b = Vec::new();
        encode_transmit_request(1, b"TxData0A", &mut b).unwrap();
        assert_eq!(&b[..17], &[0x7E, 0x00, 0x16, 0x10, 0x01, 0, 0, 0, 0, 0, 0, 0xFF, 0xFF, 0xFF, 0xFE, 0x00, 0x00]);
        assert_eq!(b.last(), Some(&0x3C));
        let mut d = XbeeDecoder::new(300, u64::MAX);
        let mut frames = Vec::new();
        d.push(&out, 0, &mut frames);
        assert_eq!(
            frames,
            vec![XbeeFrame::TransmitRequest {
                frame_id: 1,
                destination_64: 0x0013_A200_400A_0127,
                destination_16: 0xFFFE,
                radius: 0,
                options: 0,
                rf_data: b"TxData0A".to_vec()
            }]
        );
    }

    #[test]
    fn digi_reference_at_command_and_response() {
        // Digi's documented local AT Command example (query NJ, frame id 1):
        // 7E 00 04 08 01 4E 4A 5E
        let mut out = Vec::new();
        encode_at_command(1, *b"NJ", &[], &mut out).unwrap();
        assert_eq!(out, [0x7E, 0x00, 0x04, 0x08, 0x01, 0x4E, 0x4A, 0x5E]);
        // its response (status OK, value 0xFF): 7E 00 06 88 01 4E 4A 00 FF checksum
        let data = [0x88, 0x01, 0x4E, 0x4A, 0x00, 0xFF];
        let mut frame = Vec::new();
        encode_api_frame(&data, &mut frame).unwrap();
        assert_eq!(frame.last(), Some(&(0xFF - data.iter().fold(0u8, |s, &b| s.wrapping_add(b)))));
        let mut d = XbeeDecoder::new(300, u64::MAX);
        let mut frames = Vec::new();
        d.push(&frame, 0, &mut frames);
        assert_eq!(frames, vec![XbeeFrame::AtCommandResponse { frame_id: 1, command: *b"NJ", status: 0, value: vec![0xFF] }]);
        assert_eq!(parse_frame_data(&[0x88, 0x01, 0x4E]), None, "too short for a response");
    }

    #[test]
    fn escapes_every_special_byte() {
        let mut out = Vec::new();
        encode_api_frame(&[0x7E, 0x7D, 0x11, 0x13, 0x20], &mut out).unwrap();
        // length 5, data escaped, checksum 0xFF − (0x7E+0x7D+0x11+0x13+0x20 = 0x13F → 0x3F) = 0xC0
        assert_eq!(out, vec![0x7E, 0x00, 0x05, 0x7D, 0x5E, 0x7D, 0x5D, 0x7D, 0x31, 0x7D, 0x33, 0x20, 0xC0]);
        assert_eq!(out.iter().filter(|&&b| b == START).count(), 1);
    }

    #[test]
    fn checksum_resync_timeout() {
        let mut d = XbeeDecoder::new(300, 100);
        let mut out = Vec::new();
        let mut good = Vec::new();
        encode_api_frame(&[API_TRANSMIT_STATUS, 1, 0xFF, 0xFE, 0, 0, 0], &mut good).unwrap();
        let mut bad = good.clone();
        let last = bad.len() - 1;
        bad[last] ^= 0x01;
        d.push(b"junk", 0, &mut out);
        d.push(&good[..5], 0, &mut out); // cut ...
        d.push(&good, 10, &mut out); // ... by the next delimiter
        d.push(&bad, 20, &mut out);
        d.push(&good[..4], 30, &mut out);
        d.push(&good[4..], 1000, &mut out); // too late: dropped, rest is junk
        d.push(&good, 2000, &mut out);
        let c = d.counters();
        assert_eq!(out.len(), 2);
        assert_eq!(
            out[0],
            XbeeFrame::TransmitStatus { frame_id: 1, destination_16: 0xFFFE, retry_count: 0, delivery_status: 0, discovery_status: 0 }
        );
        assert_eq!((c.frames_ok, c.resyncs, c.checksum_errors, c.timeouts), (2, 1, 1, 1));
        assert!(c.junk_bytes >= 4);
    }

    /// The run-copying fast paths are invisible: a hostile stream (frames, junk, stray escapes
    /// and delimiters, flipped bytes) gives the same frames and counters whether it is pushed at
    /// once, byte by byte, or in random chunks.
    #[test]
    fn chunking_does_not_matter() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..200 {
            let mut stream = Vec::new();
            for _ in 0..rng.gen_range(1..6) {
                let len = rng.gen_range(0..60);
                let payload: Vec<u8> =
                    (0..len).map(|_| if rng.gen_bool(0.2) { [START, ESCAPE, XON, XOFF][rng.gen_range(0..4)] } else { rng.gen() }).collect();
                encode_transmit_request(rng.gen(), &payload, &mut stream).unwrap();
                for _ in 0..rng.gen_range(0..4) {
                    stream.push(if rng.gen_bool(0.3) { [START, ESCAPE][rng.gen_range(0..2)] } else { rng.gen() });
                }
                if rng.gen_bool(0.2) && !stream.is_empty() {
                    let i = rng.gen_range(0..stream.len());
                    stream[i] ^= 1 << rng.gen_range(0..8);
                }
            }
            let run = |chunks: &mut dyn FnMut(usize) -> usize| {
                let mut d = XbeeDecoder::new(300, u64::MAX);
                let mut out = Vec::new();
                let mut i = 0;
                while i < stream.len() {
                    let n = chunks(stream.len() - i).max(1).min(stream.len() - i);
                    d.push(&stream[i..i + n], 0, &mut out);
                    i += n;
                }
                (out, d.counters())
            };
            let whole = run(&mut |rest| rest);
            let bytewise = run(&mut |_| 1);
            let mut chunk_rng = rand_chacha::ChaCha8Rng::seed_from_u64(stream.len() as u64);
            let random = run(&mut |_| chunk_rng.gen_range(1..40));
            assert_eq!(whole, bytewise);
            assert_eq!(whole, random);
        }
    }
}
