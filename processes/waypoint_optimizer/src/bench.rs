//! `demait bench mi --json`: the figures, measured with `std::time::Instant`.
//!
//! Problem: a seeded random belief of n_cp clusters over a 50 m × 50 m area (source terms
//! spread like a mid-mission belief) and T·R random sensing positions, chemical sensor (eq 15).
//! Every figure is the median over many repetitions (the machine is shared: medians, not means).

use crate::likelihood::{Columns, Likelihood, PoissonChemical, SensorModel, TERM_BLOCKS};
use crate::mutual_information::{ClusterBelief, Workspace};
use crate::optimizer::{AgentId, Config, WaypointOptimizer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map, Value};
use std::time::Instant;

/// A reproducible belief of `n` clusters (seeded).
pub fn synthetic_belief(n: usize, seed: u64) -> ClusterBelief {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centroids = (0..n)
        .map(|_| {
            [
                rng.gen_range(5.0..45.0),
                rng.gen_range(5.0..45.0),
                rng.gen_range(1.0..4.0),
                rng.gen_range(50.0..1000.0),
                rng.gen_range(0.5..4.0),
                rng.gen_range(0.0..std::f64::consts::TAU),
                rng.gen_range(0.2..2.0),
                rng.gen_range(0.5..5.0),
            ]
        })
        .collect();
    ClusterBelief { centroids, weights: (0..n).map(|_| rng.gen_range(0.05..1.0)).collect() }
}

/// `m` reproducible sensing positions inside the area.
pub fn synthetic_positions(m: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    (0..m).map(|_| [rng.gen_range(0.0..50.0), rng.gen_range(0.0..50.0), rng.gen_range(1.0..4.0)]).collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn time_ms<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    f(); // warm the caches and the workspace
    let samples = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    median(samples)
}

fn mi_grad_ms<L: Likelihood>(belief: &ClusterBelief, pos: &[[f64; 3]], l: &L, threads: usize, reps: usize) -> f64 {
    let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(threads).build() else {
        return f64::NAN;
    };
    pool.install(|| {
        let mut ws = Workspace::new();
        let mut g = vec![[0.0; 3]; pos.len()];
        time_ms(reps, || {
            std::hint::black_box(ws.evaluate(belief, pos, l, Some(&mut g)));
        })
    })
}

/// The cross-term product C = F·Gᵀ (n × K by K × n) alone: a four-accumulator hand loop vs
/// nalgebra's matmul (matrixmultiply, which [`Workspace::evaluate`] calls directly), single
/// thread (µs).
fn cross_term_us(n: usize, k: usize, reps: usize) -> (f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let f: Vec<f64> = (0..n * k).map(|_| rng.gen_range(0.0..10.0)).collect();
    let g: Vec<f64> = (0..n * k).map(|_| rng.gen_range(-5.0..3.0)).collect();
    let mut c = vec![0.0; n * n];
    let hand = time_ms(reps, || {
        for i in 0..n {
            let fi = &f[i * k..(i + 1) * k];
            for j in 0..n {
                let gj = &g[j * k..(j + 1) * k];
                let mut acc = [0.0f64; 4];
                let (mut a, mut b) = (fi.chunks_exact(4), gj.chunks_exact(4));
                for (x, y) in (&mut a).zip(&mut b) {
                    for q in 0..4 {
                        acc[q] += x[q] * y[q];
                    }
                }
                let tail: f64 = a.remainder().iter().zip(b.remainder()).map(|(x, y)| x * y).sum();
                c[i * n + j] = acc.iter().sum::<f64>() + tail;
            }
        }
        std::hint::black_box(&c);
    }) * 1e3;
    let fm = nalgebra::DMatrix::from_row_slice(n, k, &f);
    let gm = nalgebra::DMatrix::from_row_slice(n, k, &g);
    let mut cm = nalgebra::DMatrix::<f64>::zeros(n, n);
    let na = time_ms(reps, || {
        fm.mul_to(&gm.transpose(), &mut cm);
        std::hint::black_box(&cm);
    }) * 1e3;
    (hand, na)
}

/// Median timings (ms unless the key says µs) of MI + gradient and of a full eq 23 solve.
/// `quick`: fewer repetitions (a few seconds in all), for CI smoke runs.
pub fn bench_json(quick: bool) -> Value {
    let reps = if quick { 30 } else { 300 };
    let chem = SensorModel::Chemical(PoissonChemical::default());
    let (t, r) = (5usize, 5usize);
    let mut out = Map::new();

    let belief = synthetic_belief(100, 42);
    let pos = synthetic_positions(t * r, 42);
    let one = mi_grad_ms(&belief, &pos, &chem, 1, reps);
    let two = mi_grad_ms(&belief, &pos, &chem, 2, reps);
    out.insert("mi_grad_n100_t5_r5.threads1.median_ms".into(), json!(one));
    out.insert("mi_grad_n100_t5_r5.threads2.median_ms".into(), json!(two));
    out.insert("mi_grad_n100_t5_r5.speedup_2_threads".into(), json!(one / two));
    let mi_only = rayon::ThreadPoolBuilder::new().num_threads(1).build().map_or(f64::NAN, |p| {
        p.install(|| {
            let mut ws = Workspace::new();
            time_ms(reps, || {
                std::hint::black_box(ws.evaluate(&belief, &pos, &chem, None));
            })
        })
    });
    out.insert("mi_only_n100_t5_r5.threads1.median_ms".into(), json!(mi_only));

    for n in [25usize, 50, 100, 200, 400] {
        let b = synthetic_belief(n, 7);
        let reps_n = (reps * 100 / n).clamp(5, 3000);
        out.insert(format!("scaling.n{n}_t5_r5.threads1.median_ms"), json!(mi_grad_ms(&b, &pos, &chem, 1, reps_n)));
        out.insert(format!("scaling.n{n}_t5_r5.threads2.median_ms"), json!(mi_grad_ms(&b, &pos, &chem, 2, reps_n)));
    }

    // pass 1 alone, as `Workspace::evaluate` does it: the vectorized chemical kernel filling
    // the n × T·R cache (eq 8, Poisson separable terms, spatial gradients)
    let columns_xyz: Vec<Vec<f64>> = (0..3).map(|a| pos.iter().map(|p| p[a]).collect()).collect();
    let columns = Columns { positions: &pos, x: &columns_xyz[0], y: &columns_xyz[1], z: &columns_xyz[2] };
    let mut row = vec![0.0; TERM_BLOCKS * pos.len()];
    let cache_ms = time_ms(reps, || {
        for alpha in &belief.centroids {
            chem.column_terms(&columns, alpha, &mut row);
            std::hint::black_box(&row);
        }
    });
    out.insert("predictions_n100_t5_r5.threads1.median_ms".into(), json!(cache_ms));
    // the same through gas_model per position (what pass 1 cost before the kernel)
    let pred_ms = time_ms(reps, || {
        let mut acc = 0.0;
        for alpha in &belief.centroids {
            for &p in &pos {
                let pr = chem.predict(p, alpha);
                let t = chem.separable_terms(pr.mean[0]);
                acc += t.a + t.g + pr.gradient[0][0];
            }
        }
        std::hint::black_box(acc);
    });
    out.insert("predictions_n100_t5_r5.per_position_gas_model.threads1.median_ms".into(), json!(pred_ms));
    let (hand, na) = cross_term_us(100, t * r, reps);
    out.insert("cross_term_fgt_n100_k25.hand_loop.median_us".into(), json!(hand));
    out.insert("cross_term_fgt_n100_k25.nalgebra.median_us".into(), json!(na));

    // one full waypoint optimization, n_cp = 100, T = R = 5, default config (max_time raised so
    // the evaluation cap, not the clock, ends the solve)
    let team: Vec<(AgentId, [f64; 3])> = (0..r as u32).map(|i| (i, [5.0 + 10.0 * i as f64, 2.0, 2.0])).collect();
    let solve_reps = if quick { 3 } else { 21 };
    for threads in [1usize, 2] {
        let key = format!("optimize_n100_t5_r5.threads{threads}");
        let Ok(opt) = WaypointOptimizer::new(Config { max_time_s: 10.0, ..Config::default() }) else { continue };
        let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(threads).build() else { continue };
        let mut last = None;
        let ms = pool.install(|| {
            time_ms(solve_reps, || {
                last = opt.plan(&belief, &team, 0).ok();
            })
        });
        out.insert(format!("{key}.median_ms"), json!(ms));
        if let Some(p) = last {
            out.insert(format!("{key}.evaluations"), json!(p.evaluations));
            out.insert(format!("{key}.initial_objective_nats"), json!(p.initial_objective));
            out.insert(format!("{key}.objective_nats"), json!(p.objective));
            out.insert(format!("{key}.status"), json!(p.status));
        }
    }
    out.insert(
        "conditions".into(),
        json!(format!("chemical sensor, seeded synthetic belief, {reps} reps (solve {solve_reps}), medians; shared 2-core machine")),
    );
    Value::Object(out)
}

#[cfg(test)]
mod tests {
    /// `cargo test -p waypoint_optimizer --release -- --ignored --nocapture bench_json_full`
    #[test]
    #[ignore]
    fn bench_json_full() {
        let quick = std::env::var("BENCH_QUICK").is_ok();
        let v = super::bench_json(quick);
        // the measurement output is the point of this ignored test
        #[allow(clippy::print_stdout)]
        {
            println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
        }
    }

    #[test]
    fn bench_problem_is_informative() {
        // the synthetic problem must not be trivially flat (else the timings measure nothing)
        let b = super::synthetic_belief(100, 42);
        let p = super::synthetic_positions(25, 42);
        let (mi, g) = crate::mutual_information_and_gradient(&b, &p, &crate::SensorModel::default());
        let gmax = g.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
        assert!(mi > 0.1 && gmax > 1e-3, "{mi} {gmax}");
    }
}

#[cfg(test)]
mod sweep {
    /// Objective reached vs evaluation cap and algorithm (used to choose the Config defaults).
    /// `cargo test -p waypoint_optimizer --release -- --ignored --nocapture evaluation_sweep`
    #[test]
    #[ignore]
    fn evaluation_sweep() {
        use crate::optimizer::*;
        let belief = super::synthetic_belief(100, 42);
        let team: Vec<(AgentId, [f64; 3])> = (0..5).map(|i| (i, [5.0 + 10.0 * i as f64, 2.0, 2.0])).collect();
        for algorithm in [OptimizerAlgorithm::Mma, OptimizerAlgorithm::Slsqp, OptimizerAlgorithm::Lbfgs, OptimizerAlgorithm::Ccsaq] {
            for max_evaluations in [10u32, 20, 30, 45, 60, 120] {
                let opt = WaypointOptimizer::new(Config { algorithm, max_evaluations, max_time_s: 10.0, ..Config::default() }).unwrap();
                let t = std::time::Instant::now();
                let p = opt.plan(&belief, &team, 0).unwrap();
                #[allow(clippy::print_stdout)]
                {
                    println!(
                        "{algorithm:?} {max_evaluations} evals={} {:.1} ms init={:.3} obj={:.3} mi={:.3}",
                        p.evaluations,
                        t.elapsed().as_secs_f64() * 1e3,
                        p.initial_objective,
                        p.objective,
                        p.mutual_information_nats
                    );
                }
            }
        }
    }
}
