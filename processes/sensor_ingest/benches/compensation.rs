//! Criterion benches: compensation filter per sample, line decoding per line.
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use gas_model::SensorLag;
use sensor_ingest::compensation::HysteresisCompensator;
use sensor_ingest::protocol::{encode_line, LineDecoder, SensorLine};

fn compensation(c: &mut Criterion) {
    let lag = SensorLag { rise_time_constant_s: 10.0, recovery_time_constant_s: 30.0 };
    let mut g = c.benchmark_group("compensation");
    g.throughput(Throughput::Elements(1));
    let mut comp = HysteresisCompensator::new(lag, 1.5, 2.0);
    let mut k: u64 = 0;
    g.bench_function("update", |b| {
        b.iter(|| {
            k += 1;
            black_box(comp.update(k * 500_000_000, black_box((k as f64 * 0.01).sin())))
        })
    });
    g.finish();
}

fn decode(c: &mut Criterion) {
    let text = encode_line(&SensorLine { sensor_id: 1, sensor_clock_ms: 301_250, raw_value: 0.4375, status: 0 });
    let mut g = c.benchmark_group("line_decode");
    g.throughput(Throughput::Elements(1));
    let mut d = LineDecoder::new();
    let mut out = Vec::with_capacity(4);
    g.bench_function("line", |b| {
        b.iter(|| {
            out.clear();
            d.push(black_box(text.as_bytes()), &mut out);
            black_box(out.len())
        })
    });
    g.finish();
}

criterion_group!(benches, compensation, decode);
criterion_main!(benches);
