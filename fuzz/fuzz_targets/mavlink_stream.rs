//! The controller's MAVLink input: any bytes, in chunks whose sizes and arrival times come from
//! the input, into `MavlinkLink::feed` (frame search, MAVLink 1 and 2 headers, CRC, signature,
//! the `mavlink` crate's message parser, the vehicle-state update), unsigned and signed.
#![no_main]
use controller::mavlink_link::LinkConfig;
use controller::MavlinkLink;
use libfuzzer_sys::fuzz_target;

const SIGNING_KEY_HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";

fuzz_target!(|data: &[u8]| {
    let Some((&mode, data)) = data.split_first() else { return };
    let config = if mode & 1 == 0 {
        LinkConfig::default()
    } else {
        LinkConfig { signing_key_hex: Some(SIGNING_KEY_HEX.to_string()), accept_unsigned: mode & 2 != 0, ..LinkConfig::default() }
    };
    let Ok(mut link) = MavlinkLink::new(config, 0) else { return };
    let mut rest = data;
    let mut now = 0u64;
    while let Some((&n, tail)) = rest.split_first() {
        let take = usize::from(n % 128).min(tail.len());
        now += u64::from(n) * 1_000_000;
        let _ = link.feed(now, &tail[..take]);
        let _ = link.poll_outgoing(now);
        rest = &tail[take..];
    }
    // whatever arrived, the state handed to the controller is finite
    if let Some(state) = link.vehicle_state() {
        assert!(state.position_m.iter().chain(state.velocity_m_s.iter()).all(|v| v.is_finite()));
    }
});
