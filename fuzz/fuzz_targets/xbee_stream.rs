//! XBee API mode 2 stream decoder: any bytes, in chunks whose sizes and times come from the input.
#![no_main]
use libfuzzer_sys::fuzz_target;
use radio_gateway::xbee::XbeeDecoder;

fuzz_target!(|data: &[u8]| {
    let mut d = XbeeDecoder::new(300, 1_000);
    let mut out = Vec::new();
    let mut rest = data;
    let mut now = 0u64;
    while let Some((&n, tail)) = rest.split_first() {
        let take = usize::from(n % 64).min(tail.len());
        now += u64::from(n);
        d.push(&tail[..take], now, &mut out);
        rest = &tail[take..];
    }
    assert_eq!(d.counters().frames_ok as usize, out.len());
});
