//! A small deterministic weighted k-means in the horizontal plane (source x, y): the clustering
//! method's "belief clustered into as many clusters as robots".
//!
//! Seeding: the heaviest point first, then repeatedly the point with the largest
//! `weight × squared distance to the nearest chosen centre` (a deterministic k-means++, ties to
//! the lowest index), then Lloyd iterations until no point changes cluster. No random numbers:
//! two robots clustering the same points get the same clusters.

/// One cluster: weighted centroid (m) and its share of the weight (the clusters' sum to 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cluster {
    /// Weighted mean of the members' (x, y) (m).
    pub centroid_m: [f64; 2],
    /// Sum of the members' normalised weights.
    pub weight: f64,
}

fn squared(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

fn nearest(point: [f64; 2], centres: &[[f64; 2]]) -> usize {
    let mut best = (0, f64::INFINITY);
    for (j, c) in centres.iter().enumerate() {
        let d = squared(point, *c);
        if d < best.1 {
            best = (j, d);
        }
    }
    best.0
}

/// Clusters `points` with `weights` (non-negative; non-finite points and weights are skipped)
/// into at most `k` clusters (fewer when there are fewer distinct points), at most
/// `max_iterations` Lloyd steps. Returned in a canonical order (by x, then y), so the order does
/// not depend on the input's order of equal clusterings.
pub fn weighted_kmeans(points: &[[f64; 2]], weights: &[f64], k: usize, max_iterations: usize) -> Vec<Cluster> {
    let data: Vec<([f64; 2], f64)> = points
        .iter()
        .zip(weights)
        .filter(|(p, w)| p.iter().all(|v| v.is_finite()) && w.is_finite() && **w >= 0.0)
        .map(|(p, w)| (*p, *w))
        .collect();
    let total: f64 = data.iter().map(|(_, w)| w).sum();
    if data.is_empty() || k == 0 {
        return Vec::new();
    }
    // all-zero weights: every point counts the same
    let data: Vec<([f64; 2], f64)> = if total > 0.0 {
        data.iter().map(|(p, w)| (*p, w / total)).collect()
    } else {
        data.iter().map(|(p, _)| (*p, 1.0 / data.len() as f64)).collect()
    };

    let mut centres: Vec<[f64; 2]> = Vec::with_capacity(k);
    let first = data.iter().enumerate().fold((0, f64::NEG_INFINITY), |best, (i, (_, w))| if *w > best.1 { (i, *w) } else { best });
    centres.push(data[first.0].0);
    let mut min_d2: Vec<f64> = data.iter().map(|(p, _)| squared(*p, centres[0])).collect();
    while centres.len() < k {
        let mut best = (0, 0.0);
        for (i, ((_, w), d2)) in data.iter().zip(&min_d2).enumerate() {
            let score = w * d2;
            if score > best.1 {
                best = (i, score);
            }
        }
        if best.1 <= 0.0 {
            break; // every remaining point coincides with a centre (or weighs nothing)
        }
        let c = data[best.0].0;
        centres.push(c);
        for ((p, _), d2) in data.iter().zip(min_d2.iter_mut()) {
            *d2 = d2.min(squared(*p, c));
        }
    }

    let mut labels: Vec<usize> = data.iter().map(|(p, _)| nearest(*p, &centres)).collect();
    for _ in 0..max_iterations {
        let mut sums = vec![[0.0f64; 3]; centres.len()];
        for ((p, w), &l) in data.iter().zip(&labels) {
            sums[l][0] += w * p[0];
            sums[l][1] += w * p[1];
            sums[l][2] += w;
        }
        for (c, s) in centres.iter_mut().zip(&sums) {
            // a cluster that lost all weight keeps its centre
            if s[2] > 0.0 {
                *c = [s[0] / s[2], s[1] / s[2]];
            }
        }
        let new_labels: Vec<usize> = data.iter().map(|(p, _)| nearest(*p, &centres)).collect();
        let changed = new_labels != labels;
        labels = new_labels;
        if !changed {
            break;
        }
    }
    let mut clusters: Vec<Cluster> = centres.iter().map(|&c| Cluster { centroid_m: c, weight: 0.0 }).collect();
    for ((_, w), &l) in data.iter().zip(&labels) {
        clusters[l].weight += w;
    }
    clusters.sort_by(|a, b| a.centroid_m[0].total_cmp(&b.centroid_m[0]).then(a.centroid_m[1].total_cmp(&b.centroid_m[1])));
    clusters
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn separated_blobs_are_recovered_with_their_weights() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let centres = [[10.0, 10.0], [40.0, 12.0], [25.0, 45.0]];
        let shares = [0.5, 0.3, 0.2];
        let (mut points, mut weights) = (Vec::new(), Vec::new());
        for (c, s) in centres.iter().zip(shares) {
            for _ in 0..300 {
                points.push([c[0] + rng.gen_range(-2.0..2.0), c[1] + rng.gen_range(-2.0..2.0)]);
                weights.push(s / 300.0);
            }
        }
        let clusters = weighted_kmeans(&points, &weights, 3, 50);
        assert_eq!(clusters.len(), 3);
        // canonical order by x: centres 0, 2, 1
        for (cluster, index) in clusters.iter().zip([0, 2, 1]) {
            assert!(squared(cluster.centroid_m, centres[index]).sqrt() < 0.5, "{cluster:?}");
            assert!((cluster.weight - shares[index]).abs() < 1e-9);
        }
        let total: f64 = clusters.iter().map(|c| c.weight).sum();
        assert!((total - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_single_cluster_is_the_weighted_mean() {
        let points = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]];
        let weights = [2.0, 1.0, 1.0];
        let c = weighted_kmeans(&points, &weights, 1, 10);
        assert_eq!(c.len(), 1);
        assert!((c[0].centroid_m[0] - 2.5).abs() < 1e-12 && (c[0].centroid_m[1] - 2.5).abs() < 1e-12);
    }

    #[test]
    fn deterministic_and_a_lloyd_fixed_point() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let points: Vec<[f64; 2]> = (0..500).map(|_| [rng.gen_range(0.0..100.0), rng.gen_range(0.0..100.0)]).collect();
        let weights: Vec<f64> = (0..500).map(|_| rng.gen_range(0.0..1.0)).collect();
        let a = weighted_kmeans(&points, &weights, 5, 100);
        assert_eq!(a, weighted_kmeans(&points, &weights, 5, 100));
        assert_eq!(a.len(), 5);
        // Lloyd's fixed point: every centroid is the weighted mean of the points nearest to it
        let centres: Vec<[f64; 2]> = a.iter().map(|c| c.centroid_m).collect();
        for (j, c) in centres.iter().enumerate() {
            let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
            for (p, w) in points.iter().zip(&weights) {
                if nearest(*p, &centres) == j {
                    sx += w * p[0];
                    sy += w * p[1];
                    sw += w;
                }
            }
            assert!((sx / sw - c[0]).abs() < 1e-9 && (sy / sw - c[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn degenerate_inputs() {
        assert!(weighted_kmeans(&[], &[], 3, 10).is_empty());
        assert!(weighted_kmeans(&[[1.0, 1.0]], &[1.0], 0, 10).is_empty());
        // fewer distinct points than k
        let c = weighted_kmeans(&[[1.0, 1.0], [1.0, 1.0], [f64::NAN, 0.0]], &[1.0, 1.0, 1.0], 4, 10);
        assert_eq!(c.len(), 1);
        assert!((c[0].weight - 1.0).abs() < 1e-12);
        // zero weights: uniform
        let c = weighted_kmeans(&[[0.0, 0.0], [2.0, 0.0]], &[0.0, 0.0], 1, 10);
        assert_eq!(c[0].centroid_m, [1.0, 0.0]);
    }
}
