//! Radio wire frame: any bytes into a gateway; nothing unauthenticated is delivered.
#![no_main]
use libfuzzer_sys::fuzz_target;
use radio_gateway::{Config, Gateway};

fuzz_target!(|data: &[u8]| {
    let mut gw = Gateway::new(Config { agent_id: 9, ..Config::default() }, b"fuzz key");
    let r = gw.on_frame(data, 1_000_000_000_000);
    // forging a 128-bit tag is not something a fuzzer can do
    assert!(r.is_err());
    assert_eq!(gw.counters().frames_received(), 1);
});
