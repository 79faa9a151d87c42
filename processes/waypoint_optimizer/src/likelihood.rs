//! Planning likelihoods: what a cluster predicts a sensor at a position would observe, and the
//! pairwise premetric between two clusters' predictions (the `D(p_i ‖ p_j)` of eq 16).
//!
//! Every premetric here is the KL divergence of a one-parameter family, and each is *separable*:
//! `D(μ_i ‖ μ_j) = a(μ_i) + b(μ_j) − f(μ_i)·g(μ_j)`. Summed over the T·R sensing positions the
//! cross term becomes a matrix product, which is what makes eq 17 fast (see
//! [`crate::mutual_information`]).
//!
//! | model | observation | a(μ) | b(μ) | f(μ) | g(μ) |
//! |---|---|---|---|---|---|
//! | Poisson (eq 15, KL) | counts, mean μ | μ ln μ − μ | μ | μ | ln μ |
//! | Gaussian, σ (eq 21) | mean μ | μ²/2σ² | μ²/2σ² | μ/σ² | μ |
//!
//! (Poisson: `KL = μ_i ln(μ_i/μ_j) + μ_j − μ_i`; Gaussian: `KL = (μ_i − μ_j)²/2σ²`.)

use gas_model::{PlumeModel, SOURCE_TERM_COUNT};
use serde::{Deserialize, Serialize};

/// Largest number of scalar observation channels per sensing position (bearing uses two).
pub const MAX_CHANNELS: usize = 2;

/// Source terms of one cluster centroid, α = [x_s, y_s, z_s, Q, v, θ, D, τ].
pub type SourceTerms = [f64; SOURCE_TERM_COUNT];

/// One cluster's predicted observation at one position: the mean of each channel and its
/// gradient with respect to the sensor position (m⁻¹ times the channel's unit).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Prediction {
    /// Mean of each channel (only the first [`Likelihood::channel_count`] are used).
    pub mean: [f64; MAX_CHANNELS],
    /// ∂mean/∂(x, y, z) of each channel.
    pub gradient: [[f64; 3]; MAX_CHANNELS],
}

/// The separable pieces of a premetric at one mean value, and their derivatives d/dμ.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SeparableTerms {
    /// a(μ): the part that depends on the first argument only.
    pub a: f64,
    /// a′(μ).
    pub da: f64,
    /// b(μ): the part that depends on the second argument only.
    pub b: f64,
    /// b′(μ).
    pub db: f64,
    /// f(μ): the first-argument factor of the cross term.
    pub f: f64,
    /// f′(μ).
    pub df: f64,
    /// g(μ): the second-argument factor of the cross term.
    pub g: f64,
    /// g′(μ).
    pub dg: f64,
}

/// A planning likelihood with a separable premetric.
///
/// Implementations must be total: any finite input gives finite outputs (the objective runs
/// inside an NLopt callback, where a panic aborts the process).
pub trait Likelihood: Sync {
    /// Number of scalar channels per sensing position, 1..=[`MAX_CHANNELS`].
    fn channel_count(&self) -> usize;

    /// Predicted mean of each channel at `position` for a cluster with source terms `alpha`,
    /// with its spatial gradient.
    fn predict(&self, position: [f64; 3], alpha: &SourceTerms) -> Prediction;

    /// Predictions of one cluster at every position of `positions`, written into `out` (same
    /// order; the shorter of the two lengths is filled). Equal to calling [`Self::predict`] per
    /// position, which is the default; a likelihood with per-cluster constants (the chemical
    /// model's λ, sin θ, cos θ) overrides it to compute them once per cluster.
    fn predict_row(&self, positions: &[[f64; 3]], alpha: &SourceTerms, out: &mut [Prediction]) {
        for (o, &p) in out.iter_mut().zip(positions) {
            *o = self.predict(p, alpha);
        }
    }

    /// The separable terms of the premetric at mean `mean` (see the module table).
    fn separable_terms(&self, mean: f64) -> SeparableTerms;

    /// One cluster's cached row of the MI evaluation (the paper's per-evaluation cache): for
    /// every column k = position·channels + channel, the separable terms and the mean's
    /// spatial gradient, in [`TERM_BLOCKS`] blocks of `columns.len()·channels` values each, in
    /// the order of [`term_block`]. Non-finite values are replaced by 0 (a non-finite mean by
    /// mean 0 with a zero gradient) and gradient components below 1e−200 in magnitude by 0
    /// (subnormals in the products are ~100× slower).
    ///
    /// The default is [`Self::predict_row`] + [`Self::separable_terms`] per column; the
    /// chemical model overrides it with a vectorized kernel (equal to the default to a few ulp,
    /// tested).
    fn column_terms(&self, columns: &Columns, alpha: &SourceTerms, row: &mut [f64]) {
        default_column_terms(self, columns, alpha, row);
    }

    /// The premetric of one channel, `D(p(μ_i) ‖ p(μ_j))`, written directly (not through the
    /// separable form); the tests compare the fast path against it.
    fn premetric(&self, mean_i: f64, mean_j: f64) -> f64;

    /// `∂D(p(μ_i) ‖ p(μ_j))/∂χ` for one channel, given ∂μ_i/∂χ and ∂μ_j/∂χ (eq 20 / eq 21).
    fn premetric_gradient(&self, mean_i: f64, mean_j: f64, gradient_i: [f64; 3], gradient_j: [f64; 3]) -> [f64; 3];
}

/// Number of value blocks per cluster row of [`Likelihood::column_terms`].
pub const TERM_BLOCKS: usize = 11;

/// Block indices of a [`Likelihood::column_terms`] row.
pub mod term_block {
    /// a(μ).
    pub const A: usize = 0;
    /// b(μ).
    pub const B: usize = 1;
    /// f(μ).
    pub const F: usize = 2;
    /// g(μ).
    pub const G: usize = 3;
    /// a′(μ).
    pub const DA: usize = 4;
    /// b′(μ).
    pub const DB: usize = 5;
    /// f′(μ).
    pub const DF: usize = 6;
    /// g′(μ).
    pub const DG: usize = 7;
    /// ∂μ/∂x (then ∂μ/∂y, ∂μ/∂z in the next two blocks).
    pub const GRADIENT: usize = 8;
}

/// The sensing positions of one evaluation, as given (array of structs) and split into
/// coordinate vectors (structure of arrays, for vectorized kernels). All four have one entry
/// per position.
#[derive(Debug, Clone, Copy)]
pub struct Columns<'a> {
    /// Positions (x, y, z) in m.
    pub positions: &'a [[f64; 3]],
    /// x of each position (m).
    pub x: &'a [f64],
    /// y of each position (m).
    pub y: &'a [f64],
    /// z of each position (m).
    pub z: &'a [f64],
}

#[inline]
fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}

/// Positions per `predict_row` call of the default `column_terms` (a stack buffer).
const PREDICTION_CHUNK: usize = 32;

/// Writes column `k` of a cluster row from one prediction channel, sanitized as documented at
/// [`Likelihood::column_terms`].
#[inline]
fn write_column<L: Likelihood + ?Sized>(l: &L, mean: f64, grad: [f64; 3], k: usize, k_cols: usize, row: &mut [f64]) {
    let (mean, grad) = if mean.is_finite() { (mean, grad) } else { (0.0, [0.0; 3]) };
    let t = l.separable_terms(mean);
    let vals = [t.a, t.b, t.f, t.g, t.da, t.db, t.df, t.dg].map(finite_or_zero);
    for (q, v) in vals.into_iter().enumerate() {
        row[q * k_cols + k] = v;
    }
    for (axis, g) in grad.into_iter().enumerate() {
        let g = finite_or_zero(g);
        row[(term_block::GRADIENT + axis) * k_cols + k] = if g.abs() < 1e-200 { 0.0 } else { g };
    }
}

/// The default [`Likelihood::column_terms`] (also the reference of the chemical kernel).
/// `row` shorter than [`TERM_BLOCKS`]·K leaves it untouched.
pub fn default_column_terms<L: Likelihood + ?Sized>(l: &L, columns: &Columns, alpha: &SourceTerms, row: &mut [f64]) {
    let channels = l.channel_count().clamp(1, MAX_CHANNELS);
    let k_cols = columns.positions.len() * channels;
    if row.len() < TERM_BLOCKS * k_cols {
        return;
    }
    let mut buffer = [Prediction::default(); PREDICTION_CHUNK];
    for (chunk_index, chunk) in columns.positions.chunks(PREDICTION_CHUNK).enumerate() {
        l.predict_row(chunk, alpha, &mut buffer[..chunk.len()]);
        for (offset, pred) in buffer[..chunk.len()].iter().enumerate() {
            let p = chunk_index * PREDICTION_CHUNK + offset;
            for c in 0..channels {
                write_column(l, pred.mean[c], pred.gradient[c], p * channels + c, k_cols, row);
            }
        }
    }
}

/// Eq 15: the chemical sensor as a Poisson count without sensor dynamics.
///
/// The Poisson mean of one sample is `μ = ẑ(x, α)/f_s + μ_floor`: eq 8's encounter rate (1/s)
/// times the sample duration 1/f_s, as eq 12 does, plus a tiny constant floor. The floor is a
/// background count that keeps `ln μ` finite where the plume underflows to 0 and, unlike a
/// `max`, keeps the objective smooth (the gradient is that of ẑ/f_s everywhere).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoissonChemical {
    /// Plume constants of eq 8 (the sensor radius a).
    pub plume: PlumeModel,
    /// Sensor sampling frequency f_s (Hz) of eq 12; 1 Hz: the rate plume is sampled once per
    /// second in the simulator, so the Poisson mean is the rate in encounters per second.
    pub sample_rate_hz: f64,
    /// Additive floor on the Poisson mean (counts); 1e-9 keeps ln μ ≥ −20.7, so a KL between a
    /// cluster that predicts nothing and one that predicts k counts stays finite (~20.7·k).
    pub mean_floor: f64,
}

impl Default for PoissonChemical {
    fn default() -> Self {
        Self { plume: PlumeModel::default(), sample_rate_hz: 1.0, mean_floor: 1e-9 }
    }
}

impl PoissonChemical {
    fn floor(&self) -> f64 {
        if self.mean_floor.is_finite() && self.mean_floor > 0.0 {
            self.mean_floor
        } else {
            1e-9
        }
    }

    fn period_s(&self) -> f64 {
        if self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0 {
            1.0 / self.sample_rate_hz
        } else {
            1.0
        }
    }
}

impl PoissonChemical {
    /// Eq 8's rate and gradient → this model's Poisson mean and its gradient.
    #[inline]
    fn prediction(&self, rate: f64, gradient: [f64; 3], period: f64, floor: f64) -> Prediction {
        let mut out = Prediction::default();
        if rate.is_finite() && gradient.iter().all(|g| g.is_finite()) {
            out.mean[0] = rate * period + floor;
            out.gradient[0] = [gradient[0] * period, gradient[1] * period, gradient[2] * period];
        } else {
            out.mean[0] = floor;
        }
        out
    }
}

impl Likelihood for PoissonChemical {
    fn channel_count(&self) -> usize {
        1
    }

    fn predict(&self, position: [f64; 3], alpha: &SourceTerms) -> Prediction {
        let (rate, gradient) = self.plume.encounter_rate_and_gradient(position, alpha);
        self.prediction(rate, gradient, self.period_s(), self.floor())
    }

    fn predict_row(&self, positions: &[[f64; 3]], alpha: &SourceTerms, out: &mut [Prediction]) {
        let prepared = self.plume.prepare(alpha);
        let (period, floor) = (self.period_s(), self.floor());
        for (o, &p) in out.iter_mut().zip(positions) {
            let (rate, gradient) = prepared.rate_and_gradient(p);
            *o = self.prediction(rate, gradient, period, floor);
        }
    }

    fn column_terms(&self, columns: &Columns, alpha: &SourceTerms, row: &mut [f64]) {
        let k_cols = columns.positions.len();
        let floor = self.floor();
        let consistent = columns.x.len() == k_cols && columns.y.len() == k_cols && columns.z.len() == k_cols;
        // the kernel's ln needs μ ≥ floor to be a normal number
        if !consistent || row.len() < TERM_BLOCKS * k_cols || floor < f64::MIN_POSITIVE {
            default_column_terms(self, columns, alpha, row);
            return;
        }
        let prepared = self.plume.prepare(alpha);
        let row = &mut row[..TERM_BLOCKS * k_cols];
        chemical_kernel::run(&prepared, self.period_s(), floor, columns, row);
        // columns the kernel flagged (inside the sensor radius, non-finite values) go the
        // default way, through gas_model's clamp
        let db = term_block::DB * k_cols;
        for k in 0..k_cols {
            let check = row[db + k];
            row[db + k] = 1.0;
            if !(0.0..f64::INFINITY).contains(&check) {
                let (rate, gradient) = prepared.rate_and_gradient(columns.positions[k]);
                let pred = self.prediction(rate, gradient, self.period_s(), floor);
                write_column(self, pred.mean[0], pred.gradient[0], k, k_cols, row);
            }
        }
    }

    fn separable_terms(&self, mean: f64) -> SeparableTerms {
        let mu = mean.max(self.floor());
        let ln = mu.ln();
        SeparableTerms { a: mu * ln - mu, da: ln, b: mu, db: 1.0, f: mu, df: 1.0, g: ln, dg: 1.0 / mu }
    }

    fn premetric(&self, mean_i: f64, mean_j: f64) -> f64 {
        gas_model::poisson_kl(mean_i.max(self.floor()), mean_j.max(self.floor()))
    }

    fn premetric_gradient(&self, mean_i: f64, mean_j: f64, gi: [f64; 3], gj: [f64; 3]) -> [f64; 3] {
        // eq 20
        let (mi, mj) = (mean_i.max(self.floor()), mean_j.max(self.floor()));
        let (cj, ci) = (1.0 - mi / mj, (mi / mj).ln());
        [gj[0] * cj + gi[0] * ci, gj[1] * cj + gi[1] * ci, gj[2] * cj + gi[2] * ci]
    }
}

/// The chemical model's [`Likelihood::column_terms`] kernel: eq 8 with the prepared
/// per-cluster constants, the Poisson separable terms and the flush, in one branch-free loop
/// over the columns (auto-vectorized; an AVX2 copy is chosen at run time, which gives the same
/// bits as the SSE2 one because no operation is contracted or reordered).
mod chemical_kernel {
    use super::{term_block, Columns};
    use gas_model::fastmath;
    use gas_model::PreparedPlume;

    #[inline(always)]
    fn body(p: &PreparedPlume, period: f64, floor: f64, columns: &Columns, row: &mut [f64]) {
        let k_cols = columns.x.len();
        let (xs, ys, zs) = (&columns.x[..k_cols], &columns.y[..k_cols], &columns.z[..k_cols]);
        let (a, rest) = row.split_at_mut(k_cols);
        let (b, rest) = rest.split_at_mut(k_cols);
        let (f, rest) = rest.split_at_mut(k_cols);
        let (g, rest) = rest.split_at_mut(k_cols);
        let (da, rest) = rest.split_at_mut(k_cols);
        let (db, rest) = rest.split_at_mut(k_cols);
        let (df, rest) = rest.split_at_mut(k_cols);
        let (dg, rest) = rest.split_at_mut(k_cols);
        let (gx, rest) = rest.split_at_mut(k_cols);
        let (gy, gz) = rest.split_at_mut(k_cols);
        let gz = &mut gz[..k_cols];
        debug_assert_eq!(term_block::GRADIENT, 8);
        let (radius, q, inv_lambda, s, c, kk) =
            (p.sensor_radius_m, p.release_rate, 1.0 / p.plume_length_m, p.wind_sin, p.wind_cos, p.downwind_gain_per_m);
        let aq = radius * q;
        let flush = |v: f64| if v.abs() < 1e-200 { 0.0 } else { v };
        // two loops (eq 8 and its gradient, then the logarithmic terms): each has half the
        // dependency chain of one fused loop, so more iterations overlap (−20 % measured)
        for k in 0..k_cols {
            let dx = xs[k] - p.source_m[0];
            let dy = ys[k] - p.source_m[1];
            let dz = zs[k] - p.source_m[2];
            let r = (dx * dx + dy * dy + dz * dz).sqrt();
            let inv_r = 1.0 / r;
            let downwind = dx * c + dy * s;
            // eq 8: ẑ = a Q / r · exp(−r/λ + (v/2D)·downwind)
            let rate = aq * inv_r * fastmath::exp_unfused(downwind * kk - r * inv_lambda);
            let mu = rate * period + floor;
            let radial = -(inv_r + inv_lambda) * inv_r;
            let rp = rate * period;
            let (vx, vy, vz) = (rp * (radial * dx + kk * c), rp * (radial * dy + kk * s), rp * (radial * dz));
            b[k] = mu;
            f[k] = mu;
            // ≥ 0 and finite iff r ≥ a and every value is finite (completed below): the
            // caller's check
            db[k] = (vx + vy + vz) * 0.0 + (r - radius);
            df[k] = 1.0;
            gx[k] = flush(vx);
            gy[k] = flush(vy);
            gz[k] = flush(vz);
        }
        for k in 0..k_cols {
            let mu = b[k];
            let ln_mu = fastmath::ln_unfused(mu);
            let va = mu * ln_mu - mu;
            let vdg = 1.0 / mu;
            a[k] = va;
            g[k] = ln_mu;
            da[k] = ln_mu;
            dg[k] = vdg;
            db[k] += (va + vdg) * 0.0;
        }
    }

    gas_model::fma_dispatch!(avx2:
        /// Fills `row` (exactly TERM_BLOCKS·K long); the DB block holds the check value.
        pub(super) fn run via body_avx2 = body(p: &PreparedPlume, period: f64, floor: f64, columns: &Columns, row: &mut [f64])
    );
}

/// Softening length (m) of the range and bearing models: `r = sqrt(|δ|² + ε²)` so that both are
/// smooth (and finite) when the sensor is exactly on a cluster's source.
pub const GEOMETRY_SOFTENING_M: f64 = 1e-3;

fn gaussian_terms(mean: f64, sigma: f64) -> SeparableTerms {
    let inv = 1.0 / (sigma * sigma);
    SeparableTerms {
        a: 0.5 * mean * mean * inv,
        da: mean * inv,
        b: 0.5 * mean * mean * inv,
        db: mean * inv,
        f: mean * inv,
        df: inv,
        g: mean,
        dg: 1.0,
    }
}

fn gaussian_premetric_gradient(mi: f64, mj: f64, gi: [f64; 3], gj: [f64; 3], sigma: f64) -> [f64; 3] {
    // eq 21 (Σ the standard deviation)
    let c = (mi - mj) / (sigma * sigma);
    [(gi[0] - gj[0]) * c, (gi[1] - gj[1]) * c, (gi[2] - gj[2]) * c]
}

fn valid_sigma(sigma: f64, fallback: f64) -> f64 {
    if sigma.is_finite() && sigma > 0.0 {
        sigma
    } else {
        fallback
    }
}

/// A range sensor with Gaussian noise of constant σ: observes the distance to the source
/// position (x_s, y_s, z_s) (for Fig 4 (b)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianRange {
    /// Range noise standard deviation σ (m); 5 m: on the paper's 100 m area two particles tens of
    /// metres apart are distinguishable but not trivially so, which gives Fig 4's contrast.
    pub sigma_m: f64,
}

impl Default for GaussianRange {
    fn default() -> Self {
        Self { sigma_m: 5.0 }
    }
}

impl Likelihood for GaussianRange {
    fn channel_count(&self) -> usize {
        1
    }

    fn predict(&self, position: [f64; 3], alpha: &SourceTerms) -> Prediction {
        let d = [position[0] - alpha[0], position[1] - alpha[1], position[2] - alpha[2]];
        let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + GEOMETRY_SOFTENING_M * GEOMETRY_SOFTENING_M).sqrt();
        let mut out = Prediction::default();
        if r.is_finite() {
            out.mean[0] = r;
            out.gradient[0] = [d[0] / r, d[1] / r, d[2] / r];
        }
        out
    }

    fn separable_terms(&self, mean: f64) -> SeparableTerms {
        gaussian_terms(mean, valid_sigma(self.sigma_m, 5.0))
    }

    fn premetric(&self, mean_i: f64, mean_j: f64) -> f64 {
        let s = valid_sigma(self.sigma_m, 5.0);
        (mean_i - mean_j).powi(2) / (2.0 * s * s)
    }

    fn premetric_gradient(&self, mi: f64, mj: f64, gi: [f64; 3], gj: [f64; 3]) -> [f64; 3] {
        gaussian_premetric_gradient(mi, mj, gi, gj, valid_sigma(self.sigma_m, 5.0))
    }
}

/// A bearing sensor with Gaussian noise of constant σ (for Fig 4 (a)).
///
/// The bearing β from the sensor to the source in the horizontal plane is observed as the unit
/// vector (cos β, sin β), each component with noise σ: two channels, so the premetric is
/// `|u_i − u_j|²/2σ² = (1 − cos(β_i − β_j))/σ²`, which is `(β_i − β_j)²/2σ²` for small
/// differences and, unlike a raw angle, has no ±π wrap (it is smooth everywhere).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianBearing {
    /// Bearing noise standard deviation σ (rad); 0.2 rad (≈ 11°), a coarse bearing sensor, so
    /// that the MI field of Fig 4 (a) is not saturated everywhere.
    pub sigma_rad: f64,
}

impl Default for GaussianBearing {
    fn default() -> Self {
        Self { sigma_rad: 0.2 }
    }
}

impl Likelihood for GaussianBearing {
    fn channel_count(&self) -> usize {
        2
    }

    fn predict(&self, position: [f64; 3], alpha: &SourceTerms) -> Prediction {
        // u = (x_s − x)/ρ horizontally, ρ softened
        let dx = alpha[0] - position[0];
        let dy = alpha[1] - position[1];
        let rho2 = dx * dx + dy * dy + GEOMETRY_SOFTENING_M * GEOMETRY_SOFTENING_M;
        let rho = rho2.sqrt();
        let mut out = Prediction::default();
        if !rho.is_finite() {
            return out;
        }
        let (ux, uy) = (dx / rho, dy / rho);
        out.mean = [ux, uy];
        // ∂u/∂p where δ = x_s − p: ∂δ/∂p = −I, ∂u/∂δ = (I − u uᵀ_h)/ρ (softened: exact form below)
        // u_x = dx/ρ; ∂u_x/∂dx = (ρ² − dx²)/ρ³, ∂u_x/∂dy = −dx dy/ρ³
        let r3 = rho2 * rho;
        out.gradient[0] = [-(rho2 - dx * dx) / r3, dx * dy / r3, 0.0];
        out.gradient[1] = [dx * dy / r3, -(rho2 - dy * dy) / r3, 0.0];
        out
    }

    fn separable_terms(&self, mean: f64) -> SeparableTerms {
        gaussian_terms(mean, valid_sigma(self.sigma_rad, 0.2))
    }

    fn premetric(&self, mean_i: f64, mean_j: f64) -> f64 {
        let s = valid_sigma(self.sigma_rad, 0.2);
        (mean_i - mean_j).powi(2) / (2.0 * s * s)
    }

    fn premetric_gradient(&self, mi: f64, mj: f64, gi: [f64; 3], gj: [f64; 3]) -> [f64; 3] {
        gaussian_premetric_gradient(mi, mj, gi, gj, valid_sigma(self.sigma_rad, 0.2))
    }
}

/// The sensor models by name (config and tools).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SensorModel {
    /// Chemical sensor, Poisson likelihood (eq 15), Fig 4 (c).
    Chemical(PoissonChemical),
    /// Range sensor, Gaussian likelihood (eq 21), Fig 4 (b).
    Range(GaussianRange),
    /// Bearing sensor, Gaussian likelihood (eq 21), Fig 4 (a).
    Bearing(GaussianBearing),
}

impl Default for SensorModel {
    fn default() -> Self {
        SensorModel::Chemical(PoissonChemical::default())
    }
}

macro_rules! dispatch {
    ($self:ident, $m:ident => $e:expr) => {
        match $self {
            SensorModel::Chemical($m) => $e,
            SensorModel::Range($m) => $e,
            SensorModel::Bearing($m) => $e,
        }
    };
}

impl Likelihood for SensorModel {
    fn channel_count(&self) -> usize {
        dispatch!(self, m => m.channel_count())
    }
    fn predict(&self, position: [f64; 3], alpha: &SourceTerms) -> Prediction {
        dispatch!(self, m => m.predict(position, alpha))
    }
    fn predict_row(&self, positions: &[[f64; 3]], alpha: &SourceTerms, out: &mut [Prediction]) {
        dispatch!(self, m => m.predict_row(positions, alpha, out))
    }
    fn column_terms(&self, columns: &Columns, alpha: &SourceTerms, row: &mut [f64]) {
        dispatch!(self, m => m.column_terms(columns, alpha, row))
    }
    fn separable_terms(&self, mean: f64) -> SeparableTerms {
        dispatch!(self, m => m.separable_terms(mean))
    }
    fn premetric(&self, mean_i: f64, mean_j: f64) -> f64 {
        dispatch!(self, m => m.premetric(mean_i, mean_j))
    }
    fn premetric_gradient(&self, mi: f64, mj: f64, gi: [f64; 3], gj: [f64; 3]) -> [f64; 3] {
        dispatch!(self, m => m.premetric_gradient(mi, mj, gi, gj))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    const ALPHA: SourceTerms = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];

    fn check_separable<L: Likelihood>(l: &L, means: &[f64]) {
        for &mi in means {
            for &mj in means {
                let (ti, tj) = (l.separable_terms(mi), l.separable_terms(mj));
                let sep = ti.a + tj.b - ti.f * tj.g;
                assert_relative_eq!(sep, l.premetric(mi, mj), max_relative = 1e-9, epsilon = 1e-9);
                // d/dμ_i and d/dμ_j of the separable form vs the direct premetric gradient
                let g = l.premetric_gradient(mi, mj, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
                assert_relative_eq!(g[0], ti.da - ti.df * tj.g, max_relative = 1e-9, epsilon = 1e-9);
                assert_relative_eq!(g[1], tj.db - ti.f * tj.dg, max_relative = 1e-9, epsilon = 1e-9);
            }
        }
    }

    /// Source terms drawn over (a little beyond) the prior ranges of a 50 × 50 m search.
    fn random_source_terms(rng: &mut impl rand::Rng) -> SourceTerms {
        [
            rng.gen_range(0.0..50.0),
            rng.gen_range(0.0..50.0),
            rng.gen_range(1.0..4.0),
            rng.gen_range(0.0..1000.0),
            rng.gen_range(0.0..4.0),
            rng.gen_range(-7.0..7.0),
            rng.gen_range(0.0..2.0),
            rng.gen_range(0.0..5.0),
        ]
    }

    /// The prepared per-cluster plume gives bit-identical predictions to gas_model's
    /// per-position eq 8 (including the clamped case inside the sensor radius, the source
    /// itself, underflow far away and degenerate D, τ, Q).
    #[test]
    fn predict_row_is_bit_identical_to_predict() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let models = [
            SensorModel::Chemical(PoissonChemical::default()),
            SensorModel::Range(GaussianRange::default()),
            SensorModel::Bearing(GaussianBearing::default()),
        ];
        for case in 0..300 {
            let mut alpha = random_source_terms(&mut rng);
            if case % 10 == 0 {
                alpha[6] = 0.0; // D at the floor
                alpha[7] = -1.0; // τ below the floor
                alpha[3] = -5.0; // negative Q clamps to 0
            }
            let mut positions: Vec<[f64; 3]> =
                (0..40).map(|_| [rng.gen_range(-20.0..70.0), rng.gen_range(-20.0..70.0), rng.gen_range(0.0..5.0)]).collect();
            positions.push([alpha[0], alpha[1], alpha[2]]);
            positions.push([alpha[0] + 0.3, alpha[1] - 0.2, alpha[2] + 0.1]);
            positions.push([alpha[0] + 1e4, alpha[1], alpha[2]]);
            for model in &models {
                let mut row = vec![Prediction::default(); positions.len()];
                model.predict_row(&positions, &alpha, &mut row);
                for (p, got) in positions.iter().zip(&row) {
                    let want = model.predict(*p, &alpha);
                    let bits = |x: &Prediction| (x.mean.map(f64::to_bits), x.gradient.map(|g| g.map(f64::to_bits)));
                    assert_eq!(bits(got), bits(&want), "{model:?} {alpha:?} {p:?}");
                }
            }
        }
    }

    /// The vectorized chemical `column_terms` kernel against the default per-position path
    /// (gas_model's eq 8, libm exp/ln): every cached value to 1e−12 relative, including the
    /// clamped cases (on the source, inside the sensor radius, far away, degenerate D, τ, Q,
    /// huge Q, non-finite positions) that the kernel hands back to the default path.
    #[test]
    fn chemical_column_terms_equal_the_default_path() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let models = [PoissonChemical::default(), PoissonChemical { sample_rate_hz: 2.5, mean_floor: 1e-6, ..Default::default() }];
        let mut worst = 0.0f64;
        for case in 0..400 {
            let mut alpha = random_source_terms(&mut rng);
            match case % 10 {
                0 => {
                    alpha[6] = 0.0;
                    alpha[7] = -1.0;
                    alpha[3] = -5.0;
                }
                1 => alpha[3] = 1e300,
                _ => {}
            }
            let mut positions: Vec<[f64; 3]> =
                (0..37).map(|_| [rng.gen_range(-20.0..70.0), rng.gen_range(-20.0..70.0), rng.gen_range(0.0..5.0)]).collect();
            positions.push([alpha[0], alpha[1], alpha[2]]);
            positions.push([alpha[0] + 0.03, alpha[1] - 0.02, alpha[2] + 0.01]);
            positions.push([alpha[0] + 1e4, alpha[1], alpha[2]]);
            if case % 7 == 0 {
                positions.push([f64::MAX, 0.0, 1.0]);
                positions.push([f64::NAN, 0.0, 1.0]);
            }
            let k = positions.len();
            let coordinate = |axis: usize| positions.iter().map(|p| p[axis]).collect::<Vec<f64>>();
            let (x, y, z) = (coordinate(0), coordinate(1), coordinate(2));
            let columns = Columns { positions: &positions, x: &x, y: &y, z: &z };
            for model in &models {
                let mut fast = vec![f64::NAN; TERM_BLOCKS * k];
                let mut reference = vec![f64::NAN; TERM_BLOCKS * k];
                model.column_terms(&columns, &alpha, &mut fast);
                default_column_terms(model, &columns, &alpha, &mut reference);
                for q in 0..TERM_BLOCKS {
                    for c in 0..k {
                        let (got, want) = (fast[q * k + c], reference[q * k + c]);
                        assert!(got.is_finite(), "{q} {c} {got}");
                        if alpha[3] > 1e100 {
                            // Q = 1e300 checks robustness only: the kernel's exp is 0 below e^−708
                            // where libm's is subnormal, which 1e300 lifts to ~1e−19 counts
                            continue;
                        }
                        // a = μ ln μ − μ cancels near μ = e: compare it on the scale of its parts
                        // and ∂μ = (μ − floor)(−(1/r + 1/λ) δ/r + (v/2D) ŵ) cancels downwind: on the
                        // scale of its second term
                        let mean = reference[term_block::B * k + c];
                        let scale = match q {
                            term_block::A => mean * (1.0 + reference[term_block::G * k + c].abs()),
                            // ln μ near μ = 1 is ~0: its error is that of μ (relative ≤ |exponent|·ε
                            // from eq 8's exp), so compare it absolutely
                            term_block::G | term_block::DA => want.abs() + 1.0,
                            q if q >= term_block::GRADIENT => {
                                (0..3).map(|a| reference[(term_block::GRADIENT + a) * k + c].abs()).sum::<f64>()
                                    + (mean - model.mean_floor) * alpha[4] / (2.0 * alpha[6].max(gas_model::MIN_POSITIVE_TERM))
                            }
                            _ => want.abs(),
                        };
                        let err = (got - want).abs() / scale.max(1e-300);
                        worst = worst.max(err);
                        assert!(err <= 1e-12 || (got - want).abs() < 1e-199, "block {q} column {c} {:?}: {got} vs {want}", positions[c]);
                    }
                }
            }
        }
        assert!(worst > 0.0, "the kernel is expected to differ from libm in the last bits");
    }

    #[test]
    fn separable_forms_equal_the_direct_premetrics() {
        check_separable(&PoissonChemical::default(), &[1e-3, 0.5, 2.0, 40.0]);
        check_separable(&GaussianRange::default(), &[0.0, 3.0, 17.0]);
        check_separable(&GaussianBearing::default(), &[-1.0, 0.2, 0.9]);
    }

    #[test]
    fn premetric_is_zero_only_for_equal_means() {
        let p = PoissonChemical::default();
        assert_eq!(p.premetric(3.0, 3.0), 0.0);
        assert!(p.premetric(3.0, 3.5) > 0.0 && p.premetric(3.5, 3.0) > 0.0);
    }

    fn fd_check<L: Likelihood>(l: &L, p: [f64; 3]) {
        let pred = l.predict(p, &ALPHA);
        for c in 0..l.channel_count() {
            for axis in 0..3 {
                let h = 1e-6;
                let (mut a, mut b) = (p, p);
                a[axis] += h;
                b[axis] -= h;
                let fd = (l.predict(a, &ALPHA).mean[c] - l.predict(b, &ALPHA).mean[c]) / (2.0 * h);
                assert_relative_eq!(pred.gradient[c][axis], fd, max_relative = 1e-5, epsilon = 1e-9);
            }
        }
    }

    #[test]
    fn sensor_gradients_match_finite_differences() {
        for p in [[20.0, 10.0, 2.0], [31.0, 22.0, 3.0], [24.0, 23.0, 2.4]] {
            fd_check(&PoissonChemical::default(), p);
            fd_check(&GaussianRange::default(), p);
            fd_check(&GaussianBearing::default(), p);
        }
    }

    #[test]
    fn bearing_is_a_unit_vector_toward_the_source() {
        let pred = GaussianBearing::default().predict([25.0, 15.0, 0.0], &ALPHA);
        assert_relative_eq!(pred.mean[0], 0.0, epsilon = 1e-12);
        assert_relative_eq!(pred.mean[1], 1.0, epsilon = 1e-8);
    }

    #[test]
    fn chemical_mean_is_rate_over_sample_rate_plus_floor() {
        let l = PoissonChemical { sample_rate_hz: 2.0, ..Default::default() };
        let rate = l.plume.encounter_rate([25.0, 20.0, 2.5], &ALPHA);
        assert_relative_eq!(l.predict([25.0, 20.0, 2.5], &ALPHA).mean[0], rate / 2.0 + 1e-9, max_relative = 1e-12);
        // far upwind the plume underflows: the floor remains
        assert_eq!(l.predict([25.0, 1e6, 2.5], &ALPHA).mean[0], 1e-9);
    }
}
