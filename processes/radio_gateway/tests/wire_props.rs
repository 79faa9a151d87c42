//! Round trips of the wire format and the XBee framing, for arbitrary contents and chunking.

use proptest::prelude::*;
use radio_gateway::wire::{decode_frame, encode_frame, frame_len, Authenticator, MeasurementRecord, MleRecord, Record, StateRecord};
use radio_gateway::xbee::{encode_api_frame, encode_transmit_request, XbeeDecoder, XbeeFrame};
use sensor_ingest::SensorKind;

fn f32v() -> impl Strategy<Value = f64> {
    // values that survive the f32 wire exactly
    (-1e6f32..1e6f32).prop_map(f64::from)
}

fn record() -> impl Strategy<Value = Record> {
    prop_oneof![
        ((any::<u64>(), any::<u64>(), any::<u8>(), f32v()), any::<bool>(), f32v(), f32v(), [f32v(), f32v(), f32v()]).prop_map(
            |((seq, stamp_ns, flags, sample_rate_hz), mps, value, raw_value, position_m)| {
                Record::Measurement(MeasurementRecord {
                    seq,
                    stamp_ns,
                    sensor_kind: if mps { SensorKind::Mps } else { SensorKind::Mox },
                    flags,
                    sample_rate_hz,
                    value,
                    raw_value,
                    position_m,
                })
            }
        ),
        (any::<u64>(), [f32v(), f32v(), f32v()], [f32v(), f32v(), f32v()])
            .prop_map(|(stamp_ns, position_m, velocity_m_s)| Record::State(StateRecord { stamp_ns, position_m, velocity_m_s })),
        (any::<u64>(), proptest::array::uniform8(-1e300f64..1e300))
            .prop_map(|(stamp_ns, source_terms)| Record::Mle(MleRecord { stamp_ns, source_terms })),
    ]
}

proptest! {
    #[test]
    fn wire_round_trip(sender in any::<u8>(), counter in any::<u64>(), records in proptest::collection::vec(record(), 0..8)) {
        let auth = Authenticator::new(b"team key");
        let mut out = Vec::new();
        let fits = frame_len(&records) <= 256;
        match encode_frame(&auth, sender, counter, &records, 256, &mut out) {
            Ok(()) => {
                prop_assert!(fits);
                prop_assert_eq!(out.len(), frame_len(&records));
                let d = decode_frame(&auth, &out, 256).unwrap();
                prop_assert_eq!(d.sender, sender);
                prop_assert_eq!(d.counter, counter);
                prop_assert_eq!(d.records, records);
                // a different key never verifies
                prop_assert!(decode_frame(&Authenticator::new(b"other key"), &out, 256).is_err());
            }
            Err(_) => prop_assert!(!fits),
        }
    }

    #[test]
    fn xbee_round_trip_any_chunking(payloads in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..256), 1..6),
                                    junk in proptest::collection::vec(any::<u8>().prop_filter("no delimiter", |b| *b != 0x7E), 0..20),
                                    cuts in proptest::collection::vec(1usize..64, 1..40)) {
        let mut stream = junk.clone();
        for (i, p) in payloads.iter().enumerate() {
            encode_transmit_request(i as u8 + 1, p, &mut stream).unwrap();
        }
        // escaped stream: 0x7E only as delimiters
        prop_assert_eq!(stream.iter().filter(|&&b| b == 0x7E).count(), payloads.len());
        let mut d = XbeeDecoder::new(300, u64::MAX);
        let mut out = Vec::new();
        let mut rest = &stream[..];
        let mut k = 0;
        while !rest.is_empty() {
            let n = cuts[k % cuts.len()].min(rest.len());
            d.push(&rest[..n], 0, &mut out);
            rest = &rest[n..];
            k += 1;
        }
        let got: Vec<Vec<u8>> = out.into_iter().map(|f| match f {
            XbeeFrame::TransmitRequest { rf_data, destination_64, destination_16, .. } => {
                assert_eq!((destination_64, destination_16), (0xFFFF, 0xFFFE));
                rf_data
            }
            other => panic!("unexpected {other:?}"),
        }).collect();
        prop_assert_eq!(got, payloads);
        prop_assert_eq!(d.counters().junk_bytes as usize, junk.len());
    }

    #[test]
    fn receive_packet_parses(source in any::<u64>(), data in proptest::collection::vec(any::<u8>(), 0..100)) {
        let mut frame = vec![0x90];
        frame.extend_from_slice(&source.to_be_bytes());
        frame.extend_from_slice(&[0xFF, 0xFE, 0x02]);
        frame.extend_from_slice(&data);
        let mut s = Vec::new();
        encode_api_frame(&frame, &mut s).unwrap();
        let mut d = XbeeDecoder::new(300, u64::MAX);
        let mut out = Vec::new();
        d.push(&s, 0, &mut out);
        prop_assert_eq!(out, vec![XbeeFrame::ReceivePacket { source_64: source, source_16: 0xFFFE, options: 2, rf_data: data }]);
    }
}
