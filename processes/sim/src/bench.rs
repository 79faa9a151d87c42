//! Self-timed figures of the simulator (`demait bench sim --json`).
//!
//! `world_step_*`: wall time of `World::step_to` per simulated second for the paper's case (a)
//! (5 agents, 4 ms physics step), with every autopilot armed in OFFBOARD flying position
//! set-points streamed at 50 Hz and its telemetry polled, rate vs filament plume. This is the
//! simulator's whole per-second cost apart from moving bytes to the processes.

use std::time::Instant;

use crate::autopilot::companion::{arm, encode, position_target_enu, set_mode};
use crate::autopilot::PX4_MAIN_MODE_OFFBOARD;
use crate::world::{PlumeKind, Scenario, World};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// A world of case (a) with `kind`, its agents armed in OFFBOARD after 1.5 s of set-points.
pub fn flying_world(kind: PlumeKind) -> World {
    let scenario = Scenario { plume: kind, ..Scenario::paper_case_a() };
    let seed = scenario.seed;
    let mut world = match World::new(scenario, seed) {
        Ok(w) => w,
        Err(e) => unreachable!("the paper's scenario is valid: {e}"),
    };
    let mut t = 0;
    while t < 2_000_000_000 {
        t += 20_000_000;
        drive(&mut world, t);
        if t == 1_600_000_000 {
            for a in 0..world.agent_count() {
                let id = (a + 1) as u8;
                world.feed_mavlink(a, &encode(&set_mode(id, PX4_MAIN_MODE_OFFBOARD, 0), 0), t);
                world.feed_mavlink(a, &encode(&arm(id, true), 0), t);
            }
        }
    }
    world
}

/// One 20 ms controller tick: set-points in, physics, telemetry and samples out.
pub fn drive(world: &mut World, t: u64) {
    world.step_to(t);
    for a in 0..world.agent_count() {
        let phase = t as f64 / 1e9 * 0.2 + a as f64;
        let target = [25.0 + 10.0 * phase.cos(), 25.0 + 10.0 * phase.sin(), 2.5];
        world.feed_mavlink(a, &encode(&position_target_enu((a + 1) as u8, target, 0.0), 0), t);
        let _ = world.poll_mavlink(a, t);
        let _ = world.take_sensor_samples(a);
    }
}

/// Median ms of wall time per simulated second over `repetitions` runs of `seconds` each.
pub fn world_ms_per_simulated_s(kind: PlumeKind, seconds: u64, repetitions: usize) -> f64 {
    let mut world = flying_world(kind);
    let mut t = world.time_ns();
    let mut per_s = Vec::with_capacity(repetitions);
    for _ in 0..repetitions {
        let start = Instant::now();
        let end = t + seconds * 1_000_000_000;
        while t < end {
            t += 20_000_000;
            drive(&mut world, t);
        }
        per_s.push(start.elapsed().as_secs_f64() * 1e3 / seconds as f64);
    }
    median(per_s)
}

/// Median µs per filament-plume concentration query with the developed plume of case (a).
pub fn filament_query_us(queries: usize, repetitions: usize) -> (f64, usize) {
    let world = flying_world(PlumeKind::Filament);
    let count = match world.plume() {
        crate::plume::AnyPlume::Filament(f) => f.filament_count(),
        crate::plume::AnyPlume::Rate(_) => 0,
    };
    let mut times = Vec::with_capacity(repetitions);
    let mut sink = 0.0;
    for _ in 0..repetitions {
        let start = Instant::now();
        for i in 0..queries {
            use crate::plume::Plume;
            let x = 20.0 + (i % 100) as f64 * 0.1;
            sink += world.plume().expected([x, 20.0, 2.5]);
        }
        times.push(start.elapsed().as_secs_f64() * 1e6 / queries as f64);
    }
    std::hint::black_box(sink);
    (median(times), count)
}

/// The crate's figures as JSON (`quick`: fewer, shorter repetitions).
pub fn bench_json(quick: bool) -> serde_json::Value {
    let (seconds, reps) = if quick { (5, 3) } else { (30, 7) };
    let rate = world_ms_per_simulated_s(PlumeKind::Rate, seconds, reps);
    let filament = world_ms_per_simulated_s(PlumeKind::Filament, seconds, reps);
    let (query_us, filaments) = filament_query_us(if quick { 2_000 } else { 20_000 }, reps);
    serde_json::json!({
        "conditions": format!("paper case (a), 5 agents flying OFFBOARD, 4 ms physics step, 50 Hz set-points, {seconds} simulated s x {reps} repetitions, medians"),
        "world_step_rate_plume_5_agents.median_ms_per_simulated_s": rate,
        "world_step_filament_plume_5_agents.median_ms_per_simulated_s": filament,
        "filament_concentration_query.median_us": query_us,
        "filament_count_live": filaments,
        "realtime_factor_rate_plume": 1000.0 / rate,
        "realtime_factor_filament_plume": 1000.0 / filament,
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn bench_json_has_figures() {
        let v = super::bench_json(true);
        let r = v["world_step_rate_plume_5_agents.median_ms_per_simulated_s"].as_f64().unwrap_or(f64::NAN);
        assert!(r.is_finite() && r > 0.0);
        assert!(v["filament_count_live"].as_u64().unwrap_or(0) > 100);
    }
}
