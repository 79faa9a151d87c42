//! Runs the decode benchmark in a loop for `perf record`: `profile_decode [frames]`.
fn main() {
    let frames: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(200_000);
    let records = radio_gateway::bench::sample_records();
    let decode = radio_gateway::bench::decode_frames_per_s(&records, frames, 11);
    let encode = radio_gateway::bench::encode_frames_per_s(&records, frames, 11);
    eprintln!("decode {decode:.0} frames/s, encode {encode:.0} frames/s");
}
