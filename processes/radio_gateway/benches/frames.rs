//! Criterion benches: encode + authenticate + XBee frame, and the reverse.
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use radio_gateway::bench::sample_records;
use radio_gateway::wire::{decode_frame, encode_frame, Authenticator};
use radio_gateway::xbee::{encode_transmit_request, XbeeDecoder};

fn frames(c: &mut Criterion) {
    let auth = Authenticator::new(&[7u8; 32]);
    let records = sample_records();
    let mut g = c.benchmark_group("frame_219B");
    g.throughput(Throughput::Elements(1));
    let mut wire = Vec::with_capacity(256);
    let mut serial = Vec::with_capacity(600);
    let mut k = 0u64;
    g.bench_function("encode_auth_xbee", |b| {
        b.iter(|| {
            k += 1;
            encode_frame(&auth, 1, k, black_box(&records), 256, &mut wire).unwrap();
            serial.clear();
            encode_transmit_request(1, &wire, &mut serial).unwrap();
            black_box(serial.len())
        })
    });
    encode_frame(&auth, 1, 1, &records, 256, &mut wire).unwrap();
    serial.clear();
    encode_transmit_request(1, &wire, &mut serial).unwrap();
    let mut d = XbeeDecoder::new(300, u64::MAX);
    let mut out = Vec::with_capacity(2);
    g.bench_function("xbee_verify_decode", |b| {
        b.iter(|| {
            out.clear();
            d.push(black_box(&serial), 0, &mut out);
            if let Some(radio_gateway::xbee::XbeeFrame::TransmitRequest { rf_data, .. }) = out.first() {
                black_box(decode_frame(&auth, rf_data, 256).is_ok());
            }
        })
    });
    g.finish();
}

criterion_group!(benches, frames);
criterion_main!(benches);
