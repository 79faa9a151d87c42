//! Per-sensor calibration: native reading → concentration.

use serde::{Deserialize, Serialize};

/// Why a reading could not be calibrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CalibrationError {
    /// The reading is NaN or infinite.
    #[error("non-finite reading")]
    NonFinite,
    /// The reading or the concentration is outside the configured range.
    #[error("reading out of range")]
    OutOfRange,
}

/// `concentration = gain · (raw − offset)^exponent`, with the power law applied to
/// `max(raw − offset, 0)` when `exponent ≠ 1` (a MOX sensor's Rs/R0 law, He et al. 2019); with
/// `exponent = 1` it is linear and noise below the offset stays signed.
///
/// # Physical range
///
/// A reading is accepted when `raw_min ≤ raw ≤ raw_max` and its concentration lies in
/// `[min_concentration, max_concentration]`; anything else is a sensor fault and the sample is
/// **rejected** (counted `out_of_range`): a value far outside what the sensor can read says
/// nothing about the gas. Concentration itself cannot be negative, so `min_concentration` is a
/// small negative tolerance for noise around clean air (a few noise standard deviations), not a
/// physical value. What sensor ingest publishes is then **clamped** at zero (counted
/// `clamped_to_zero`): a value slightly below zero, from reading noise or from the lag
/// compensation's undershoot after a fall, is zero concentration, which is what the estimator
/// needs (its eq 12 count of a negative value is zero anyway, and a value ≤ −1 it would reject).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Calibration {
    /// Smallest plausible native reading (native unit); below it the sensor is broken.
    pub raw_min: f64,
    /// Largest plausible native reading (native unit).
    pub raw_max: f64,
    /// Native reading in clean air (native unit).
    pub offset: f64,
    /// Concentration per native unit (after the power law).
    pub gain: f64,
    /// Power-law exponent (1 = linear).
    pub exponent: f64,
    /// Smallest accepted concentration (calibrated unit, ≤ 0): the noise tolerance below clean
    /// air; below it the sample is rejected as a fault.
    pub min_concentration: f64,
    /// Largest plausible concentration (calibrated unit); above it the sample is rejected.
    pub max_concentration: f64,
}

impl Default for Calibration {
    /// Identity: the simulator publishes readings already in concentration units (encounters
    /// per sample). The native range is a wide sanity bound (±10^6); the concentration range is
    /// [−1, 10^6]: −1 is 20 noise standard deviations of the simulated MOX (0.05) and 50 of the
    /// MPS (0.02) below clean air, and the estimator itself rejects values ≤ −1. Set all of them
    /// per sensor from its data sheet.
    fn default() -> Self {
        Self { raw_min: -1e6, raw_max: 1e6, offset: 0.0, gain: 1.0, exponent: 1.0, min_concentration: -1.0, max_concentration: 1e6 }
    }
}

impl Calibration {
    /// Calibrate one reading.
    pub fn apply(&self, raw: f64) -> Result<f64, CalibrationError> {
        if !raw.is_finite() {
            return Err(CalibrationError::NonFinite);
        }
        // written so that a NaN bound also rejects
        if !(raw >= self.raw_min && raw <= self.raw_max) {
            return Err(CalibrationError::OutOfRange);
        }
        let shifted = raw - self.offset;
        let value = if self.exponent == 1.0 { self.gain * shifted } else { self.gain * shifted.max(0.0).powf(self.exponent) };
        if !value.is_finite() {
            return Err(CalibrationError::NonFinite);
        }
        if !(value >= self.min_concentration && value <= self.max_concentration) {
            return Err(CalibrationError::OutOfRange);
        }
        Ok(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_and_power() {
        // below the offset the linear law stays signed, within the noise tolerance
        let lin = Calibration { offset: 0.5, gain: 4.0, min_concentration: -3.0, ..Calibration::default() };
        assert_eq!(lin.apply(1.0), Ok(2.0));
        assert_eq!(lin.apply(0.0), Ok(-2.0));
        let pow = Calibration { offset: 1.0, gain: 2.0, exponent: 2.0, ..Calibration::default() };
        assert_eq!(pow.apply(4.0), Ok(18.0));
        assert_eq!(pow.apply(0.0), Ok(0.0));
        assert_eq!(lin.apply(f64::NAN), Err(CalibrationError::NonFinite));
        assert_eq!(lin.apply(2e6), Err(CalibrationError::OutOfRange));
        let tight = Calibration { max_concentration: 1.0, ..lin };
        assert_eq!(tight.apply(1.0), Err(CalibrationError::OutOfRange));
    }

    #[test]
    fn a_concentration_below_the_noise_tolerance_is_out_of_range() {
        let identity = Calibration::default();
        assert_eq!(identity.apply(-0.2), Ok(-0.2));
        assert_eq!(identity.apply(-5.0), Err(CalibrationError::OutOfRange));
        let strict = Calibration { min_concentration: 0.0, ..identity };
        assert_eq!(strict.apply(-0.2), Err(CalibrationError::OutOfRange));
    }
}
