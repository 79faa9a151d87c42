//! Weighted k-means (k-means++ seeding, Lloyd iterations): n_p particles → n_cp clusters
//! (paper section 4.2.8).
//!
//! Distances are taken in a normalized feature space: each term divided by its prior width (so
//! Q ∈ [0, 1000] does not drown z ∈ [0, 3]), and θ, when its prior is the full circle, embedded as
//! (cos θ, sin θ)/2π so that 359° and 1° are neighbours (chord ≈ angle/2π for small angles).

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

/// Maps particles to the normalized feature space.
pub fn features(particles: &[[f64; SOURCE_TERM_COUNT]], prior: &PriorRanges) -> Vec<[f64; FEATURES]> {
    let circular = prior.wind_direction_is_circular();
    let scale: [f64; SOURCE_TERM_COUNT] = std::array::from_fn(|i| {
        let w = prior.upper[i] - prior.lower[i];
        if w > 0.0 {
            1.0 / w
        } else {
            1.0
        }
    });
    particles
        .iter()
        .map(|a| {
            let mut f = [0.0; FEATURES];
            let mut k = 0;
            for i in 0..SOURCE_TERM_COUNT {
                if i == 5 {
                    continue;
                }
                f[k] = (a[i] - prior.lower[i]) * scale[i];
                k += 1;
            }
            if circular {
                let (s, c) = a[5].sin_cos();
                f[7] = c / std::f64::consts::TAU;
                f[8] = s / std::f64::consts::TAU;
            } else {
                f[7] = (a[5] - prior.lower[5]) * scale[5];
            }
            f
        })
        .collect()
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

/// Weighted k-means of the particles into at most `k` clusters (fewer if fewer distinct weighted
/// points exist). Deterministic for a given RNG state and any number of rayon threads.
pub fn weighted_kmeans<R: Rng>(
    particles: &[[f64; SOURCE_TERM_COUNT]],
    weights: &[f64],
    k: usize,
    iterations: usize,
    prior: &PriorRanges,
    rng: &mut R,
) -> ClusteredBelief {
    let n = particles.len().min(weights.len());
    let feats = features(&particles[..n], prior);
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
        let (s, co) = particles[i][5].sin_cos();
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
) -> f64 {
    let feats = features(particles, prior);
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
) -> Vec<usize> {
    let feats = features(particles, prior);
    let cf = features(centroids, prior);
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
