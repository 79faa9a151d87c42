//! Weighted k-means (k-means++ seeding, Lloyd iterations): n_p particles → n_cp clusters
//! (paper section 4.2.8).
//!
//! Distances are taken in a normalized feature space: each term divided by its prior width (so
//! Q ∈ [0, 1000] does not drown z ∈ [0, 3]), and θ, when its prior is the full circle, embedded as
//! (cos θ, sin θ)/2π so that 359° and 1° are neighbors (chord ≈ angle/2π for small angles).
//!
//! [`weighted_kmeans_reference`] is the plain algorithm in double precision: k-means++ seeding,
//! then Lloyd passes over all n × k distances until no assignment changes or `iterations` further
//! passes. It is the yardstick of the tests and benchmarks
//! ([`ParticleFilter::clustered_belief_reference`](crate::ParticleFilter::clustered_belief_reference)).
//! It has no fast path of its own: only tests and benchmarks run it.
//! Hamerly's bounds (SDM 2010) are not used: on 10k-particle beliefs in this 9-D space 55-95 %
//! of the points fail the bound test in every pass (measured), so they save little and cost
//! memory traffic.
//!
//! [`weighted_kmeans_fast`] is what the filter runs (timings: `demait bench estimator`): the
//! same k-means++ seeding and Lloyd passes, with the distances in single precision on features
//! centred on the weighted mean (eight lanes per instruction, half the memory), the
//! k-means++ inversion over per-chunk masses, and the passes stopped when one improves the
//! weighted within-cluster sum of squares by less than a tolerance. Tested against
//! [`weighted_kmeans_reference`] by that objective (within 6 %, measured ≤ 5.2 %, mean 1.0 %).
//! Every call seeds afresh rather than warm-starting from the previous call's centres: on
//! ring-of-sensors beliefs (which resample at most updates) Lloyd from the old centres ends
//! 10–130 % above the cold k-means++ objective even with re-seeding of the centres that lost
//! their weight, while k-means++ with 2–3 passes is within 2–4 % (measured).
//! The centre means are summed in index order; assignment runs in parallel, one independent result
//! per point, so any number of rayon threads gives the same clusters, on any x86-64 CPU
//! (`mul_add` is one correctly rounded operation with or without hardware FMA).

use gas_model::SOURCE_TERM_COUNT;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::PriorRanges;

/// Feature dimension: 7 linear terms + θ as a point on the circle.
const FEATURES: usize = 9;
/// Points per rayon task in the assignment step.
const CHUNK: usize = 256;

/// The compressed belief: n_cp centroids with weights summing to 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClusteredBelief {
    /// Cluster centres in α space (weighted means of their particles; θ a circular mean).
    pub centroids: Vec<[f64; SOURCE_TERM_COUNT]>,
    /// Cluster weights (sum of the member particles' weights, normalized).
    pub weights: Vec<f64>,
}

/// Which source terms the clusters are formed over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClusterFeatures {
    /// All eight terms, each divided by its prior width, θ on the circle.
    #[default]
    AllTerms,
    /// The source position alone, in metres (x, y, z each divided by the wider horizontal
    /// prior width): the clusters are regions of the area, each carrying its particles' mean
    /// plume terms.
    SourcePosition,
}

/// The feature-space scale of every term (1 / prior width, 1 for a zero width, for
/// [`ClusterFeatures::AllTerms`]) and the weight of θ's circle embedding.
fn feature_scale(prior: &PriorRanges, features: ClusterFeatures) -> ([f64; SOURCE_TERM_COUNT], f64) {
    let width = |i: usize| prior.upper[i] - prior.lower[i];
    match features {
        ClusterFeatures::AllTerms => (
            std::array::from_fn(|i| {
                let w = width(i);
                if w > 0.0 {
                    1.0 / w
                } else {
                    1.0
                }
            }),
            1.0,
        ),
        ClusterFeatures::SourcePosition => {
            let horizontal = width(0).max(width(1));
            let s = if horizontal > 0.0 { 1.0 / horizontal } else { 1.0 };
            (std::array::from_fn(|i| if i < 3 { s } else { 0.0 }), 0.0)
        }
    }
}

/// One particle's features and (sin θ, cos θ).
#[inline(always)]
fn feature_of(
    a: &[f64; SOURCE_TERM_COUNT],
    prior: &PriorRanges,
    scale: &([f64; SOURCE_TERM_COUNT], f64),
    circular: bool,
) -> ([f64; FEATURES], f64, f64) {
    let (scale, theta_weight) = (&scale.0, scale.1);
    let mut f = [0.0; FEATURES];
    let mut k = 0;
    for i in 0..SOURCE_TERM_COUNT {
        if i == 5 {
            continue;
        }
        f[k] = (a[i] - prior.lower[i]) * scale[i];
        k += 1;
    }
    let (s, c) = gas_model::fastmath::sin_cos(a[5]);
    if circular {
        f[7] = theta_weight * c / std::f64::consts::TAU;
        f[8] = theta_weight * s / std::f64::consts::TAU;
    } else {
        f[7] = (a[5] - prior.lower[5]) * scale[5];
    }
    (f, s, c)
}

/// Maps particles to the normalized feature space.
pub fn features(particles: &[[f64; SOURCE_TERM_COUNT]], prior: &PriorRanges, which: ClusterFeatures) -> Vec<[f64; FEATURES]> {
    let circular = prior.wind_direction_is_circular();
    let scale = feature_scale(prior, which);
    particles.iter().map(|a| feature_of(a, prior, &scale, circular).0).collect()
}

#[inline(always)]
fn distance2(a: &[f64; FEATURES], b: &[f64; FEATURES]) -> f64 {
    let mut s = 0.0;
    for d in 0..FEATURES {
        let t = a[d] - b[d];
        s += t * t;
    }
    s
}

/// Samples an index with probability ∝ `mass` (its sum is `total` > 0), by inversion in index order.
fn sample_index<R: Rng>(mass: &[f64], total: f64, rng: &mut R) -> usize {
    let target = rng.gen::<f64>() * total;
    let mut acc = 0.0;
    for (i, m) in mass.iter().enumerate() {
        acc += m;
        if acc > target && *m > 0.0 {
            return i;
        }
    }
    // rounding at the very end: the last point with mass
    mass.iter().rposition(|m| *m > 0.0).unwrap_or(0)
}

/// Nearest centre of one point: distances to all centres (a vectorizable loop over the
/// centre-major layout), then the first minimum.
#[inline]
fn nearest(f: &[f64; FEATURES], centres_by_dim: &[Vec<f64>; FEATURES], k: usize, scratch: &mut [f64]) -> (usize, f64) {
    let dist = &mut scratch[..k];
    dist.fill(0.0);
    for d in 0..FEATURES {
        let x = f[d];
        for (acc, c) in dist.iter_mut().zip(&centres_by_dim[d][..k]) {
            let t = x - c;
            *acc += t * t;
        }
    }
    let mut best = 0;
    for c in 1..k {
        if dist[c] < dist[best] {
            best = c;
        }
    }
    (best, dist[best])
}

/// The features of point `i` gathered from the columns.
#[inline(always)]
fn gather(columns: &[Vec<f64>; FEATURES], i: usize) -> [f64; FEATURES] {
    std::array::from_fn(|d| columns[d][i])
}

/// Weighted centre means from an assignment, summed in index order (unchanged centres keep
/// their position when no weight is assigned to them).
fn update_centres(columns: &[Vec<f64>; FEATURES], weights: &[f64], assignment: &[u32], centres: &mut [[f64; FEATURES]]) -> Vec<usize> {
    let k = centres.len();
    let mut sums = vec![[0.0; FEATURES]; k];
    let mut mass = vec![0.0; k];
    for (i, (&c, &w)) in assignment.iter().zip(weights).enumerate() {
        let c = c as usize;
        mass[c] += w;
        for d in 0..FEATURES {
            sums[c][d] += w * columns[d][i];
        }
    }
    let mut empty = Vec::new();
    for c in 0..k {
        if mass[c] > 0.0 {
            for d in 0..FEATURES {
                centres[c][d] = sums[c][d] / mass[c];
            }
        } else {
            empty.push(c);
        }
    }
    empty
}

/// The feature columns of the particles and their (sin θ, cos θ).
struct Columns {
    columns: [Vec<f64>; FEATURES],
    sin_theta: Vec<f64>,
    cos_theta: Vec<f64>,
}

gas_model::fma_dispatch!(fn build_columns via build_columns_fma = build_columns_generic(particles: &[[f64; SOURCE_TERM_COUNT]], prior: &PriorRanges, which: ClusterFeatures) -> Columns);

#[inline(always)]
fn build_columns_generic(particles: &[[f64; SOURCE_TERM_COUNT]], prior: &PriorRanges, which: ClusterFeatures) -> Columns {
    let n = particles.len();
    let circular = prior.wind_direction_is_circular();
    let scale = feature_scale(prior, which);
    let mut columns: [Vec<f64>; FEATURES] = std::array::from_fn(|_| Vec::with_capacity(n));
    let mut sin_theta = Vec::with_capacity(n);
    let mut cos_theta = Vec::with_capacity(n);
    for a in particles {
        let (f, s, c) = feature_of(a, prior, &scale, circular);
        for d in 0..FEATURES {
            columns[d].push(f[d]);
        }
        sin_theta.push(s);
        cos_theta.push(c);
    }
    Columns { columns, sin_theta, cos_theta }
}

/// The α-space centroids and normalized weights of the clusters of an assignment (empty
/// clusters left out; θ a circular mean when the prior is the full circle).
fn finish(
    particles: &[[f64; SOURCE_TERM_COUNT]],
    weights: &[f64],
    assignment: &[u32],
    k: usize,
    cols: &Columns,
    prior: &PriorRanges,
    total_weight: f64,
) -> ClusteredBelief {
    let n = weights.len();
    let circular = prior.wind_direction_is_circular();
    let mut sums = vec![[0.0; SOURCE_TERM_COUNT]; k];
    let mut trig = vec![[0.0; 2]; k];
    let mut mass = vec![0.0; k];
    for i in 0..n {
        let c = assignment[i] as usize;
        let w = weights[i];
        mass[c] += w;
        for j in 0..SOURCE_TERM_COUNT {
            sums[c][j] += w * particles[i][j];
        }
        trig[c][0] += w * cols.sin_theta[i];
        trig[c][1] += w * cols.cos_theta[i];
    }
    let mut out = ClusteredBelief { centroids: Vec::with_capacity(k), weights: Vec::with_capacity(k) };
    for c in 0..k {
        if mass[c] <= 0.0 {
            continue;
        }
        let mut centroid = sums[c].map(|s| s / mass[c]);
        if circular {
            let t = trig[c][0].atan2(trig[c][1]);
            centroid[5] = prior.lower[5] + (t - prior.lower[5]).rem_euclid(std::f64::consts::TAU);
        }
        out.centroids.push(centroid);
        out.weights.push(mass[c] / total_weight);
    }
    let sum: f64 = out.weights.iter().sum();
    for w in &mut out.weights {
        *w /= sum;
    }
    out
}

// ---------------------------------------------------------------------------------------------
// The fast path: single-precision distances on centred features.

/// The feature columns minus the weighted mean of the points, in single precision: the
/// distances of a belief are differences of nearby numbers, and centring first keeps their
/// magnitude, not the prior's, as the scale of the rounding.
struct Columns32 {
    columns: [Vec<f32>; FEATURES],
    origin: [f64; FEATURES],
}

impl Columns32 {
    fn new(columns: &[Vec<f64>; FEATURES], weights: &[f64], total_weight: f64) -> Self {
        let origin: [f64; FEATURES] = std::array::from_fn(|d| {
            let mut s = 0.0;
            for (x, w) in columns[d].iter().zip(weights) {
                s += w * x;
            }
            s / total_weight
        });
        let columns = std::array::from_fn(|d| columns[d].iter().map(|x| (x - origin[d]) as f32).collect());
        Self { columns, origin }
    }

    fn centre(&self, c: &[f64; FEATURES]) -> [f32; FEATURES] {
        std::array::from_fn(|d| (c[d] - self.origin[d]) as f32)
    }
}

/// Seeding step in single precision for points `start..start + best.len()`: squared distance to
/// a new centre, kept with the centre's index when strictly nearer; returns the chunk's
/// Σ w_i D_i² (eight partial sums in a fixed order, so it vectorizes and does not depend on
/// the thread count).
#[inline(always)]
fn fold32_generic(
    columns: &[Vec<f32>; FEATURES],
    weights: &[f64],
    start: usize,
    centre: &[f32; FEATURES],
    index: u32,
    best: &mut [f32],
    assignment: &mut [u32],
) -> f64 {
    let len = best.len();
    let mut e = [0.0f32; CHUNK];
    let e = &mut e[..len];
    for d in 0..FEATURES {
        let x = centre[d];
        for (acc, v) in e.iter_mut().zip(&columns[d][start..start + len]) {
            let t = v - x;
            *acc += t * t;
        }
    }
    for ((v, b), a) in e.iter().zip(best.iter_mut()).zip(assignment.iter_mut()) {
        let better = *v < *b;
        *b = if better { *v } else { *b };
        *a = if better { index } else { *a };
    }
    let w = &weights[start..start + len];
    let mut partial = [0.0f64; 8];
    let mut bc = best.chunks_exact(8);
    let mut wc = w.chunks_exact(8);
    for (b8, w8) in (&mut bc).zip(&mut wc) {
        for l in 0..8 {
            partial[l] += w8[l] * f64::from(b8[l]);
        }
    }
    for (l, (b, w)) in bc.remainder().iter().zip(wc.remainder()).enumerate() {
        partial[l] += w * f64::from(*b);
    }
    ((partial[0] + partial[1]) + (partial[2] + partial[3])) + ((partial[4] + partial[5]) + (partial[6] + partial[7]))
}

/// [`fold32_generic`] with AVX2 intrinsics, eight points at a time kept in registers: the same
/// operations (difference, product, sum in dimension order; strict comparison; the eight
/// partial masses), so the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn fold32_avx2(
    columns: &[Vec<f32>; FEATURES],
    weights: &[f64],
    start: usize,
    centre: &[f32; FEATURES],
    index: u32,
    best: &mut [f32],
    assignment: &mut [u32],
) -> f64 {
    use std::arch::x86_64::*;
    let len = best.len().min(assignment.len());
    let vectors = len / 8;
    let c: [__m256; FEATURES] = std::array::from_fn(|d| _mm256_set1_ps(centre[d]));
    let new_index = _mm256_set1_epi32(index as i32);
    let mut low = _mm256_setzero_pd();
    let mut high = _mm256_setzero_pd();
    for v in 0..vectors {
        let i = start + 8 * v;
        let mut e = _mm256_setzero_ps();
        for d in 0..FEATURES {
            let t = _mm256_sub_ps(_mm256_loadu_ps(columns[d].as_ptr().add(i)), c[d]);
            e = _mm256_add_ps(e, _mm256_mul_ps(t, t));
        }
        let b_ptr = best.as_mut_ptr().add(8 * v);
        let a_ptr = assignment.as_mut_ptr().add(8 * v).cast::<__m256i>();
        let b = _mm256_loadu_ps(b_ptr);
        let better = _mm256_cmp_ps::<_CMP_LT_OQ>(e, b);
        let b = _mm256_blendv_ps(b, e, better);
        _mm256_storeu_ps(b_ptr, b);
        let a = _mm256_blendv_epi8(_mm256_loadu_si256(a_ptr), new_index, _mm256_castps_si256(better));
        _mm256_storeu_si256(a_ptr, a);
        let w = weights.as_ptr().add(i);
        low = _mm256_add_pd(low, _mm256_mul_pd(_mm256_loadu_pd(w), _mm256_cvtps_pd(_mm256_castps256_ps128(b))));
        high = _mm256_add_pd(high, _mm256_mul_pd(_mm256_loadu_pd(w.add(4)), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(b))));
    }
    let mut partial = [0.0f64; 8];
    _mm256_storeu_pd(partial.as_mut_ptr(), low);
    _mm256_storeu_pd(partial.as_mut_ptr().add(4), high);
    // the tail as in the generic version (lanes 0.. of the last, partial group)
    let tail = 8 * vectors;
    let mut e = [0.0f32; 8];
    let rest = len - tail;
    for d in 0..FEATURES {
        let x = centre[d];
        for (acc, v) in e[..rest].iter_mut().zip(&columns[d][start + tail..start + len]) {
            let t = v - x;
            *acc += t * t;
        }
    }
    for l in 0..rest {
        let (b, a) = (&mut best[tail + l], &mut assignment[tail + l]);
        if e[l] < *b {
            *b = e[l];
            *a = index;
        }
        partial[l] += weights[start + tail + l] * f64::from(*b);
    }
    ((partial[0] + partial[1]) + (partial[2] + partial[3])) + ((partial[4] + partial[5]) + (partial[6] + partial[7]))
}

gas_model::fma_dispatch!(avx2:
    /// [`fold32_generic`], 8 lanes wide when the CPU has AVX2 (same operations, same bits).
    fn fold32 calls fold32_avx2 else fold32_generic(
        columns: &[Vec<f32>; FEATURES],
        weights: &[f64],
        start: usize,
        centre: &[f32; FEATURES],
        index: u32,
        best: &mut [f32],
        assignment: &mut [u32],
    ) -> f64
);

/// The centres of a single-precision pass: |c|² and −2c per centre, padded to a multiple of
/// `CENTRES_AT_ONCE` (padding: |c|² = +∞, never nearest).
struct CentreTable32 {
    norms: Vec<f32>,
    minus_twice: Vec<[f32; FEATURES]>,
}

/// Centres scored together by the single-precision kernel (independent multiply-add chains).
const CENTRES_AT_ONCE: usize = 4;

impl CentreTable32 {
    fn new(centres: &[[f32; FEATURES]]) -> Self {
        let padded = centres.len().div_ceil(CENTRES_AT_ONCE) * CENTRES_AT_ONCE;
        let mut norms = vec![f32::INFINITY; padded];
        let mut minus_twice = vec![[0.0f32; FEATURES]; padded];
        for (c, centre) in centres.iter().enumerate() {
            let mut norm = 0.0f32;
            for d in 0..FEATURES {
                norm = centre[d].mul_add(centre[d], norm);
                minus_twice[c][d] = -2.0 * centre[d];
            }
            norms[c] = norm;
        }
        Self { norms, minus_twice }
    }
}

/// The score |c|² − 2 x·c of centre `c` for one point (one `mul_add` chain over the dimensions).
#[inline(always)]
fn score32(x: &[f32; FEATURES], table: &CentreTable32, c: usize) -> f32 {
    let m = &table.minus_twice[c];
    let mut s = table.norms[c];
    for d in 0..FEATURES {
        s = x[d].mul_add(m[d], s);
    }
    s
}

/// Nearest centre of points `start..start + assignment.len()` in single precision: the first
/// minimum of |c|² − 2 x·c (|x − c|² without the point's own |x|²), centres in index order with
/// a strict comparison. Returns whether any assignment changed.
#[inline(always)]
fn assign32_generic(columns: &[Vec<f32>; FEATURES], start: usize, table: &CentreTable32, assignment: &mut [u32]) -> bool {
    let mut changed = false;
    for (j, slot) in assignment.iter_mut().enumerate() {
        let x: [f32; FEATURES] = std::array::from_fn(|d| columns[d][start + j]);
        let mut best = f32::INFINITY;
        let mut best_index = 0u32;
        for c in 0..table.norms.len() {
            let s = score32(&x, table, c);
            if s < best {
                best = s;
                best_index = c as u32;
            }
        }
        changed |= best_index != *slot;
        *slot = best_index;
    }
    changed
}

/// [`assign32_generic`] with AVX2/FMA intrinsics: eight points in the lanes, their coordinates
/// in registers, `CENTRES_AT_ONCE` centres' chains interleaved, each the same `mul_add` chain
/// and the same strict comparisons in centre order, so the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn assign32_avx2(columns: &[Vec<f32>; FEATURES], start: usize, table: &CentreTable32, assignment: &mut [u32]) -> bool {
    use std::arch::x86_64::*;
    let n = assignment.len();
    let vectors = n / 8;
    let mut changed = false;
    let padded = table.norms.len();
    for v in 0..vectors {
        let base = start + 8 * v;
        let x: [__m256; FEATURES] = std::array::from_fn(|d| _mm256_loadu_ps(columns[d].as_ptr().add(base)));
        let mut best = _mm256_set1_ps(f32::INFINITY);
        let mut best_index = _mm256_setzero_si256();
        let mut c = 0;
        while c < padded {
            let mut s: [__m256; CENTRES_AT_ONCE] = std::array::from_fn(|j| _mm256_set1_ps(*table.norms.get_unchecked(c + j)));
            for d in 0..FEATURES {
                for j in 0..CENTRES_AT_ONCE {
                    let m = _mm256_set1_ps(table.minus_twice.get_unchecked(c + j)[d]);
                    s[j] = _mm256_fmadd_ps(x[d], m, s[j]);
                }
            }
            for (j, sj) in s.iter().enumerate() {
                let better = _mm256_cmp_ps::<_CMP_LT_OQ>(*sj, best);
                best = _mm256_blendv_ps(best, *sj, better);
                best_index = _mm256_blendv_epi8(best_index, _mm256_set1_epi32((c + j) as i32), _mm256_castps_si256(better));
            }
            c += CENTRES_AT_ONCE;
        }
        let mut out = [0u32; 8];
        _mm256_storeu_si256(out.as_mut_ptr().cast(), best_index);
        for (slot, new) in assignment[8 * v..8 * v + 8].iter_mut().zip(out) {
            changed |= *slot != new;
            *slot = new;
        }
    }
    // the tail, point by point (same operations)
    changed |= assign32_generic(columns, start + 8 * vectors, table, &mut assignment[8 * vectors..]);
    changed
}

gas_model::fma_dispatch!(
    /// [`assign32_generic`], as [`assign32_avx2`] when the CPU has AVX2 + FMA (chosen at run time).
    fn assign32 calls assign32_avx2 else assign32_generic(columns: &[Vec<f32>; FEATURES], start: usize, table: &CentreTable32, assignment: &mut [u32]) -> bool
);

/// Σ w_i |x_i − c(i)|² in double precision (difference form, index order).
fn objective(columns: &[Vec<f64>; FEATURES], weights: &[f64], assignment: &[u32], centres: &[[f64; FEATURES]]) -> f64 {
    let mut total = 0.0;
    for (i, (&c, &w)) in assignment.iter().zip(weights).enumerate() {
        let centre = &centres[c as usize];
        let mut d2 = 0.0;
        for d in 0..FEATURES {
            let t = columns[d][i] - centre[d];
            d2 += t * t;
        }
        total += w * d2;
    }
    total
}

/// The clustering the filter runs: weighted k-means++ seeding and Lloyd passes like
/// [`weighted_kmeans_reference`], with the distances in single precision on centred features (twice the
/// lanes per instruction, half the memory traffic) and the passes stopped when one lowers the
/// weighted within-cluster sum of squares by less than `tolerance` (relative; at most
/// `max_passes` after the seeding's own assignment). Centres, cluster means, the objective and
/// the k-means++ masses are double precision; only the nearest-centre choices and the seeding
/// distances are rounded to single precision, which can pick a centre farther than the nearest by
/// about 1e-7 of the squared feature norm (a near-tie, no loss the objective can see: the tests
/// compare the objective with the double-precision reference). The k-means++ draw inverts
/// per-chunk masses (fixed-order sums), so it is not the reference's draw bit for bit, but is
/// deterministic for a given RNG state and any number of rayon threads.
pub fn weighted_kmeans_fast<R: Rng>(
    particles: &[[f64; SOURCE_TERM_COUNT]],
    weights: &[f64],
    k: usize,
    max_passes: usize,
    tolerance: f64,
    prior: &PriorRanges,
    which: ClusterFeatures,
    rng: &mut R,
) -> ClusteredBelief {
    let n = particles.len().min(weights.len());
    let weights = &weights[..n];
    let total_weight: f64 = weights.iter().sum();
    if n == 0 || k == 0 || !(total_weight > 0.0) {
        return ClusteredBelief { centroids: Vec::new(), weights: Vec::new() };
    }
    let cols = build_columns(&particles[..n], prior, which);
    let columns = &cols.columns;
    let c32 = Columns32::new(columns, weights, total_weight);

    let mut centres: Vec<[f64; FEATURES]> = Vec::with_capacity(k);
    let mut best = vec![f32::INFINITY; n];
    let mut assignment = vec![0u32; n];
    let mut chunk_mass = vec![0.0; n.div_ceil(CHUNK)];
    let mut next = sample_index(weights, total_weight, rng);
    loop {
        let centre = gather(columns, next);
        centres.push(centre);
        let centre32 = c32.centre(&centre);
        let index = (centres.len() - 1) as u32;
        best.par_chunks_mut(CHUNK).zip(assignment.par_chunks_mut(CHUNK)).zip(chunk_mass.par_iter_mut()).enumerate().for_each(
            |(chunk, ((best, assignment), mass))| {
                *mass = fold32(&c32.columns, weights, chunk * CHUNK, &centre32, index, best, assignment);
            },
        );
        if centres.len() >= k {
            break;
        }
        // k-means++: next centre ∝ w_i · D_i², by inversion over the chunks, then inside one
        let total: f64 = chunk_mass.iter().sum();
        if !(total > 0.0) {
            break; // every weighted point coincides with a centre
        }
        let target = rng.gen::<f64>() * total;
        let mut before = 0.0;
        let mut chosen = None;
        for (c, &m) in chunk_mass.iter().enumerate() {
            if m > 0.0 {
                chosen = Some((c, before));
                if before + m > target {
                    break;
                }
            }
            before += m;
        }
        let Some((chunk, before)) = chosen else { break };
        // (rounding at the very end leaves the residual above the chunk's sum: its last point)
        let residual = target - before;
        let range = chunk * CHUNK..((chunk + 1) * CHUNK).min(n);
        let mut run = 0.0;
        let mut pick = None;
        for i in range {
            let m = weights[i] * f64::from(best[i]);
            if m > 0.0 {
                run += m;
                pick = Some(i);
                if run > residual {
                    break;
                }
            }
        }
        let Some(i) = pick else { break };
        next = i;
    }
    drop(best);
    let k = centres.len();

    // Lloyd passes: the seeding's assignment is the first
    update_centres(columns, weights, &assignment, &mut centres);
    let mut last_objective = f64::INFINITY;
    for _ in 0..max_passes {
        let centres32: Vec<[f32; FEATURES]> = centres.iter().map(|c| c32.centre(c)).collect();
        let table = CentreTable32::new(&centres32);
        let changed = assignment
            .par_chunks_mut(CHUNK)
            .enumerate()
            .map(|(chunk, assignment)| assign32(&c32.columns, chunk * CHUNK, &table, assignment))
            .reduce(|| false, |x, y| x || y);
        if !changed {
            break;
        }
        let objective = objective(columns, weights, &assignment, &centres);
        if last_objective.is_finite() && last_objective - objective <= tolerance * last_objective {
            break;
        }
        last_objective = objective;
        update_centres(columns, weights, &assignment, &mut centres);
    }
    finish(particles, weights, &assignment, k, &cols, prior, total_weight)
}

/// The plain double-precision implementation: k-means++ seeding from `rng` (next centre ∝
/// w_i · D_i², exact inversion in index order), then at most `iterations` further Lloyd passes
/// over all n × k distances (stopping early when no assignment changes), into at most `k`
/// clusters (fewer if fewer distinct weighted points exist). The reference the tests and
/// benchmarks compare [`weighted_kmeans_fast`] with; deterministic for a given RNG state and any
/// number of rayon threads.
pub fn weighted_kmeans_reference<R: Rng>(
    particles: &[[f64; SOURCE_TERM_COUNT]],
    weights: &[f64],
    k: usize,
    iterations: usize,
    prior: &PriorRanges,
    which: ClusterFeatures,
    rng: &mut R,
) -> ClusteredBelief {
    let n = particles.len().min(weights.len());
    let feats = features(&particles[..n], prior, which);
    let weights = &weights[..n];
    let total_weight: f64 = weights.iter().sum();
    if n == 0 || k == 0 || !(total_weight > 0.0) {
        return ClusteredBelief { centroids: Vec::new(), weights: Vec::new() };
    }

    // k-means++ seeding with weights: next centre ∝ w_i · D(i)².
    let mut centres: Vec<[f64; FEATURES]> = Vec::with_capacity(k);
    let first = sample_index(weights, total_weight, rng);
    centres.push(feats[first]);
    let mut d2: Vec<f64> = feats.par_iter().with_min_len(CHUNK).map(|f| distance2(f, &centres[0])).collect();
    let mut mass: Vec<f64> = vec![0.0; n];
    while centres.len() < k {
        for i in 0..n {
            mass[i] = weights[i] * d2[i];
        }
        let total: f64 = mass.iter().sum();
        if !(total > 0.0) {
            break; // every weighted point coincides with a centre
        }
        let next = feats[sample_index(&mass, total, rng)];
        centres.push(next);
        d2.par_iter_mut().with_min_len(CHUNK).zip(feats.par_iter()).for_each(|(d, f)| {
            let e = distance2(f, &next);
            if e < *d {
                *d = e;
            }
        });
    }
    let k = centres.len();

    // Lloyd iterations: parallel assignment, sequential (index-order) weighted means.
    let mut assignment = vec![usize::MAX; n];
    let mut by_dim: [Vec<f64>; FEATURES] = std::array::from_fn(|_| vec![0.0; k]);
    for _ in 0..=iterations {
        for (c, centre) in centres.iter().enumerate() {
            for d in 0..FEATURES {
                by_dim[d][c] = centre[d];
            }
        }
        let new: Vec<usize> = feats
            .par_chunks(CHUNK)
            .flat_map_iter(|chunk| {
                let mut scratch = vec![0.0; k];
                chunk.iter().map(|f| nearest(f, &by_dim, k, &mut scratch).0).collect::<Vec<_>>()
            })
            .collect();
        let changed = new != assignment;
        assignment = new;
        if !changed {
            break;
        }
        let mut sums = vec![[0.0; FEATURES]; k];
        let mut mass = vec![0.0; k];
        for i in 0..n {
            let c = assignment[i];
            let w = weights[i];
            mass[c] += w;
            for d in 0..FEATURES {
                sums[c][d] += w * feats[i][d];
            }
        }
        for c in 0..k {
            if mass[c] > 0.0 {
                for d in 0..FEATURES {
                    centres[c][d] = sums[c][d] / mass[c];
                }
            }
        }
    }

    // Centroids in α space from the final assignment.
    let circular = prior.wind_direction_is_circular();
    let mut sums = vec![[0.0; SOURCE_TERM_COUNT]; k];
    let mut trig = vec![[0.0; 2]; k];
    let mut mass = vec![0.0; k];
    for i in 0..n {
        let c = assignment[i];
        let w = weights[i];
        mass[c] += w;
        for j in 0..SOURCE_TERM_COUNT {
            sums[c][j] += w * particles[i][j];
        }
        let (s, co) = gas_model::fastmath::sin_cos(particles[i][5]);
        trig[c][0] += w * s;
        trig[c][1] += w * co;
    }
    let mut out = ClusteredBelief { centroids: Vec::with_capacity(k), weights: Vec::with_capacity(k) };
    for c in 0..k {
        if mass[c] <= 0.0 {
            continue;
        }
        let mut centroid = sums[c].map(|s| s / mass[c]);
        if circular {
            let t = trig[c][0].atan2(trig[c][1]);
            centroid[5] = prior.lower[5] + (t - prior.lower[5]).rem_euclid(std::f64::consts::TAU);
        }
        out.centroids.push(centroid);
        out.weights.push(mass[c] / total_weight);
    }
    let sum: f64 = out.weights.iter().sum();
    for w in &mut out.weights {
        *w /= sum;
    }
    out
}

/// Weighted within-cluster sum of squares in the feature space, for an assignment of each
/// particle to a cluster (centres = the weighted means of the features of their members).
pub fn within_cluster_sum_of_squares(
    particles: &[[f64; SOURCE_TERM_COUNT]],
    weights: &[f64],
    assignment: &[usize],
    k: usize,
    prior: &PriorRanges,
    which: ClusterFeatures,
) -> f64 {
    let feats = features(particles, prior, which);
    let mut sums = vec![[0.0; FEATURES]; k];
    let mut mass = vec![0.0; k];
    for i in 0..feats.len() {
        mass[assignment[i]] += weights[i];
        for d in 0..FEATURES {
            sums[assignment[i]][d] += weights[i] * feats[i][d];
        }
    }
    let centres: Vec<[f64; FEATURES]> =
        (0..k).map(|c| if mass[c] > 0.0 { sums[c].map(|s| s / mass[c]) } else { [0.0; FEATURES] }).collect();
    (0..feats.len()).map(|i| weights[i] * distance2(&feats[i], &centres[assignment[i]])).sum()
}

/// Assigns each particle to the nearest of the given α-space centroids (in feature space).
pub fn assign_to_centroids(
    particles: &[[f64; SOURCE_TERM_COUNT]],
    centroids: &[[f64; SOURCE_TERM_COUNT]],
    prior: &PriorRanges,
    which: ClusterFeatures,
) -> Vec<usize> {
    let feats = features(particles, prior, which);
    let cf = features(centroids, prior, which);
    feats
        .iter()
        .map(|f| {
            let mut best = 0;
            for c in 1..cf.len() {
                if distance2(f, &cf[c]) < distance2(f, &cf[best]) {
                    best = c;
                }
            }
            best
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Share of a 1 m grid over the prior's x/y box within `radius_m` of some centroid.
    fn area_covered(belief: &ClusteredBelief, prior: &PriorRanges, radius_m: f64) -> f64 {
        let (mut near, mut all) = (0usize, 0usize);
        let mut x = prior.lower[0] + 0.5;
        while x < prior.upper[0] {
            let mut y = prior.lower[1] + 0.5;
            while y < prior.upper[1] {
                all += 1;
                if belief.centroids.iter().any(|c| (c[0] - x).hypot(c[1] - y) <= radius_m) {
                    near += 1;
                }
                y += 1.0;
            }
            x += 1.0;
        }
        near as f64 / all as f64
    }

    /// On an uninformed belief (the prior), clusters of the source position tile the area; over
    /// all eight terms 100 clusters split each term about in two and the centroids bunch near
    /// a few points, leaving most of the area without a centroid within 3 m.
    #[test]
    fn source_position_clusters_tile_the_area_of_an_uninformed_belief() {
        let prior = PriorRanges::default();
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let particles: Vec<[f64; SOURCE_TERM_COUNT]> =
            (0..10_000).map(|_| std::array::from_fn(|i| rng.gen_range(prior.lower[i]..prior.upper[i]))).collect();
        let weights = vec![1.0; particles.len()];
        let cluster = |which| weighted_kmeans_fast(&particles, &weights, 100, 8, 0.01, &prior, which, &mut ChaCha8Rng::seed_from_u64(3));
        let (position, all_terms) = (cluster(ClusterFeatures::SourcePosition), cluster(ClusterFeatures::AllTerms));
        // measured: 0.93 and 0.41 of the area within 3 m of a centroid
        let by_position = area_covered(&position, &prior, 3.0);
        let by_all_terms = area_covered(&all_terms, &prior, 3.0);
        assert!(by_position > 0.85, "{by_position}");
        assert!(by_all_terms < 0.6, "{by_all_terms}");
    }

    /// A belief-like particle cloud: `blobs` Gaussian blobs of different widths inside the default
    /// prior (some particles duplicated, as after resampling), with uneven weights (some zero).
    fn cloud(n: usize, blobs: usize, seed: u64) -> (Vec<[f64; SOURCE_TERM_COUNT]>, Vec<f64>, PriorRanges) {
        let prior = PriorRanges::default();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centres: Vec<[f64; SOURCE_TERM_COUNT]> =
            (0..blobs).map(|_| std::array::from_fn(|j| prior.lower[j] + rng.gen::<f64>() * (prior.upper[j] - prior.lower[j]))).collect();
        let mut particles = Vec::with_capacity(n);
        for i in 0..n {
            if i % 7 == 3 && i > 0 {
                particles.push(particles[i - 1]); // a duplicate
                continue;
            }
            let b = &centres[rng.gen_range(0..blobs)];
            let width = 0.02 + 0.1 * (i % 3) as f64;
            let p: [f64; SOURCE_TERM_COUNT] = std::array::from_fn(|j| {
                let span = prior.upper[j] - prior.lower[j];
                let v = b[j] + width * span * (rng.gen::<f64>() - 0.5);
                if j == 5 {
                    v.rem_euclid(std::f64::consts::TAU)
                } else {
                    v.clamp(prior.lower[j], prior.upper[j])
                }
            });
            particles.push(p);
        }
        let weights = (0..n).map(|i| if i % 11 == 5 { 0.0 } else { rng.gen::<f64>().powi(3) }).collect();
        (particles, weights, prior)
    }

    fn same(a: &ClusteredBelief, b: &ClusteredBelief) -> bool {
        a.centroids.len() == b.centroids.len()
            && a.weights.iter().zip(&b.weights).all(|(x, y)| x.to_bits() == y.to_bits())
            && a.centroids.iter().zip(&b.centroids).all(|(x, y)| x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()))
    }

    fn objective(c: &ClusteredBelief, particles: &[[f64; SOURCE_TERM_COUNT]], weights: &[f64], prior: &PriorRanges) -> f64 {
        let assignment = assign_to_centroids(particles, &c.centroids, prior, ClusterFeatures::AllTerms);
        within_cluster_sum_of_squares(particles, weights, &assignment, c.centroids.len(), prior, ClusterFeatures::AllTerms)
    }

    /// Lloyd's invariant on the reference's results: the weighted within-cluster sum of squares
    /// does not increase with the iteration limit (same seeding).
    #[test]
    fn objective_does_not_increase_with_iterations() {
        let (particles, weights, prior) = cloud(2000, 12, 42);
        let mut last = f64::INFINITY;
        for iterations in [0, 1, 2, 4, 8] {
            let c = weighted_kmeans_reference(
                &particles,
                &weights,
                40,
                iterations,
                &prior,
                ClusterFeatures::AllTerms,
                &mut ChaCha8Rng::seed_from_u64(5),
            );
            let assignment = assign_to_centroids(&particles, &c.centroids, &prior, ClusterFeatures::AllTerms);
            let wcss =
                within_cluster_sum_of_squares(&particles, &weights, &assignment, c.centroids.len(), &prior, ClusterFeatures::AllTerms);
            assert!(wcss <= last * (1.0 + 1e-9), "{iterations} iterations: {wcss} > {last}");
            last = wcss;
        }
    }

    /// Same reference clusters in rayon pools of 1 and 2 threads.
    #[test]
    fn thread_count_does_not_matter() {
        let (particles, weights, prior) = cloud(3000, 9, 7);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            pool.install(|| {
                weighted_kmeans_reference(
                    &particles,
                    &weights,
                    100,
                    8,
                    &prior,
                    ClusterFeatures::AllTerms,
                    &mut ChaCha8Rng::seed_from_u64(1),
                )
            })
        };
        assert!(same(&run(1), &run(2)));
    }

    /// The single-precision kernels' SIMD versions against their plain versions, on centred
    /// clouds: the same nearest centres and the same seeding distances, masses and assignments,
    /// bit for bit (chunks of every tail length).
    #[test]
    fn single_precision_kernels_match_their_plain_versions() {
        for seed in 0..4u64 {
            let (particles, weights, prior) = cloud(CHUNK + 13 + seed as usize, 6, seed);
            let total: f64 = weights.iter().sum();
            let cols = build_columns(&particles, &prior, ClusterFeatures::AllTerms);
            let c32 = Columns32::new(&cols.columns, &weights, total);
            let n = particles.len();
            let centres: Vec<[f32; FEATURES]> = (0..37).map(|c| c32.centre(&gather(&cols.columns, (c * 29 + 3) % n))).collect();
            let table = CentreTable32::new(&centres);
            for (start, len) in [(0, CHUNK), (CHUNK, n - CHUNK), (5, 3)] {
                let mut fast = vec![u32::MAX; len];
                let mut plain = vec![u32::MAX; len];
                assign32(&c32.columns, start, &table, &mut fast);
                assign32_generic(&c32.columns, start, &table, &mut plain);
                assert_eq!(fast, plain, "seed {seed}, start {start}");
                let (mut best_fast, mut best_plain) = (vec![f32::INFINITY; len], vec![f32::INFINITY; len]);
                let (mut a_fast, mut a_plain) = (vec![0u32; len], vec![0u32; len]);
                for (c, centre) in centres.iter().enumerate().take(5) {
                    let m_fast = fold32(&c32.columns, &weights, start, centre, c as u32, &mut best_fast, &mut a_fast);
                    let m_plain = fold32_generic(&c32.columns, &weights, start, centre, c as u32, &mut best_plain, &mut a_plain);
                    assert_eq!(m_fast.to_bits(), m_plain.to_bits());
                }
                assert!(best_fast.iter().zip(&best_plain).all(|(a, b)| a.to_bits() == b.to_bits()));
                assert_eq!(a_fast, a_plain);
                // and the nearest of the five really is nearest (double-precision distances)
                for j in 0..len {
                    let x = gather(&cols.columns, start + j);
                    let d = |c: usize| {
                        let centre: [f64; FEATURES] = std::array::from_fn(|k| f64::from(centres[c][k]) + c32.origin[k]);
                        distance2(&x, &centre)
                    };
                    let chosen = d(a_fast[j] as usize);
                    assert!((0..5).all(|c| chosen <= d(c) + 1e-6), "point {j}");
                }
            }
        }
    }

    /// The fast clustering against the double-precision reference (8 passes, same RNG) on
    /// belief-like clouds: weighted within-cluster sum of squares within 3 %, weights summing
    /// to 1; identical for rayon pools of 1 and 2 threads.
    #[test]
    fn fast_kmeans_is_close_to_the_reference_and_thread_independent() {
        for seed in 0..5u64 {
            let (particles, weights, prior) = cloud(3000, 4 + 5 * seed as usize, seed);
            for k in [1, 20, 100] {
                let fast = weighted_kmeans_fast(
                    &particles,
                    &weights,
                    k,
                    8,
                    0.01,
                    &prior,
                    ClusterFeatures::AllTerms,
                    &mut ChaCha8Rng::seed_from_u64(seed),
                );
                let plain = weighted_kmeans_reference(
                    &particles,
                    &weights,
                    k,
                    8,
                    &prior,
                    ClusterFeatures::AllTerms,
                    &mut ChaCha8Rng::seed_from_u64(seed),
                );
                let (a, b) = (objective(&fast, &particles, &weights, &prior), objective(&plain, &particles, &weights, &prior));
                assert!(a <= 1.03 * b, "seed {seed}, k {k}: {a} vs reference {b}");
                assert!((fast.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                assert!(fast.centroids.len() <= k && fast.centroids.len() + 2 >= plain.centroids.len());
            }
        }
        let (particles, weights, prior) = cloud(3000, 9, 7);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            pool.install(|| {
                weighted_kmeans_fast(
                    &particles,
                    &weights,
                    100,
                    8,
                    0.01,
                    &prior,
                    ClusterFeatures::AllTerms,
                    &mut ChaCha8Rng::seed_from_u64(1),
                )
            })
        };
        assert!(same(&run(1), &run(2)));
    }
}
