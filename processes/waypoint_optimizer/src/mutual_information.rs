//! Eq 16–20: the pairwise-distance approximation of mutual information and its analytic
//! gradient with respect to every sensing position.
//!
//! For clusters i, j with normalized weights w and sensing positions k (the T·R waypoints times
//! the likelihood's channels):
//!
//! * `S_ij = Σ_k D(μ_ik ‖ μ_jk) = A_i + B_j − (F Gᵀ)_ij` with `A_i = Σ_k a(μ_ik)`,
//!   `B_j = Σ_k b(μ_jk)`, `F_ik = f(μ_ik)`, `G_jk = g(μ_jk)` (see [`crate::likelihood`]);
//! * `e_ij = exp(−S_ij)`, `Z_i = Σ_j w_j e_ij`, `MI = −Σ_i w_i ln Z_i` (eq 17);
//! * with `P_ij = w_i w_j e_ij / Z_i` (so `Σ_j P_ij = w_i`, `c_j = Σ_i P_ij`), eq 18 becomes
//!   `∂MI/∂μ_ik = w_i a′_ik − f′_ik (P G)_ik + c_i b′_ik − g′_ik (Pᵀ F)_ik`, and
//!   `∂MI/∂x_p = Σ_i Σ_{k ∈ p} ∂MI/∂μ_ik · ∂μ_ik/∂x_p`.
//!
//! Each evaluation computes the per-(cluster, position) predictions and their separable terms
//! once (the paper's caching; [`Likelihood::column_terms`], a vectorized kernel for the chemical
//! model), then three n×n×K products (F Gᵀ, P G, Pᵀ F) with matrixmultiply's dgemm (~6
//! Gflop-pairs/s on one core of a 2 GHz Zen 1, AMD EPYC family 23, 75 % of its peak: at n = 100,
//! K = 25 they are ~40 % of an evaluation); the only transcendental left per pair is one `exp`,
//! a branch-free polynomial ([`gas_model::fastmath`]) so that the pair loop vectorizes.
//!
//! Threads: the outer loops run over fixed blocks of rows on the current rayon pool (eq 22);
//! every block is computed by the same sequential code whatever the pool size, and the per-row
//! results are summed in index order, so the result is bit-identical for any thread count.
//!
//! Robustness (this runs inside an NLopt callback, where a panic aborts): clusters with a
//! non-finite or non-positive weight or a non-finite source term are ignored; weights are
//! normalized; `S_ij` is clamped to ≥ 0 (rounding) and `S_ii = 0` exactly, so `Z_i ≥ w_i > 0`
//! and `0 ≤ MI ≤ H(w)`. Non-finite intermediate values (which the likelihoods should not
//! produce) are replaced by 0, and a non-finite total gives MI = 0 with a zero gradient.

use crate::likelihood::{default_column_terms, term_block as tb, Columns, Likelihood, SourceTerms, MAX_CHANNELS, TERM_BLOCKS};
use gas_model::fastmath;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The clustered belief (K-means centroids of the particle filter, section 4.2.8).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClusterBelief {
    /// Centroid source terms α_i = [x_s, y_s, z_s, Q, v, θ, D, τ] of each cluster.
    pub centroids: Vec<SourceTerms>,
    /// Weight of each cluster (any non-negative scale; normalized internally).
    pub weights: Vec<f64>,
}

impl ClusterBelief {
    /// Number of clusters (the shorter of the two vectors).
    pub fn len(&self) -> usize {
        self.centroids.len().min(self.weights.len())
    }

    /// Whether there are no clusters.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The usable clusters: finite source terms and finite positive weight, weights normalized.
    /// Returns (centroid indices, normalized weights).
    pub fn usable(&self) -> (Vec<usize>, Vec<f64>) {
        let (mut idx, mut w) = (Vec::new(), Vec::new());
        self.usable_into(&mut idx, &mut w);
        (idx, w)
    }

    /// [`Self::usable`] into reused vectors (cleared first).
    pub fn usable_into(&self, idx: &mut Vec<usize>, w: &mut Vec<f64>) {
        idx.clear();
        w.clear();
        idx.extend((0..self.len()).filter(|&i| {
            let w = self.weights[i];
            w.is_finite() && w > 0.0 && self.centroids[i].iter().all(|a| a.is_finite())
        }));
        let total: f64 = idx.iter().map(|&i| self.weights[i]).sum();
        if !(total.is_finite() && total > 0.0) {
            idx.clear();
            return;
        }
        w.extend(idx.iter().map(|&i| self.weights[i] / total));
    }

    /// Entropy H(w) (nats) of the normalized usable weights: the upper bound of eq 17.
    pub fn weight_entropy(&self) -> f64 {
        let (_, w) = self.usable();
        -w.iter().filter(|&&x| x > 0.0).map(|&x| x * x.ln()).sum::<f64>()
    }
}

/// Rows per rayon task in pass 1 (task overhead ~1 µs exceeds the work of fewer rows).
const ROWS_PER_TASK: usize = 4;

/// Largest number of rows per block matmul in passes 2–3.
const BLOCK_ROWS: usize = 64;

/// Rows per block in passes 2–3 for n clusters: an even number of equal blocks of at most
/// [`BLOCK_ROWS`] rows (n = 100: two blocks of 50, so both cores are busy, and matrixmultiply
/// packs the shared operand twice instead of four times with 32-row blocks: −10 µs). It depends
/// on n only, never on the thread count, so each element is computed the same way on any pool.
fn block_rows(n: usize) -> usize {
    let blocks = 2 * n.div_ceil(2 * BLOCK_ROWS).max(1);
    n.div_ceil(blocks).max(1)
}

/// `exp(−S)` for S beyond this is below 1e-304 and is set to 0: a contribution that small to
/// Z_i ≥ w_i is far below rounding, and it keeps subnormal numbers (100× slower) out of the
/// products.
const EXPONENT_CUTOFF: f64 = 700.0;

/// −ln 2⁻⁵⁴: a pair term w_j e^(−S) below 2⁻⁵⁴·w_i is under half an ulp of Z_i ≥ w_i.
const ROUNDING_EXPONENT: f64 = 54.0 * std::f64::consts::LN_2;

/// P_ij below this are set to 0 for the same reason.
const TINY: f64 = 1e-280;

/// Reusable buffers for repeated evaluations (one per optimizer solve; not shared). After the
/// first evaluation of a problem size an evaluation allocates nothing.
#[derive(Debug, Default, Clone)]
pub struct Workspace {
    /// n × (TERM_BLOCKS·K): per row the blocks of [`crate::likelihood::term_block`].
    terms: Vec<f64>,
    a_sum: Vec<f64>,
    b_sum: Vec<f64>,
    /// n × n: P_ij.
    p: Vec<f64>,
    /// n × K: the i-side part of ∂MI/∂μ_ik.
    coef_a: Vec<f64>,
    /// n × K: the j-side part.
    coef_b: Vec<f64>,
    row_terms: Vec<f64>,
    /// Positions as coordinate vectors (x | y | z, K/channels each).
    coordinates: Vec<f64>,
    /// Usable cluster indices, their normalized weights and the logarithms of those.
    index: Vec<usize>,
    weights: Vec<f64>,
    ln_weights: Vec<f64>,
    /// 3 × K: Σ_i (coef_a + coef_b)_ik ∂μ_ik/∂x per column, then folded per position.
    column_gradient: Vec<f64>,
    /// Test switch: the same algebra with libm's exp/ln and the default per-position
    /// predictions instead of the vectorized kernels (the "plain" evaluation they are tested
    /// against).
    plain: bool,
}

/// A strided matrix operand: (data, rows, cols, row stride, column stride).
type Strided<'a> = (&'a [f64], usize, usize, usize, usize);

/// `C = A·B` (overwrite; C row-major with row stride `c_row_stride`) with matrixmultiply's
/// dgemm, which takes any strides and sizes (its result for an element does not depend on the
/// block it lies in). Operands too short for their shape (an internal error) leave C as it is
/// rather than read out of bounds; k = 0 gives zeros.
fn gemm_strided(a: Strided, b: Strided, c: &mut [f64], c_row_stride: usize) {
    let (ad, m, k, ars, acs) = a;
    let (bd, kb, n, brs, bcs) = b;
    if m == 0 || n == 0 {
        return;
    }
    let span = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs + 1;
    if c.len() < span(m, n, c_row_stride, 1) {
        debug_assert!(false, "gemm output too short");
        return;
    }
    if k == 0 {
        for i in 0..m {
            c[i * c_row_stride..i * c_row_stride + n].fill(0.0);
        }
        return;
    }
    let to_isize = |x: usize| isize::try_from(x).ok();
    let strides = (to_isize(ars), to_isize(acs), to_isize(brs), to_isize(bcs), to_isize(c_row_stride));
    let (Some(ars), Some(acs), Some(brs), Some(bcs), Some(crs)) = strides else { return };
    if k != kb || ad.len() < span(m, k, ars as usize, acs as usize) || bd.len() < span(k, n, brs as usize, bcs as usize) {
        debug_assert!(false, "gemm operand shapes");
        return;
    }
    // SAFETY: every element dgemm reads (A: (i, q) at i·ars + q·acs, i < m, q < k; B likewise)
    // or writes (C: (i, j) at i·crs + j, i < m, j < n) lies inside its slice (checked above),
    // and C does not alias A or B (it is a distinct &mut).
    unsafe {
        matrixmultiply::dgemm(m, k, n, 1.0, ad.as_ptr(), ars, acs, bd.as_ptr(), brs, bcs, 0.0, c.as_mut_ptr(), crs, 1);
    }
}

/// Σ x in a fixed order with four interleaved partial sums (vectorizable, and independent of
/// the thread count because the slice is always a whole row).
#[inline]
fn sum4(x: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let chunks = x.chunks_exact(4);
    let tail: f64 = chunks.remainder().iter().sum();
    for c in chunks {
        for q in 0..4 {
            acc[q] += c[q];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

#[inline]
fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}

/// Pass 2's pair loop for row i: e_ij = w_j exp(−S_ij) with S_ij = A_i + B_j − C_ij (C on
/// entry in `row`, e on exit), branch-free so that it vectorizes: S < 0 (rounding) counts as
/// 0, and pairs with S ≥ 700 (underflow) or w_j e^(−S) < 2⁻⁵⁴ w_i (below half an ulp of
/// Z_i ≥ w_i, i.e. S ≥ ln w_j − ln w_i + 37.4) or a NaN S give 0.
#[inline(always)]
fn pair_row_body(row: &mut [f64], a_i: f64, limit_i: f64, b: &[f64], w: &[f64], ln_w: &[f64]) {
    let n = row.len();
    let (b, w, ln_w) = (&b[..n], &w[..n], &ln_w[..n]);
    for j in 0..n {
        let s = a_i + b[j] - row[j];
        let clamped = if s > 0.0 { s } else { 0.0 };
        let e = w[j] * fastmath::exp_unfused(-clamped);
        let keep = (s < EXPONENT_CUTOFF) & (s < limit_i + ln_w[j]);
        row[j] = if keep { e } else { 0.0 };
    }
}

gas_model::fma_dispatch!(avx2:
    /// [`pair_row_body`] with the widest vectors the CPU has (same bits either way: no
    /// contraction, no reordering).
    fn pair_row via pair_row_avx2 = pair_row_body(row: &mut [f64], a_i: f64, limit_i: f64, b: &[f64], w: &[f64], ln_w: &[f64])
);

/// [`pair_row_body`] with libm's exp (the plain evaluation of the tests).
fn pair_row_plain(row: &mut [f64], a_i: f64, limit_i: f64, b: &[f64], w: &[f64], ln_w: &[f64]) {
    for (j, x) in row.iter_mut().enumerate() {
        let s = a_i + b[j] - *x;
        let keep = s < EXPONENT_CUTOFF && s < limit_i + ln_w[j];
        *x = if keep { w[j] * (-s.max(0.0)).exp() } else { 0.0 };
    }
}

impl Workspace {
    /// Empty buffers; they grow to the largest problem seen.
    pub fn new() -> Self {
        Self::default()
    }

    /// Eq 17 (and eq 18 when `gradient` is given, one entry per position, overwritten).
    ///
    /// `positions` are all T·R sensing positions (order irrelevant to the value; the gradient
    /// follows the same order).
    pub fn evaluate<L: Likelihood + ?Sized>(
        &mut self,
        belief: &ClusterBelief,
        positions: &[[f64; 3]],
        likelihood: &L,
        mut gradient: Option<&mut [[f64; 3]]>,
    ) -> f64 {
        if let Some(g) = gradient.as_deref_mut() {
            g.iter_mut().for_each(|x| *x = [0.0; 3]);
        }
        belief.usable_into(&mut self.index, &mut self.weights);
        let n = self.index.len();
        let channels = likelihood.channel_count().clamp(1, MAX_CHANNELS);
        let m = positions.len();
        let k_cols = m * channels;
        if n < 2 || k_cols == 0 {
            return 0.0;
        }
        let want_gradient = gradient.is_some();
        let stride = TERM_BLOCKS * k_cols;
        self.terms.resize(n * stride, 0.0);
        self.a_sum.resize(n, 0.0);
        self.b_sum.resize(n, 0.0);
        self.coordinates.clear();
        for axis in 0..3 {
            self.coordinates.extend(positions.iter().map(|p| p[axis]));
        }
        self.ln_weights.clear();
        self.ln_weights.extend(self.weights.iter().map(|x| x.ln()));

        // Pass 1: predictions and separable terms per (cluster, column), cached.
        let (xs, rest) = self.coordinates.split_at(m);
        let (ys, zs) = rest.split_at(m);
        let columns = Columns { positions, x: xs, y: ys, z: zs };
        let index = &self.index;
        let plain = self.plain;
        self.terms
            .par_chunks_mut(stride)
            .zip(self.a_sum.par_iter_mut().zip(self.b_sum.par_iter_mut()))
            .enumerate()
            .with_min_len(ROWS_PER_TASK)
            .for_each(|(i, (row, (a_sum, b_sum)))| {
                if plain {
                    default_column_terms(likelihood, &columns, &belief.centroids[index[i]], row);
                } else {
                    likelihood.column_terms(&columns, &belief.centroids[index[i]], row);
                }
                *a_sum = row[tb::A * k_cols..(tb::A + 1) * k_cols].iter().sum();
                *b_sum = row[tb::B * k_cols..(tb::B + 1) * k_cols].iter().sum();
            });

        let terms = &self.terms;
        let a_sum = &self.a_sum;
        let b_sum = &self.b_sum;
        let q_row = |i: usize, q: usize| &terms[i * stride + q * k_cols..i * stride + (q + 1) * k_cols];
        // F (n × K) and G (n × K) as strided views into the cached rows (row stride `stride`)
        let view = |q: usize, rows: std::ops::Range<usize>| -> Strided {
            let off = rows.start * stride + q * k_cols;
            let len = rows.len();
            (&terms[off..off + (len.max(1) - 1) * stride + k_cols], len, k_cols, stride, 1)
        };
        // Gᵀ (K × n): element (k, j) at j·stride + k
        let g_off = tb::G * k_cols;
        let g_t: Strided = (&terms[g_off..g_off + (n - 1) * stride + k_cols], k_cols, n, 1, stride);
        let g_all = view(tb::G, 0..n);
        let f_all = view(tb::F, 0..n);

        // Pass 2, per block of rows i: C = F Gᵀ (a matmul), then S, e, Z_i, P and the
        // i-side gradient coefficients w_i a′ − f′ ∘ (P G).
        self.p.resize(n * n, 0.0);
        self.coef_a.resize(n * k_cols, 0.0);
        self.row_terms.resize(n, 0.0);
        let rows = block_rows(n);
        let w = &self.weights;
        let ln_w = &self.ln_weights;
        self.p
            .par_chunks_mut(rows * n)
            .zip(self.coef_a.par_chunks_mut(rows * k_cols).zip(self.row_terms.par_chunks_mut(rows)))
            .enumerate()
            .for_each(|(blk, (p_blk, (coef_blk, row_terms)))| {
                let r0 = blk * rows;
                let len = row_terms.len();
                gemm_strided(view(tb::F, r0..r0 + len), g_t, p_blk, n);
                for (li, (p_row, row_term)) in p_blk.chunks_exact_mut(n).zip(row_terms.iter_mut()).enumerate() {
                    let i = r0 + li;
                    if plain {
                        pair_row_plain(p_row, a_sum[i], ROUNDING_EXPONENT - ln_w[i], b_sum, w, ln_w);
                    } else {
                        pair_row(p_row, a_sum[i], ROUNDING_EXPONENT - ln_w[i], b_sum, w, ln_w);
                    }
                    // e_ii = 1 exactly, so z ≥ w_i > 0
                    p_row[i] = w[i];
                    let z = sum4(p_row);
                    *row_term = w[i] * z.ln();
                    if want_gradient {
                        let scale = w[i] / z;
                        for x in p_row.iter_mut() {
                            let v = *x * scale;
                            *x = if v < TINY { 0.0 } else { v };
                        }
                    }
                }
                if !want_gradient {
                    return;
                }
                gemm_strided((&*p_blk, len, n, n, 1), g_all, coef_blk, k_cols);
                for (li, coef) in coef_blk.chunks_exact_mut(k_cols).enumerate() {
                    let i = r0 + li;
                    let (da, df) = (q_row(i, tb::DA), q_row(i, tb::DF));
                    for k in 0..k_cols {
                        coef[k] = w[i] * da[k] - df[k] * coef[k];
                    }
                }
            });

        let mi = -self.row_terms.iter().sum::<f64>();
        if !mi.is_finite() {
            tracing::warn!(mi, "mutual information not finite; returning 0");
            return 0.0;
        }
        let Some(gradient) = gradient else {
            return mi.max(0.0);
        };

        // Pass 3, per block of columns j: Pᵀ F (a matmul) and c_j = Σ_i P_ij, giving the
        // j-side coefficients c_j b′_j − g′_j ∘ (Pᵀ F)_j.
        self.coef_b.resize(n * k_cols, 0.0);
        let p = &self.p;
        self.coef_b.par_chunks_mut(rows * k_cols).enumerate().for_each(|(blk, coef_blk)| {
            let j0 = blk * rows;
            let len = coef_blk.len() / k_cols;
            // (Pᵀ)[j0.., :] (len × n): element (jj, i) = P[i, j0 + jj] at i·n + j0 + jj
            gemm_strided((&p[j0..j0 + (n - 1) * n + len], len, n, 1, n), f_all, coef_blk, k_cols);
            // column sums c_j, i ascending (rows of P are contiguous: vectorizable)
            let mut c = [0.0f64; BLOCK_ROWS];
            let c = &mut c[..len];
            for i in 0..n {
                for (cj, pij) in c.iter_mut().zip(&p[i * n + j0..i * n + j0 + len]) {
                    *cj += pij;
                }
            }
            for (lj, coef) in coef_blk.chunks_exact_mut(k_cols).enumerate() {
                let j = j0 + lj;
                let (db, dg) = (q_row(j, tb::DB), q_row(j, tb::DG));
                for k in 0..k_cols {
                    coef[k] = c[lj] * db[k] - dg[k] * coef[k];
                }
            }
        });

        // Chain rule to positions: per column Σ_i, rows in index order, then the channels of
        // each position.
        self.column_gradient.clear();
        self.column_gradient.resize(3 * k_cols, 0.0);
        for i in 0..n {
            let (ca, cb) = (&self.coef_a[i * k_cols..(i + 1) * k_cols], &self.coef_b[i * k_cols..(i + 1) * k_cols]);
            for axis in 0..3 {
                let grads = q_row(i, tb::GRADIENT + axis);
                let acc = &mut self.column_gradient[axis * k_cols..(axis + 1) * k_cols];
                for k in 0..k_cols {
                    acc[k] += (ca[k] + cb[k]) * grads[k];
                }
            }
        }
        for (p_idx, out) in gradient.iter_mut().enumerate().take(m) {
            for (axis, o) in out.iter_mut().enumerate() {
                let mut sum = 0.0;
                for c in 0..channels {
                    sum += self.column_gradient[axis * k_cols + p_idx * channels + c];
                }
                *o = finite_or_zero(sum);
            }
        }
        mi.max(0.0)
    }
}

/// Eq 17: the approximate mutual information (nats) between the observations at `positions`
/// (all T·R sensing positions of the team) and the source terms.
pub fn mutual_information<L: Likelihood + ?Sized>(belief: &ClusterBelief, positions: &[[f64; 3]], likelihood: &L) -> f64 {
    Workspace::new().evaluate(belief, positions, likelihood, None)
}

/// Eq 17 and its gradient (eq 18–19) with respect to each position (nats/m).
pub fn mutual_information_and_gradient<L: Likelihood + ?Sized>(
    belief: &ClusterBelief,
    positions: &[[f64; 3]],
    likelihood: &L,
) -> (f64, Vec<[f64; 3]>) {
    let mut g = vec![[0.0; 3]; positions.len()];
    let mi = Workspace::new().evaluate(belief, positions, likelihood, Some(&mut g));
    (mi, g)
}

/// The textbook double loop of eq 17/18 with the likelihood's direct premetric (no caching,
/// no matrix products): the reference the fast path is tested against.
pub fn mutual_information_reference<L: Likelihood + ?Sized>(
    belief: &ClusterBelief,
    positions: &[[f64; 3]],
    likelihood: &L,
) -> (f64, Vec<[f64; 3]>) {
    let (idx, w) = belief.usable();
    let n = idx.len();
    let channels = likelihood.channel_count().clamp(1, MAX_CHANNELS);
    let mut grad = vec![[0.0; 3]; positions.len()];
    if n < 2 {
        return (0.0, grad);
    }
    let pred: Vec<Vec<_>> = idx.iter().map(|&i| positions.iter().map(|&p| likelihood.predict(p, &belief.centroids[i])).collect()).collect();
    let mut mi = 0.0;
    for i in 0..n {
        let mut z = 0.0;
        let mut dz = vec![[0.0; 3]; positions.len()];
        for j in 0..n {
            let mut s = 0.0;
            let mut ds = vec![[0.0; 3]; positions.len()];
            for p in 0..positions.len() {
                for c in 0..channels {
                    let (pi, pj) = (&pred[i][p], &pred[j][p]);
                    s += likelihood.premetric(pi.mean[c], pj.mean[c]);
                    let g = likelihood.premetric_gradient(pi.mean[c], pj.mean[c], pi.gradient[c], pj.gradient[c]);
                    for a in 0..3 {
                        ds[p][a] += g[a];
                    }
                }
            }
            let e = (-s).exp();
            z += w[j] * e;
            for p in 0..positions.len() {
                for a in 0..3 {
                    dz[p][a] += w[j] * e * ds[p][a];
                }
            }
        }
        mi -= w[i] * z.ln();
        for p in 0..positions.len() {
            for a in 0..3 {
                grad[p][a] += w[i] * dz[p][a] / z;
            }
        }
    }
    (mi, grad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::likelihood::{GaussianBearing, GaussianRange, PoissonChemical, SensorModel};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_belief(rng: &mut ChaCha8Rng, n: usize) -> ClusterBelief {
        let centroids = (0..n)
            .map(|_| {
                [
                    rng.gen_range(0.0..50.0),
                    rng.gen_range(0.0..50.0),
                    rng.gen_range(1.0..4.0),
                    rng.gen_range(50.0..800.0),
                    rng.gen_range(0.5..4.0),
                    rng.gen_range(0.0..std::f64::consts::TAU),
                    rng.gen_range(0.2..2.0),
                    rng.gen_range(0.5..5.0),
                ]
            })
            .collect();
        let weights = (0..n).map(|_| rng.gen_range(0.05..1.0)).collect();
        ClusterBelief { centroids, weights }
    }

    fn random_positions(rng: &mut ChaCha8Rng, m: usize) -> Vec<[f64; 3]> {
        (0..m).map(|_| [rng.gen_range(0.0..50.0), rng.gen_range(0.0..50.0), rng.gen_range(1.0..4.0)]).collect()
    }

    fn models() -> [SensorModel; 3] {
        [
            SensorModel::Chemical(PoissonChemical::default()),
            SensorModel::Range(GaussianRange::default()),
            SensorModel::Bearing(GaussianBearing::default()),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        /// Analytic gradient vs central finite differences of the fast MI.
        #[test]
        fn gradient_matches_central_differences(seed in any::<u64>(), n in 2usize..12, t in 1usize..5, r in 1usize..4, model in 0usize..3) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let belief = random_belief(&mut rng, n);
            let pos = random_positions(&mut rng, t * r);
            let l = models()[model];
            let (mi, g) = mutual_information_and_gradient(&belief, &pos, &l);
            prop_assert!(mi.is_finite());
            let scale = g.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
            for p in 0..pos.len() {
                for a in 0..3 {
                    let h = 1e-5;
                    let (mut up, mut dn) = (pos.clone(), pos.clone());
                    up[p][a] += h;
                    dn[p][a] -= h;
                    let fd = (mutual_information(&belief, &up, &l) - mutual_information(&belief, &dn, &l)) / (2.0 * h);
                    // relative error against the largest gradient component (a component that
                    // is ~0 has no meaningful relative error of its own); below 1e-4 nats/m the
                    // field is flat and the difference quotient is rounding noise (~1e-11)
                    let err = (g[p][a] - fd).abs() / scale.max(1e-4);
                    prop_assert!(err <= 1e-5, "p {} a {} analytic {} fd {} err {}", p, a, g[p][a], fd, err);
                }
            }
        }

        /// The cached matrix-product evaluation equals the textbook double loop.
        #[test]
        fn fast_path_equals_reference(seed in any::<u64>(), n in 1usize..10, m in 1usize..8, model in 0usize..3) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let belief = random_belief(&mut rng, n);
            let pos = random_positions(&mut rng, m);
            let l = models()[model];
            let (mi, g) = mutual_information_and_gradient(&belief, &pos, &l);
            let (mi_ref, g_ref) = mutual_information_reference(&belief, &pos, &l);
            prop_assert!((mi - mi_ref).abs() <= 1e-9 * (1.0 + mi_ref.abs()), "{} vs {}", mi, mi_ref);
            let scale = g_ref.iter().flatten().fold(1e-9f64, |m, x| m.max(x.abs()));
            for (a, b) in g.iter().flatten().zip(g_ref.iter().flatten()) {
                prop_assert!((a - b).abs() <= 1e-7 * scale + 1e-12, "{} vs {}", a, b);
            }
        }

        /// 0 ≤ MI ≤ H(w).
        #[test]
        fn bounded_by_weight_entropy(seed in any::<u64>(), n in 1usize..20, m in 1usize..10, model in 0usize..3) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let belief = random_belief(&mut rng, n);
            let pos = random_positions(&mut rng, m);
            let mi = mutual_information(&belief, &pos, &models()[model]);
            prop_assert!(mi >= 0.0);
            prop_assert!(mi <= belief.weight_entropy() + 1e-12, "{} > {}", mi, belief.weight_entropy());
        }
    }

    /// The vectorized kernels (chemical eq 8 cache, branch-free exp in the pair loop) against
    /// the same evaluation with libm and the per-position default path: MI to 1e−12 relative,
    /// the gradient to 1e−12 of its largest component, for every model and several sizes
    /// (including n > one block and K not a multiple of the vector width).
    #[test]
    fn vectorized_kernels_equal_the_plain_evaluation() {
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        for (n, m) in [(2usize, 1usize), (7, 3), (40, 13), (100, 25), (130, 10)] {
            let belief = random_belief(&mut rng, n);
            let pos = random_positions(&mut rng, m);
            for l in models() {
                let mut fast = Workspace::new();
                let mut plain = Workspace { plain: true, ..Workspace::new() };
                let (mut g_fast, mut g_plain) = (vec![[0.0; 3]; m], vec![[0.0; 3]; m]);
                let mi_fast = fast.evaluate(&belief, &pos, &l, Some(&mut g_fast));
                let mi_plain = plain.evaluate(&belief, &pos, &l, Some(&mut g_plain));
                assert!((mi_fast - mi_plain).abs() <= 1e-12 * mi_plain.abs().max(1e-3), "{l:?} n {n}: {mi_fast} vs {mi_plain}");
                let scale = g_plain.iter().flatten().fold(1e-12f64, |s, x| s.max(x.abs()));
                for (a, b) in g_fast.iter().flatten().zip(g_plain.iter().flatten()) {
                    assert!((a - b).abs() <= 1e-12 * scale, "{l:?} n {n}: {a} vs {b} (scale {scale})");
                }
            }
        }
    }

    #[test]
    fn zero_when_all_clusters_predict_the_same() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let one = random_belief(&mut rng, 1);
        let belief = ClusterBelief { centroids: vec![one.centroids[0]; 6], weights: vec![0.1, 0.2, 0.3, 0.1, 0.2, 0.1] };
        let pos = random_positions(&mut rng, 10);
        for l in models() {
            // exactly 0 up to the rounding of S_ij = A_i + B_j − (F Gᵀ)_ij
            let (mi, g) = mutual_information_and_gradient(&belief, &pos, &l);
            assert!(mi.abs() < 1e-12, "{l:?}: {mi}");
            assert!(g.iter().flatten().all(|x| x.abs() < 1e-9), "{l:?}: {g:?}");
        }
        // a source term that does not change the range observation (Q) also gives 0 for range
        let mut other = one.centroids[0];
        other[3] *= 3.0;
        let b2 = ClusterBelief { centroids: vec![one.centroids[0], other], weights: vec![0.5, 0.5] };
        assert!(mutual_information(&b2, &pos, &GaussianRange::default()) < 1e-12);
    }

    #[test]
    fn grows_as_two_clusters_separate() {
        // two sources, the second moved away along x; a sensor row that sees both
        let base = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];
        let pos: Vec<[f64; 3]> = (0..5).map(|i| [20.0 + 3.0 * i as f64, 22.0, 2.5]).collect();
        for l in models() {
            let mut last = -1.0;
            for step in 0..6 {
                let mut b = base;
                b[0] += 0.3 * step as f64;
                let belief = ClusterBelief { centroids: vec![base, b], weights: vec![0.5, 0.5] };
                let mi = mutual_information(&belief, &pos, &l);
                assert!(mi > last, "{l:?}: step {step}: {mi} <= {last}");
                last = mi;
            }
            // far apart it approaches H(w) = ln 2
            let mut far = base;
            far[0] += 20.0;
            far[1] -= 20.0;
            let belief = ClusterBelief { centroids: vec![base, far], weights: vec![0.5, 0.5] };
            let mi = mutual_information(&belief, &pos, &l);
            assert!(mi > last && mi <= 2f64.ln() + 1e-12);
        }
    }

    #[test]
    fn degenerate_beliefs_are_finite() {
        let base = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];
        let on_source = vec![[25.0, 25.0, 2.5], [25.0, 20.0, 2.5]];
        let cases = vec![
            ClusterBelief { centroids: vec![base, base], weights: vec![0.0, 0.0] },
            ClusterBelief { centroids: vec![base, base], weights: vec![f64::NAN, 1.0] },
            ClusterBelief { centroids: vec![base, [f64::NAN; 8]], weights: vec![1.0, 1.0] },
            ClusterBelief { centroids: vec![base, [0.0; 8]], weights: vec![1.0, 1.0] },
            ClusterBelief { centroids: vec![base, [25.0, 25.0, 2.5, 1e300, 0.0, 0.0, 0.0, 0.0]], weights: vec![1.0, 1e-300] },
            ClusterBelief { centroids: vec![base], weights: vec![1.0, 2.0] },
            ClusterBelief::default(),
        ];
        for belief in &cases {
            for l in models() {
                for pos in [on_source.clone(), vec![], vec![[f64::MAX, 0.0, 0.0]]] {
                    let (mi, g) = mutual_information_and_gradient(belief, &pos, &l);
                    assert!(mi.is_finite() && mi >= 0.0, "{belief:?} {l:?} {mi}");
                    assert!(g.iter().flatten().all(|x| x.is_finite()));
                }
            }
        }
    }

    #[test]
    fn large_blocked_matmul_path_equals_reference() {
        // n = 70: two 35-row blocks, K = 25 or 50: matrixmultiply's gemm
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let belief = random_belief(&mut rng, 70);
        let pos = random_positions(&mut rng, 25);
        // noisy range/bearing sensors, so that 25 observations do not saturate MI at H(w)
        let noisy = [
            SensorModel::Chemical(PoissonChemical::default()),
            SensorModel::Range(GaussianRange { sigma_m: 60.0 }),
            SensorModel::Bearing(GaussianBearing { sigma_rad: 3.0 }),
        ];
        for l in noisy {
            let (mi, g) = mutual_information_and_gradient(&belief, &pos, &l);
            let (mi_ref, g_ref) = mutual_information_reference(&belief, &pos, &l);
            assert!((mi - mi_ref).abs() <= 1e-9 * (1.0 + mi_ref), "{l:?}: {mi} vs {mi_ref}");
            let scale = g_ref.iter().flatten().fold(1e-9f64, |m, x| m.max(x.abs()));
            assert!(scale > 1e-3, "{l:?}: flat test problem");
            for (a, b) in g.iter().flatten().zip(g_ref.iter().flatten()) {
                assert!((a - b).abs() <= 1e-7 * scale, "{l:?}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn identical_for_one_and_two_threads() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let belief = random_belief(&mut rng, 57);
        let pos = random_positions(&mut rng, 15);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for l in models() {
            let a = one.install(|| mutual_information_and_gradient(&belief, &pos, &l));
            let b = two.install(|| mutual_information_and_gradient(&belief, &pos, &l));
            assert_eq!(a.0.to_bits(), b.0.to_bits());
            for (x, y) in a.1.iter().flatten().zip(b.1.iter().flatten()) {
                assert_eq!(x.to_bits(), y.to_bits());
            }
        }
    }
}
