//! The serial line protocol of the gas sensors, and its total decoder.
//!
//! # Format
//!
//! One reading per line, printable ASCII, NMEA-style:
//!
//! ```text
//! $DMS,<sensor_id>,<sensor_clock_ms>,<raw_value>,<status>*<checksum>\r\n
//! $DMS,1,301250,0.4375,00*75
//! ```
//!
//! | field | syntax | meaning |
//! |---|---|---|
//! | `$DMS` | literal | start of a line and protocol tag ("DeMAIT sensor") |
//! | `sensor_id` | decimal, 0–255 | which sensor (matched against `SensorConfig::sensor_id`) |
//! | `sensor_clock_ms` | decimal, 0–2^53 | milliseconds since the sensor powered up (its own clock) |
//! | `raw_value` | decimal float (`-1.5`, `2e-3`) with \|value\| ≤ 10^9 | native reading before calibration |
//! | `status` | two hex digits | bit 0 = sensor fault, bit 1 = sensor heater not ready; others reserved |
//! | `checksum` | two hex digits | XOR of every byte strictly between `$` and `*` |
//!
//! `\r` before `\n` is optional. A line is at most [`MAX_LINE_BYTES`] bytes from `$` to the end of
//! the checksum. Bytes outside a line (between `\n` and the next `$`) are ignored, except that
//! anything but whitespace there is counted as garbage.
//!
//! # Rejections
//!
//! The decoder never panics; each rejected line increments exactly one counter of
//! [`DecodeCounters`]: `garbage` (not the format), `truncated` (cut short by a new `$`, a
//! disconnection or a missing checksum), `oversized`, `bad_checksum`, `out_of_range` (a field too
//! large, an id above 255) or `non_finite` (`nan`, `inf`).

use serde::{Deserialize, Serialize};

/// Longest accepted line, from `$` to the last checksum digit (bytes). 96 leaves room for a
/// 20-digit clock and a 24-character float; real lines are about 30 bytes.
pub const MAX_LINE_BYTES: usize = 96;

/// Largest accepted |raw value|: beyond this the sensor is broken or the line was corrupted in a
/// way the checksum missed.
pub const MAX_RAW_MAGNITUDE: f64 = 1e9;

/// Largest accepted sensor clock (ms): 2^53, the last integer an f64 holds exactly.
pub const MAX_SENSOR_CLOCK_MS: u64 = 1 << 53;

/// Status bit: the sensor reports a fault; the reading must not be used.
pub const STATUS_FAULT: u8 = 0x01;
/// Status bit: the sensor reports its heater is not at temperature yet.
pub const STATUS_HEATER_NOT_READY: u8 = 0x02;

/// One decoded sensor line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorLine {
    /// Sensor id (0–255).
    pub sensor_id: u8,
    /// Sensor's own clock: milliseconds since it powered up.
    pub sensor_clock_ms: u64,
    /// Native reading before calibration (finite, |v| ≤ [`MAX_RAW_MAGNITUDE`]).
    pub raw_value: f64,
    /// Status bits ([`STATUS_FAULT`], [`STATUS_HEATER_NOT_READY`]).
    pub status: u8,
}

/// Why one line was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LineError {
    /// Not the protocol: wrong tag, wrong field count, bad digits, non-printable bytes.
    #[error("garbage line")]
    Garbage,
    /// The line ended before its checksum (cut by `$`, a disconnection or a lost `*CC`).
    #[error("truncated line")]
    Truncated,
    /// Longer than [`MAX_LINE_BYTES`].
    #[error("oversized line")]
    Oversized,
    /// The checksum does not match.
    #[error("checksum mismatch")]
    BadChecksum,
    /// A field is out of its range.
    #[error("field out of range")]
    OutOfRange,
    /// The raw value is NaN or infinite.
    #[error("non-finite raw value")]
    NonFinite,
}

/// Counters of the decoder: one per outcome.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecodeCounters {
    /// Lines decoded.
    pub lines_ok: u64,
    /// Lines or runs of bytes that are not the protocol.
    pub garbage: u64,
    /// Lines cut short.
    pub truncated: u64,
    /// Lines too long.
    pub oversized: u64,
    /// Lines whose checksum does not match.
    pub bad_checksum: u64,
    /// Lines with a field out of range.
    pub out_of_range: u64,
    /// Lines with a NaN / infinite value.
    pub non_finite: u64,
}

impl DecodeCounters {
    /// Total lines rejected.
    pub fn rejected(&self) -> u64 {
        self.garbage + self.truncated + self.oversized + self.bad_checksum + self.out_of_range + self.non_finite
    }

    fn count(&mut self, error: LineError) {
        match error {
            LineError::Garbage => self.garbage += 1,
            LineError::Truncated => self.truncated += 1,
            LineError::Oversized => self.oversized += 1,
            LineError::BadChecksum => self.bad_checksum += 1,
            LineError::OutOfRange => self.out_of_range += 1,
            LineError::NonFinite => self.non_finite += 1,
        }
    }
}

fn hex_digit(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

fn parse_hex_byte(s: &[u8]) -> Option<u8> {
    match s {
        [h, l] => Some(hex_digit(*h)? << 4 | hex_digit(*l)?),
        _ => None,
    }
}

fn parse_decimal(s: &[u8], max: u64) -> Result<u64, LineError> {
    if s.is_empty() || s.len() > 20 {
        return Err(if s.is_empty() { LineError::Garbage } else { LineError::OutOfRange });
    }
    let mut v: u64 = 0;
    for &b in s {
        if !b.is_ascii_digit() {
            return Err(LineError::Garbage);
        }
        v = v.checked_mul(10).and_then(|v| v.checked_add(u64::from(b - b'0'))).ok_or(LineError::OutOfRange)?;
    }
    if v > max {
        return Err(LineError::OutOfRange);
    }
    Ok(v)
}

fn parse_float(s: &[u8]) -> Result<f64, LineError> {
    // Only the characters of a decimal float; `str::parse` alone would also take "inf"/"nan",
    // which are recognised first so they are counted as non-finite rather than garbage.
    let text = std::str::from_utf8(s).map_err(|_| LineError::Garbage)?;
    let lower = text.trim_start_matches(['+', '-']).to_ascii_lowercase();
    if matches!(lower.as_str(), "nan" | "inf" | "infinity") {
        return Err(LineError::NonFinite);
    }
    if text.is_empty() || !text.bytes().all(|b| b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-')) {
        return Err(LineError::Garbage);
    }
    let v: f64 = text.parse().map_err(|_| LineError::Garbage)?;
    if !v.is_finite() {
        // e.g. "1e400" overflows to infinity
        return Err(LineError::OutOfRange);
    }
    if v.abs() > MAX_RAW_MAGNITUDE {
        return Err(LineError::OutOfRange);
    }
    Ok(v)
}

/// XOR checksum of the bytes between `$` and `*`.
pub fn checksum(body: &[u8]) -> u8 {
    body.iter().fold(0u8, |acc, b| acc ^ b)
}

/// Decode one complete line (`$` … `*CC`, without the line terminator). Total: any bytes give
/// `Ok` or one [`LineError`].
pub fn decode_line(line: &[u8]) -> Result<SensorLine, LineError> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    if line.len() > MAX_LINE_BYTES {
        return Err(LineError::Oversized);
    }
    let Some(rest) = line.strip_prefix(b"$") else {
        return Err(LineError::Garbage);
    };
    if !rest.iter().all(|b| (0x20..0x7f).contains(b)) {
        return Err(LineError::Garbage);
    }
    let Some(star) = rest.iter().position(|&b| b == b'*') else {
        return Err(LineError::Truncated);
    };
    let (body, tail) = rest.split_at(star);
    let tail = tail.get(1..).unwrap_or_default();
    if tail.len() < 2 {
        return Err(LineError::Truncated);
    }
    let Some(expected) = parse_hex_byte(tail) else {
        return Err(LineError::Garbage);
    };
    if checksum(body) != expected {
        return Err(LineError::BadChecksum);
    }
    let mut fields = body.split(|&b| b == b',');
    let (Some(tag), Some(id), Some(clock), Some(raw), Some(status), None) =
        (fields.next(), fields.next(), fields.next(), fields.next(), fields.next(), fields.next())
    else {
        return Err(LineError::Garbage);
    };
    if tag != b"DMS" {
        return Err(LineError::Garbage);
    }
    let sensor_id = parse_decimal(id, u64::from(u8::MAX))? as u8;
    let sensor_clock_ms = parse_decimal(clock, MAX_SENSOR_CLOCK_MS)?;
    let raw_value = parse_float(raw)?;
    let status = parse_hex_byte(status).ok_or(LineError::Garbage)?;
    Ok(SensorLine { sensor_id, sensor_clock_ms, raw_value, status })
}

/// Encode a line (with `\r\n`), as a sensor or the simulator would send it.
pub fn encode_line(line: &SensorLine) -> String {
    let body = format!("DMS,{},{},{},{:02X}", line.sensor_id, line.sensor_clock_ms, line.raw_value, line.status);
    format!("${}*{:02X}\r\n", body, checksum(body.as_bytes()))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DecoderState {
    /// Between lines: waiting for `$`.
    Idle { garbage_run: bool },
    /// Inside a line.
    InLine,
    /// Inside a line already rejected as oversized: skip to its end.
    Discard,
}

/// Streaming line decoder: feed it byte chunks of any size, it yields complete lines.
#[derive(Debug, Clone)]
pub struct LineDecoder {
    buffer: Vec<u8>,
    state: DecoderState,
    counters: DecodeCounters,
}

impl Default for LineDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl LineDecoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self {
            buffer: Vec::with_capacity(MAX_LINE_BYTES + 2),
            state: DecoderState::Idle { garbage_run: false },
            counters: DecodeCounters::default(),
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> DecodeCounters {
        self.counters
    }

    /// The stream was interrupted (port closed): a partial line is counted as truncated.
    pub fn reset(&mut self) {
        if self.state == DecoderState::InLine && !self.buffer.is_empty() {
            self.counters.truncated += 1;
        }
        self.buffer.clear();
        self.state = DecoderState::Idle { garbage_run: false };
    }

    /// Feed bytes; decoded lines are appended to `out`, rejections counted (and logged at debug).
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<SensorLine>) {
        for &b in bytes {
            match (self.state, b) {
                (DecoderState::InLine, b'$') => {
                    // a new line starts before the previous one ended
                    self.counters.truncated += 1;
                    self.buffer.clear();
                    self.buffer.push(b);
                }
                (_, b'$') => {
                    self.buffer.clear();
                    self.buffer.push(b);
                    self.state = DecoderState::InLine;
                }
                (DecoderState::InLine, b'\n') => {
                    match decode_line(&self.buffer) {
                        Ok(line) => {
                            self.counters.lines_ok += 1;
                            out.push(line);
                        }
                        Err(error) => {
                            tracing::debug!(%error, "sensor line rejected");
                            self.counters.count(error);
                        }
                    }
                    self.buffer.clear();
                    self.state = DecoderState::Idle { garbage_run: false };
                }
                (DecoderState::InLine, _) => {
                    // one extra byte for an optional '\r'
                    if self.buffer.len() > MAX_LINE_BYTES {
                        self.counters.oversized += 1;
                        self.buffer.clear();
                        self.state = DecoderState::Discard;
                    } else {
                        self.buffer.push(b);
                    }
                }
                (DecoderState::Discard, b'\n') => self.state = DecoderState::Idle { garbage_run: false },
                (DecoderState::Discard, _) => {}
                (DecoderState::Idle { .. }, b'\n') => self.state = DecoderState::Idle { garbage_run: false },
                (DecoderState::Idle { garbage_run }, _) => {
                    if !b.is_ascii_whitespace() && !garbage_run {
                        self.counters.garbage += 1;
                        self.state = DecoderState::Idle { garbage_run: true };
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn line(raw: f64) -> SensorLine {
        SensorLine { sensor_id: 1, sensor_clock_ms: 301_250, raw_value: raw, status: 0 }
    }

    #[test]
    fn documented_example_decodes() {
        // the example in the module docs, checksum computed by hand-independent XOR below
        let body = b"DMS,1,301250,0.4375,00";
        let cs = body.iter().fold(0u8, |a, b| a ^ b);
        let text = format!("$DMS,1,301250,0.4375,00*{cs:02X}");
        assert_eq!(decode_line(text.as_bytes()), Ok(line(0.4375)));
        assert_eq!(text, "$DMS,1,301250,0.4375,00*75");
    }

    #[test]
    fn each_rejection_has_its_counter() {
        let mut d = LineDecoder::new();
        let mut out = Vec::new();
        let good = encode_line(&line(1.0));
        d.push(b"hello\n", &mut out); // garbage between lines
        d.push(b"$DMS,1,2,3", &mut out); // cut by the next '$'
        d.push(good.as_bytes(), &mut out);
        d.push(b"$DMS,1,2,3,00*FF\n", &mut out); // bad checksum
        let nan = "DMS,1,2,NaN,00";
        d.push(format!("${nan}*{:02X}\n", checksum(nan.as_bytes())).as_bytes(), &mut out);
        let big = "DMS,300,2,1.0,00";
        d.push(format!("${big}*{:02X}\n", checksum(big.as_bytes())).as_bytes(), &mut out);
        d.push(&[b'$'; 200], &mut out); // many truncations
        d.reset();
        let long = format!("$DMS,1,2,{},00*00\n", "1".repeat(150));
        d.push(long.as_bytes(), &mut out);
        d.push(b"$DMS,1,2,3,00\n", &mut out); // no checksum
        let c = d.counters();
        assert_eq!(out, vec![line(1.0)]);
        assert_eq!(c.lines_ok, 1);
        assert_eq!(c.garbage, 1);
        assert_eq!(c.bad_checksum, 1);
        assert_eq!(c.non_finite, 1);
        assert_eq!(c.out_of_range, 1);
        assert_eq!(c.oversized, 1);
        assert_eq!(c.truncated, 1 + 200 + 1);
    }

    #[test]
    fn exponent_overflow_is_out_of_range_not_infinite_value() {
        let body = "DMS,1,2,1e400,00";
        let text = format!("${body}*{:02X}", checksum(body.as_bytes()));
        assert_eq!(decode_line(text.as_bytes()), Err(LineError::OutOfRange));
    }

    proptest! {
        #[test]
        fn round_trip(id in any::<u8>(), clock in 0u64..MAX_SENSOR_CLOCK_MS, raw in -1e9f64..1e9, status in any::<u8>()) {
            let l = SensorLine { sensor_id: id, sensor_clock_ms: clock, raw_value: raw, status };
            let text = encode_line(&l);
            let mut d = LineDecoder::new();
            let mut out = Vec::new();
            // split at an arbitrary point to exercise streaming
            let (a, b) = text.as_bytes().split_at(text.len() / 3);
            d.push(a, &mut out);
            d.push(b, &mut out);
            prop_assert_eq!(out, vec![l]);
        }

        #[test]
        fn arbitrary_bytes_never_panic_and_are_counted(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let mut d = LineDecoder::new();
            let mut out = Vec::new();
            d.push(&bytes, &mut out);
            let _ = decode_line(&bytes);
            prop_assert_eq!(d.counters().lines_ok as usize, out.len());
            for l in out {
                prop_assert!(l.raw_value.is_finite() && l.raw_value.abs() <= MAX_RAW_MAGNITUDE);
            }
        }

        #[test]
        fn single_byte_corruption_is_never_accepted_as_a_different_value(pos in 0usize..40, flip in 1u8..=255) {
            let text = encode_line(&line(12.5));
            let mut bytes = text.into_bytes();
            let n = bytes.len() - 2; // keep the terminator
            let i = pos % n;
            bytes[i] ^= flip;
            let mut d = LineDecoder::new();
            let mut out = Vec::new();
            d.push(&bytes, &mut out);
            d.reset();
            // XOR checksum detects every single-byte error in the body
            for l in &out {
                prop_assert_eq!(*l, line(12.5));
            }
        }
    }
}
