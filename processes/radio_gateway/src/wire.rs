//! The radio wire format (version 2): encoding, authentication, total decoding.
//!
//! See the crate documentation for the layout.

use hmac::{Hmac, Mac};
use sensor_ingest::SensorKind;
use sha2::Sha256;

/// Wire format version carried in byte 0.
pub const VERSION: u8 = 2;
/// Length of the truncated HMAC-SHA-256 tag (bytes): 128 bits, NIST SP 800-107's floor for
/// truncation keeps forgery at 2^-128 per try.
pub const TAG_LEN: usize = 16;
/// Header: version, sender, counter (u64), record count.
pub const HEADER_LEN: usize = 1 + 1 + 8 + 1;
/// Smallest possible frame (no records).
pub const MIN_FRAME_LEN: usize = HEADER_LEN + TAG_LEN;
/// Encoded length of a measurement record.
pub const MEASUREMENT_RECORD_LEN: usize = 43;
/// Encoded length of a state record.
pub const STATE_RECORD_LEN: usize = 33;
/// Encoded length of an MLE record.
pub const MLE_RECORD_LEN: usize = 73;

const TYPE_MEASUREMENT: u8 = 0x01;
const TYPE_STATE: u8 = 0x02;
const TYPE_MLE: u8 = 0x03;

/// Measurement record flag: `value` is hysteresis-compensated (`ipc_types::MEASUREMENT_COMPENSATED`).
pub const FLAG_COMPENSATED: u8 = 0x01;

/// One own measurement, as shared (value, sensor kind, stamp, position, and what the receiving
/// estimator needs to deduplicate and weigh it: the sender's sequence number and f_s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasurementRecord {
    /// The measuring agent's measurement sequence number (`Measurement::header.seq`), the
    /// receivers' deduplication key.
    pub seq: u64,
    /// When the sensor sampled (mission ns).
    pub stamp_ns: u64,
    /// Which sensor.
    pub sensor_kind: SensorKind,
    /// `FLAG_*` bits (unknown bits are carried, not interpreted).
    pub flags: u8,
    /// The sensor's sampling frequency f_s (Hz, sent as f32), used by eq 12.
    pub sample_rate_hz: f64,
    /// Compensated concentration (sent as f32).
    pub value: f64,
    /// Uncompensated concentration (sent as f32).
    pub raw_value: f64,
    /// Position at the sample (ENU m, sent as f32: 0.1 mm resolution at 1 km).
    pub position_m: [f64; 3],
}

/// Own position and velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateRecord {
    /// When the state is valid (mission ns).
    pub stamp_ns: u64,
    /// Position (ENU m, sent as f32).
    pub position_m: [f64; 3],
    /// Velocity (ENU m/s, sent as f32).
    pub velocity_m_s: [f64; 3],
}

/// An MLE particle α = [x_s, y_s, z_s, Q, v, θ, D, τ] (eq 14), sent as f64.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MleRecord {
    /// When the estimate was made (mission ns).
    pub stamp_ns: u64,
    /// Source terms.
    pub source_terms: [f64; 8],
}

/// One payload record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Record {
    /// A measurement.
    Measurement(MeasurementRecord),
    /// A vehicle state.
    State(StateRecord),
    /// An MLE share.
    Mle(MleRecord),
}

impl Record {
    /// Encoded length (bytes).
    pub fn encoded_len(&self) -> usize {
        match self {
            Record::Measurement(_) => MEASUREMENT_RECORD_LEN,
            Record::State(_) => STATE_RECORD_LEN,
            Record::Mle(_) => MLE_RECORD_LEN,
        }
    }
}

/// Why a frame could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// More than 255 records or longer than the MTU.
    #[error("frame too large: {0} bytes")]
    TooLarge(usize),
    /// A value is NaN/infinite (or overflows f32).
    #[error("non-finite value")]
    NonFinite,
}

/// Why a received frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// Shorter than its header, tag or records say.
    #[error("truncated frame")]
    Truncated,
    /// Longer than the MTU.
    #[error("oversized frame")]
    Oversized,
    /// Unknown version.
    #[error("wrong version")]
    WrongVersion,
    /// Unknown record type, bad sensor kind or trailing bytes.
    #[error("malformed frame")]
    Malformed,
    /// The tag does not verify under the team key (spoofed or tampered).
    #[error("bad authentication tag")]
    BadTag,
    /// A value is NaN or infinite.
    #[error("non-finite value")]
    NonFinite,
    /// Counter already seen or left of the replay window.
    #[error("replayed frame")]
    Replayed,
    /// Counter too far from the current mission time, from a sender whose clock otherwise
    /// agrees with ours (an old frame: delayed, or replayed to a receiver that lost its windows).
    #[error("stale frame")]
    Stale,
    /// Counter too far from the current mission time because the sender's clock is off: its
    /// recent frames' measured offset is beyond the tolerance too.
    #[error("frame from a teammate whose clock is beyond the tolerance")]
    ClockSkew,
    /// Our own frame echoed back (multicast loop, broadcast).
    #[error("own frame")]
    OwnEcho,
}

/// HMAC-SHA-256 under the team key, with the key schedule computed once.
#[derive(Clone)]
pub struct Authenticator {
    mac: Hmac<Sha256>,
}

impl std::fmt::Debug for Authenticator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Authenticator(..)")
    }
}

impl Authenticator {
    /// From the shared team key (any length; ≥ 32 random bytes recommended).
    pub fn new(team_key: &[u8]) -> Self {
        // HMAC accepts keys of any length: new_from_slice cannot fail for Hmac
        let mac = match Hmac::<Sha256>::new_from_slice(team_key) {
            Ok(m) => m,
            Err(_) => unreachable_hmac(),
        };
        Self { mac }
    }

    /// The truncated tag of `data`.
    pub fn tag(&self, data: &[u8]) -> [u8; TAG_LEN] {
        let mut m = self.mac.clone();
        m.update(data);
        let full = m.finalize().into_bytes();
        let mut tag = [0u8; TAG_LEN];
        tag.copy_from_slice(&full[..TAG_LEN]);
        tag
    }

    /// Constant-time check of a truncated tag.
    pub fn verify(&self, data: &[u8], tag: &[u8]) -> bool {
        let mut m = self.mac.clone();
        m.update(data);
        tag.len() == TAG_LEN && m.verify_truncated_left(tag).is_ok()
    }
}

#[cold]
fn unreachable_hmac() -> Hmac<Sha256> {
    // HMAC's KeyInit accepts every key length; keep a total fallback anyway
    match Hmac::<Sha256>::new_from_slice(&[0u8; 32]) {
        Ok(m) => m,
        Err(_) => unreachable!("HMAC accepts 32-byte keys"),
    }
}

fn put_f32(out: &mut Vec<u8>, v: f64) -> Result<(), EncodeError> {
    let f = v as f32;
    if !f.is_finite() {
        return Err(EncodeError::NonFinite);
    }
    out.extend_from_slice(&f.to_le_bytes());
    Ok(())
}

fn put_f64(out: &mut Vec<u8>, v: f64) -> Result<(), EncodeError> {
    if !v.is_finite() {
        return Err(EncodeError::NonFinite);
    }
    out.extend_from_slice(&v.to_le_bytes());
    Ok(())
}

fn encode_record(record: &Record, out: &mut Vec<u8>) -> Result<(), EncodeError> {
    match record {
        Record::Measurement(m) => {
            out.push(TYPE_MEASUREMENT);
            out.push(m.sensor_kind.code());
            out.push(m.flags);
            out.extend_from_slice(&m.seq.to_le_bytes());
            out.extend_from_slice(&m.stamp_ns.to_le_bytes());
            put_f32(out, m.value)?;
            put_f32(out, m.raw_value)?;
            put_f32(out, m.sample_rate_hz)?;
            for v in m.position_m {
                put_f32(out, v)?;
            }
        }
        Record::State(s) => {
            out.push(TYPE_STATE);
            out.extend_from_slice(&s.stamp_ns.to_le_bytes());
            for v in s.position_m.iter().chain(&s.velocity_m_s) {
                put_f32(out, *v)?;
            }
        }
        Record::Mle(m) => {
            out.push(TYPE_MLE);
            out.extend_from_slice(&m.stamp_ns.to_le_bytes());
            for v in m.source_terms {
                put_f64(out, v)?;
            }
        }
    }
    Ok(())
}

/// Encoded length of a frame holding `records`.
pub fn frame_len(records: &[Record]) -> usize {
    MIN_FRAME_LEN + records.iter().map(Record::encoded_len).sum::<usize>()
}

/// Encode and authenticate a frame into `out` (cleared first); at most `max_len` bytes.
pub fn encode_frame(
    auth: &Authenticator,
    sender: u8,
    counter: u64,
    records: &[Record],
    max_len: usize,
    out: &mut Vec<u8>,
) -> Result<(), EncodeError> {
    let len = frame_len(records);
    if records.len() > usize::from(u8::MAX) || len > max_len {
        return Err(EncodeError::TooLarge(len));
    }
    out.clear();
    out.reserve(len);
    out.push(VERSION);
    out.push(sender);
    out.extend_from_slice(&counter.to_le_bytes());
    out.push(records.len() as u8);
    for r in records {
        if let Err(e) = encode_record(r, out) {
            out.clear();
            return Err(e);
        }
    }
    let tag = auth.tag(out);
    out.extend_from_slice(&tag);
    Ok(())
}

/// A frame that passed length, version, structure and tag checks (not yet the replay check).
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedFrame {
    /// Sending agent.
    pub sender: u8,
    /// Sender's frame counter.
    pub counter: u64,
    /// Payload records, in frame order.
    pub records: Vec<Record>,
}

/// Reads little-endian fields from a slice without ever panicking.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
        let (head, rest) = self.bytes.split_first_chunk::<N>()?;
        self.bytes = rest;
        Some(*head)
    }
    fn u8(&mut self) -> Option<u8> {
        self.take::<1>().map(|b| b[0])
    }
    fn u64(&mut self) -> Option<u64> {
        self.take::<8>().map(u64::from_le_bytes)
    }
    fn f32(&mut self) -> Option<f64> {
        self.take::<4>().map(|b| f64::from(f32::from_le_bytes(b)))
    }
    fn f64(&mut self) -> Option<f64> {
        self.take::<8>().map(f64::from_le_bytes)
    }
}

fn record_len(record_type: u8) -> Option<usize> {
    match record_type {
        TYPE_MEASUREMENT => Some(MEASUREMENT_RECORD_LEN),
        TYPE_STATE => Some(STATE_RECORD_LEN),
        TYPE_MLE => Some(MLE_RECORD_LEN),
        _ => None,
    }
}

fn decode_record(r: &mut Reader<'_>) -> Result<Record, FrameError> {
    let t = r.u8().ok_or(FrameError::Truncated)?;
    let finite3 = |a: [f64; 3]| a.iter().all(|v| v.is_finite());
    let rec = match t {
        TYPE_MEASUREMENT => {
            let kind = r.u8().ok_or(FrameError::Truncated)?;
            let sensor_kind = SensorKind::from_code(kind).ok_or(FrameError::Malformed)?;
            let flags = r.u8().ok_or(FrameError::Truncated)?;
            let seq = r.u64().ok_or(FrameError::Truncated)?;
            let stamp_ns = r.u64().ok_or(FrameError::Truncated)?;
            let mut v = [0.0; 6];
            for x in &mut v {
                *x = r.f32().ok_or(FrameError::Truncated)?;
            }
            if !v.iter().all(|x| x.is_finite()) {
                return Err(FrameError::NonFinite);
            }
            Record::Measurement(MeasurementRecord {
                seq,
                stamp_ns,
                sensor_kind,
                flags,
                value: v[0],
                raw_value: v[1],
                sample_rate_hz: v[2],
                position_m: [v[3], v[4], v[5]],
            })
        }
        TYPE_STATE => {
            let stamp_ns = r.u64().ok_or(FrameError::Truncated)?;
            let mut v = [0.0; 6];
            for x in &mut v {
                *x = r.f32().ok_or(FrameError::Truncated)?;
            }
            let (p, q) = ([v[0], v[1], v[2]], [v[3], v[4], v[5]]);
            if !finite3(p) || !finite3(q) {
                return Err(FrameError::NonFinite);
            }
            Record::State(StateRecord { stamp_ns, position_m: p, velocity_m_s: q })
        }
        TYPE_MLE => {
            let stamp_ns = r.u64().ok_or(FrameError::Truncated)?;
            let mut a = [0.0; 8];
            for x in &mut a {
                *x = r.f64().ok_or(FrameError::Truncated)?;
            }
            if !a.iter().all(|x| x.is_finite()) {
                return Err(FrameError::NonFinite);
            }
            Record::Mle(MleRecord { stamp_ns, source_terms: a })
        }
        _ => return Err(FrameError::Malformed),
    };
    Ok(rec)
}

/// Check a frame's length, version and record structure, verify its tag, then decode its
/// records. Total: any bytes give `Ok` or one [`FrameError`]. Structure is checked before the
/// tag (it reads only lengths and type bytes) so that a cut frame is counted as truncated rather
/// than spoofed; values are read only after the tag verified.
pub fn decode_frame(auth: &Authenticator, bytes: &[u8], max_len: usize) -> Result<DecodedFrame, FrameError> {
    if bytes.len() > max_len {
        return Err(FrameError::Oversized);
    }
    let Some(&version) = bytes.first() else {
        return Err(FrameError::Truncated);
    };
    if version != VERSION {
        return Err(FrameError::WrongVersion);
    }
    if bytes.len() < MIN_FRAME_LEN {
        return Err(FrameError::Truncated);
    }
    let (body, tag) = bytes.split_at(bytes.len() - TAG_LEN);
    let (Some(&sender), Some(&count)) = (body.get(1), body.get(HEADER_LEN - 1)) else {
        return Err(FrameError::Truncated);
    };
    // structural walk: record types and lengths must add up to exactly the body
    let mut offset = HEADER_LEN;
    for _ in 0..count {
        let Some(&t) = body.get(offset) else {
            return Err(FrameError::Truncated);
        };
        offset += record_len(t).ok_or(FrameError::Malformed)?;
    }
    if offset > body.len() {
        return Err(FrameError::Truncated);
    }
    if offset < body.len() {
        return Err(FrameError::Malformed);
    }
    if !auth.verify(body, tag) {
        return Err(FrameError::BadTag);
    }
    let mut header = Reader { bytes: body.get(2..).unwrap_or_default() };
    let counter = header.u64().ok_or(FrameError::Truncated)?;
    let mut reader = Reader { bytes: body.get(HEADER_LEN..).unwrap_or_default() };
    let mut records = Vec::with_capacity(usize::from(count));
    for _ in 0..count {
        records.push(decode_record(&mut reader)?);
    }
    Ok(DecodedFrame { sender, counter, records })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hmac_matches_rfc_4231_case_2() {
        // RFC 4231 test case 2: key "Jefe", data "what do ya want for nothing?"
        let auth = Authenticator::new(b"Jefe");
        let tag = auth.tag(b"what do ya want for nothing?");
        let expected = [0x5b, 0xdc, 0xc1, 0x46, 0xbf, 0x60, 0x75, 0x4e, 0x6a, 0x04, 0x24, 0x26, 0x08, 0x95, 0x75, 0xc7];
        assert_eq!(tag, expected);
        assert!(auth.verify(b"what do ya want for nothing?", &expected));
        assert!(!auth.verify(b"what do ya want for nothing!", &expected));
    }

    #[test]
    fn measurement_layout_is_as_documented() {
        let auth = Authenticator::new(b"k");
        let mut out = Vec::new();
        let rec = Record::Measurement(MeasurementRecord {
            seq: 0x0a0b,
            stamp_ns: 0x0102,
            sensor_kind: SensorKind::Mps,
            flags: FLAG_COMPENSATED,
            sample_rate_hz: 0.5,
            value: 1.5,
            raw_value: 2.5,
            position_m: [3.0, 4.0, 5.0],
        });
        encode_frame(&auth, 1, 9, &[rec], 256, &mut out).unwrap();
        assert_eq!(out.len(), 27 + 43);
        assert_eq!(&out[11..14], &[0x01, 1, FLAG_COMPENSATED]);
        assert_eq!(&out[14..22], &0x0a0bu64.to_le_bytes());
        assert_eq!(&out[22..30], &0x0102u64.to_le_bytes());
        assert_eq!(&out[30..34], &1.5f32.to_le_bytes());
        assert_eq!(&out[34..38], &2.5f32.to_le_bytes());
        assert_eq!(&out[38..42], &0.5f32.to_le_bytes());
        assert_eq!(&out[42..46], &3.0f32.to_le_bytes());
        assert_eq!(&out[50..54], &5.0f32.to_le_bytes());
        let back = decode_frame(&auth, &out, 256).unwrap();
        assert_eq!(back.records, vec![rec]);
    }

    #[test]
    fn layout_is_as_documented() {
        let auth = Authenticator::new(b"k");
        let mut out = Vec::new();
        let rec = Record::State(StateRecord { stamp_ns: 0x0102, position_m: [1.0, 2.0, 3.0], velocity_m_s: [0.0; 3] });
        encode_frame(&auth, 7, 0x1122_3344_5566_7788, &[rec], 256, &mut out).unwrap();
        assert_eq!(out.len(), 27 + 33);
        assert_eq!(&out[..12], &[VERSION, 7, 0x88, 0x77, 0x66, 0x55, 0x44, 0x33, 0x22, 0x11, 1, 2]);
        assert_eq!(&out[12..14], &[0x02, 0x01]);
        assert_eq!(&out[20..24], &1.0f32.to_le_bytes());
        assert_eq!(&out[44..], &auth.tag(&out[..44]));
    }
}
