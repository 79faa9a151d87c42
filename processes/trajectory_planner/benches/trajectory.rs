//! Criterion benches: the 5-segment minimum-snap QP and the full plan with time allocation.
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use trajectory_planner::bench::{five_segment_waypoints, FIVE_SEGMENT_TIMES_S};
use trajectory_planner::{Config, TrajectoryPlanner};

fn benches(c: &mut Criterion) {
    let planner = TrajectoryPlanner::new(Config::default()).expect("default config is valid");
    let waypoints = five_segment_waypoints();
    let start = [[0.0; 3]; 5];
    c.bench_function("qp_5_segments_fixed_times", |b| {
        b.iter(|| black_box(planner.solve_fixed_times(start, &waypoints, &FIVE_SEGMENT_TIMES_S, 0).is_ok()))
    });
    let mut group = c.benchmark_group("plan");
    group.sample_size(20);
    group.bench_function("plan_5_segments_time_allocation", |b| b.iter(|| black_box(planner.plan(start, &waypoints, 0).is_ok())));
    group.finish();
}

criterion_group!(trajectory, benches);
criterion_main!(trajectory);
