//! Sensor line decoder: any bytes, streamed in two chunks and decoded as one line.
#![no_main]
use libfuzzer_sys::fuzz_target;
use sensor_ingest::protocol::{decode_line, LineDecoder, MAX_RAW_MAGNITUDE};

fuzz_target!(|data: &[u8]| {
    let _ = decode_line(data);
    let mut d = LineDecoder::new();
    let mut out = Vec::new();
    let cut = data.first().map_or(0, |b| usize::from(*b)).min(data.len());
    d.push(&data[..cut], &mut out);
    d.push(&data[cut..], &mut out);
    d.reset();
    assert_eq!(d.counters().lines_ok as usize, out.len());
    for l in out {
        assert!(l.raw_value.is_finite() && l.raw_value.abs() <= MAX_RAW_MAGNITUDE);
    }
});
