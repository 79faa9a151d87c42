//! Hysteresis compensation: the inverse of the eq 10 sensor lag.
//!
//! The sensor is the unity-gain first-order lag of eq 10 (see `gas_model::SensorLag`):
//! `ε ż + z = u`, with `ε = ε_rise` while the reading rises and `ε_rec` while it falls. Since
//! `ż = (u − z)/ε`, "input above the reading" (eq 11's switch) is the same as `ż > 0`, so the
//! inverse is `u = z + ε(sign ż) · ż`, switched on the sign of the derivative.
//!
//! # Filter
//!
//! Differentiating a noisy reading directly multiplies the noise by ~ε/Δ (120× for a MOX sensor
//! with ε = 60 s at 2 Hz). The reading is therefore passed through two cascaded first-order
//! low-pass stages with one time constant `T` (cut-off `f_c = 1/(2πT)`):
//!
//! ```text
//! z1 = z / (1 + T s)          z2 = z1 / (1 + T s)          ż ≈ d = (z1 − z2) / T = s z / (1 + T s)²
//! û  = z2 + ε(sign d) · d     =  (1 + ε s) / (1 + T s)² · z
//! ```
//!
//! With the sensor's `z = u / (1 + ε s)` this gives `û = u / (1 + T s)²`: the compensated value is
//! the true concentration seen through a critically damped second-order low-pass. A step is
//! reached within 10 % after 3.89 T (independently of ε), where the raw reading needs 2.30 ε.
//! High-frequency noise is multiplied by at most ~ε/T at f_c and rolls off at −20 dB/decade above.
//!
//! Each stage is discretized ramp-invariantly (exact for a reading that is linear between
//! samples) with the actual interval Δ of each sample, so irregular and dropped samples are fine.
//! A gap longer than `max_gap` (or a stamp that does not advance) restarts the filter at the
//! reading: there is no derivative across a gap.

use gas_model::SensorLag;

/// One first-order low-pass stage `x' = (y − x)/T`, ramp-invariant.
fn ramp_invariant_step(x: f64, y_previous: f64, y: f64, dt_s: f64, time_constant_s: f64) -> f64 {
    if time_constant_s <= 0.0 {
        return y;
    }
    let a = (-dt_s / time_constant_s).exp();
    let slope = (y - y_previous) / dt_s;
    y + (x - y_previous) * a - slope * time_constant_s * (1.0 - a)
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct FilterState {
    stamp_ns: u64,
    reading: f64,
    z1: f64,
    z2: f64,
}

/// Why a sample did not advance the filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CompensationError {
    /// The reading is NaN or infinite.
    #[error("non-finite reading")]
    NonFinite,
    /// The stamp is not after the previous sample's.
    #[error("sample not newer than the previous one")]
    OutOfOrder,
}

/// The compensated reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Compensated {
    /// Estimate of the concentration the sensor lags behind.
    pub value: f64,
    /// Filtered derivative of the reading (unit/s).
    pub derivative_per_s: f64,
    /// The filter restarted with this sample (first sample, or after a gap).
    pub restarted: bool,
}

/// Inverse of the eq 10 lag with a noise-robust derivative (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HysteresisCompensator {
    lag: SensorLag,
    filter_time_constant_s: f64,
    max_gap_ns: u64,
    deadband_per_s: f64,
    rising: bool,
    state: Option<FilterState>,
}

impl HysteresisCompensator {
    /// A compensator for `lag` with low-pass time constant `filter_time_constant_s` (cut-off
    /// `1/(2π T)` Hz) that restarts after gaps longer than `max_gap_s`.
    pub fn new(lag: SensorLag, filter_time_constant_s: f64, max_gap_s: f64) -> Self {
        let max_gap_ns = if max_gap_s.is_finite() && max_gap_s > 0.0 { (max_gap_s * 1e9) as u64 } else { 0 };
        Self { lag, filter_time_constant_s: filter_time_constant_s.max(0.0), max_gap_ns, deadband_per_s: 0.0, rising: false, state: None }
    }

    /// Switch ε only when the filtered derivative leaves `±deadband_per_s` (unit/s); inside the
    /// band the previous ε is kept. With a pure sign switch (band 0, the literal eq 10) noise
    /// around a constant reading flips ε at random and biases the output by
    /// `−(ε_rec − ε_rise)·E|d|/2`; a band a little above the derivative's noise removes that.
    pub fn with_switch_deadband(mut self, deadband_per_s: f64) -> Self {
        self.deadband_per_s = if deadband_per_s.is_finite() { deadband_per_s.max(0.0) } else { 0.0 };
        self
    }

    /// Forget the history (sensor restarted).
    pub fn reset(&mut self) {
        self.state = None;
        self.rising = false;
    }

    /// Feed one reading stamped `stamp_ns`.
    pub fn update(&mut self, stamp_ns: u64, reading: f64) -> Result<Compensated, CompensationError> {
        if !reading.is_finite() {
            return Err(CompensationError::NonFinite);
        }
        let restart = |s: &mut Self| {
            s.state = Some(FilterState { stamp_ns, reading, z1: reading, z2: reading });
            Ok(Compensated { value: reading, derivative_per_s: 0.0, restarted: true })
        };
        let Some(previous) = self.state else {
            return restart(self);
        };
        if stamp_ns <= previous.stamp_ns {
            return Err(CompensationError::OutOfOrder);
        }
        let gap_ns = stamp_ns - previous.stamp_ns;
        if gap_ns > self.max_gap_ns {
            return restart(self);
        }
        let dt_s = gap_ns as f64 * 1e-9;
        let t = self.filter_time_constant_s;
        let z1 = ramp_invariant_step(previous.z1, previous.reading, reading, dt_s, t);
        let z2 = ramp_invariant_step(previous.z2, previous.z1, z1, dt_s, t);
        let derivative = if t > 0.0 { (z1 - z2) / t } else { (reading - previous.reading) / dt_s };
        if derivative > self.deadband_per_s {
            self.rising = true;
        } else if derivative < -self.deadband_per_s || (self.deadband_per_s == 0.0 && derivative <= 0.0) {
            // eq 10: ε_rec when ż ≤ 0
            self.rising = false;
        }
        let epsilon = if self.rising { self.lag.rise_time_constant_s } else { self.lag.recovery_time_constant_s };
        let value = z2 + epsilon.max(0.0) * derivative;
        if !value.is_finite() {
            // only reachable with absurd configs; never let a NaN out
            return restart(self);
        }
        self.state = Some(FilterState { stamp_ns, reading, z1, z2 });
        Ok(Compensated { value, derivative_per_s: derivative, restarted: false })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ramp_invariant_stage_is_exact_for_a_ramp() {
        // x' = (y − x)/T with y = t from x(0) = 0: x = t − T(1 − e^{−t/T})
        let t_c = 0.7;
        let mut x = 0.0;
        let mut y_prev = 0.0;
        let mut t = 0.0;
        for dt in [0.1, 0.5, 0.03, 2.0, 0.25] {
            t += dt;
            x = ramp_invariant_step(x, y_prev, t, dt, t_c);
            y_prev = t;
            assert_relative_eq!(x, t - t_c * (1.0 - (-t / t_c).exp()), max_relative = 1e-12);
        }
    }

    #[test]
    fn steady_ramp_is_recovered_with_a_two_time_constant_delay() {
        // sensor driven by u = r t long enough that transients died: z = r (t − ε)
        let lag = SensorLag { rise_time_constant_s: 8.0, recovery_time_constant_s: 20.0 };
        let mut c = HysteresisCompensator::new(lag, 1.0, 10.0);
        let r = 0.3;
        let mut out = None;
        for k in 0..400 {
            let t = k as f64 * 0.5;
            out = Some(c.update((t * 1e9) as u64, r * (t - 8.0)).unwrap());
        }
        let t_end = 399.0 * 0.5;
        let o = out.unwrap();
        assert_relative_eq!(o.derivative_per_s, r, max_relative = 1e-9);
        assert_relative_eq!(o.value, r * (t_end - 2.0), max_relative = 1e-9);
    }

    #[test]
    fn out_of_order_and_gaps() {
        let lag = SensorLag { rise_time_constant_s: 1.0, recovery_time_constant_s: 1.0 };
        let mut c = HysteresisCompensator::new(lag, 1.0, 5.0);
        assert!(c.update(1_000, 1.0).unwrap().restarted);
        assert_eq!(c.update(1_000, 1.0), Err(CompensationError::OutOfOrder));
        assert_eq!(c.update(2_000, f64::NAN), Err(CompensationError::NonFinite));
        assert!(!c.update(500_001_000, 1.0).unwrap().restarted);
        assert!(c.update(10_000_000_000, 3.0).unwrap().restarted);
    }
}
