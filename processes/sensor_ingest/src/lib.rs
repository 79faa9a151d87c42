//! Sensor ingest stage: serial gas-sensor drivers, calibration, MOX warm-up, hysteresis
//! compensation (eq 10 inverted) and the robot position at each sample.
//!
//! * [`protocol`]: the documented serial line format and its total decoder.
//! * [`driver`]: the port state machine (silence, port loss and return) and sensor clock mapping.
//! * [`serial`]: the thin serialport adapter.
//! * [`calibration`], [`compensation`], [`pose`]: the signal path.
//! * [`SensorIngest`]: the algorithm, pure, time injected: lines or simulator samples in,
//!   [`Measurement`]s out.
//! * [`stage`]: the runtime adapter ([`stage::SensorIngestStage`]): `RawSensorSample` (or the
//!   serial ports) and `VehicleState` in, `ipc_types::Measurement` out.
//!
//! # Calibration in simulation
//!
//! The simulator (`sim::sensors`) produces the native reading as
//! `raw = reading / calibration_gain + calibration_offset`; [`calibration::Calibration`] computes
//! `gain · (raw − offset)` (exponent 1), its exact inverse when both use the same gain and offset.
//! Both default to gain 1, offset 0, so in simulation the calibrated value *is* the simulator's
//! reading, e.g. the rate plume's encounter count per sample window, which the estimator
//! evaluates as Poisson(⌈z⌉; ẑ/f_s): any other calibration would change what it sees.
#![warn(missing_docs)]

pub mod bench;
pub mod calibration;
pub mod compensation;
pub mod driver;
mod ingest;
pub mod pose;
pub mod protocol;
pub mod serial;
pub mod stage;

pub use ingest::{IngestCounters, Measurement, SampleRejected, SensorIngest};

use calibration::Calibration;
use driver::DriverConfig;
use gas_model::SensorLag;
use serde::{Deserialize, Serialize};

/// The two gas sensors of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum SensorKind {
    /// Metal-oxide sensor: slow, hysteretic, needs a warm-up.
    Mox,
    /// NevadaNano MEMS Molecular Property Spectrometer: one reading every 2 s.
    Mps,
}

impl SensorKind {
    /// Wire code (radio format).
    pub fn code(self) -> u8 {
        match self {
            SensorKind::Mox => 0,
            SensorKind::Mps => 1,
        }
    }

    /// From a wire code.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(SensorKind::Mox),
            1 => Some(SensorKind::Mps),
            _ => None,
        }
    }

    /// All kinds, in channel order.
    pub const ALL: [SensorKind; 2] = [SensorKind::Mox, SensorKind::Mps];
}

impl From<SensorKind> for ipc_types::SensorKind {
    fn from(kind: SensorKind) -> Self {
        match kind {
            SensorKind::Mox => ipc_types::SensorKind::Mox,
            SensorKind::Mps => ipc_types::SensorKind::Mps,
        }
    }
}

impl From<ipc_types::SensorKind> for SensorKind {
    fn from(kind: ipc_types::SensorKind) -> Self {
        match kind {
            ipc_types::SensorKind::Mox => SensorKind::Mox,
            ipc_types::SensorKind::Mps => SensorKind::Mps,
        }
    }
}

/// Where the raw samples come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// `RawSensorSample`s published by the simulator on `RawSensorTopic` (always used in
    /// lockstep).
    Simulator,
    /// The sensors' serial ports (`mox.serial_port`, `mps.serial_port`), owned by the stage.
    Serial,
}

/// One sensor's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Whether this sensor is fitted.
    pub enabled: bool,
    /// Id the sensor puts in its lines (0–255).
    pub sensor_id: u8,
    /// Serial device path (empty in simulation).
    pub serial_port: String,
    /// Serial baud rate (bit/s).
    pub baud_rate: u32,
    /// Published rate f_s (Hz); faster sensor output is decimated, the filter sees every sample.
    pub sample_rate_hz: f64,
    /// Warm-up after power-up (s) during which nothing is published.
    pub warm_up_s: f64,
    /// Native reading → concentration, and the sensor's physical range: a reading outside it is
    /// a fault and rejected; a published concentration below zero (noise, compensation
    /// undershoot) is clamped to zero ([`Calibration`], "Physical range").
    pub calibration: Calibration,
    /// Rise / recovery time constants of eq 10 (s).
    pub lag: SensorLag,
    /// Time constant T of the two low-pass stages of the compensator (s); cut-off 1/(2πT).
    pub filter_time_constant_s: f64,
    /// A gap between samples longer than this (s) restarts the compensator.
    pub max_gap_s: f64,
    /// ε switches only when the filtered derivative leaves ±this band (unit/s); 0 = the literal
    /// sign switch of eq 10.
    pub switch_deadband_per_s: f64,
}

impl SensorConfig {
    /// MOX defaults.
    pub fn mox() -> Self {
        Self {
            enabled: true,
            sensor_id: 1,
            serial_port: String::new(),
            // 9600 bit/s: ~30-byte lines at 2 Hz use 6 % of it; the common default of these boards
            baud_rate: 9600,
            // the paper samples the MOX at 2 Hz
            sample_rate_hz: 2.0,
            // the paper's 5-minute warm-up
            warm_up_s: 300.0,
            calibration: Calibration::default(),
            // Not published in the paper (MOX constants "can reach up to 60 s"): 10 s rise and
            // 30 s recovery are placeholders to be replaced by a bench step test of the sensor.
            lag: SensorLag { rise_time_constant_s: 10.0, recovery_time_constant_s: 30.0 },
            // T = 1.5 s (f_c = 0.106 Hz): a step is within 10 % after ≤ 7 s (theory 3.89 T =
            // 5.8 s; raw: 23 s), white reading noise comes out ×3.6 in std (tests/compensation.rs).
            filter_time_constant_s: 1.5,
            // 4 missed samples at 2 Hz: beyond that the derivative across the gap is meaningless
            max_gap_s: 2.0,
            // 0: the literal eq 10 switch. Set it ~2× the derivative noise once the sensor's noise
            // is known (the tests show the bias it removes).
            switch_deadband_per_s: 0.0,
        }
    }

    /// MPS defaults.
    pub fn mps() -> Self {
        Self {
            enabled: true,
            sensor_id: 2,
            serial_port: String::new(),
            baud_rate: 9600,
            // one reading every 2 s (paper)
            sample_rate_hz: 0.5,
            // the MPS needs no warm-up in the paper
            warm_up_s: 0.0,
            calibration: Calibration::default(),
            // "response time of 2 s" read as a 90 % time: ε = 2 / ln 10 = 0.87 s both ways
            lag: SensorLag { rise_time_constant_s: 0.87, recovery_time_constant_s: 0.87 },
            // T = 0.5 s: smaller than the 2 s sample interval, so it adds little lag; the sensor
            // has nearly settled between samples anyway (e^{-2/0.87} = 0.10 left)
            filter_time_constant_s: 0.5,
            // two missed readings
            max_gap_s: 6.5,
            // ε_rise = ε_rec: the switch does nothing
            switch_deadband_per_s: 0.0,
        }
    }
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self::mox()
    }
}

/// Sensor ingest configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Sample source: `"simulator"` (default: the simulator's `RawSensorTopic`) or `"serial"`
    /// (the device paths and baud rates of the sensors below). Lockstep runs force the simulator.
    pub source: Source,
    /// How often the serial ports are polled (s) when `source = "serial"`, besides waking on
    /// their descriptors (a reopened port's new one included). 0.05 s: 10 polls per MOX sample
    /// at 2 Hz, so a line waits ≤ 50 ms even while a port is closed and retried, at negligible
    /// CPU.
    pub serial_poll_interval_s: f64,
    /// The MOX sensor.
    pub mox: SensorConfig,
    /// The MPS sensor. Keys missing from a `[mps]` table take the MPS preset
    /// ([`SensorConfig::mps`]), not the MOX one that `SensorConfig::default()` is.
    #[serde(deserialize_with = "mps_over_preset")]
    pub mps: SensorConfig,
    /// Serial driver timing (both sensors).
    pub driver: DriverConfig,
    /// Vehicle states kept for interpolation. 256 states = 5 s at the controller's 50 Hz, more
    /// than the worst serial + filter latency of a sample (~1 s).
    pub pose_history_capacity: usize,
    /// Longest extrapolation past the newest vehicle state (s). 0.2 s = 10 missed states at
    /// 50 Hz; at 5 m/s that is ≤ 1 m of error if the velocity changes.
    pub max_pose_extrapolation_s: f64,
    /// Relative drift allowed between a sensor clock and the mission clock. 100 ppm covers a
    /// cheap crystal (±50 ppm) with margin.
    pub sensor_clock_drift: f64,
    /// A sample whose mapped stamp is older than its receipt by more than this (s) resets the
    /// clock mapping. 1 s: serial latency is ~10 ms, a larger lag means the mapping is wrong.
    pub max_sensor_latency_s: f64,
}

/// Deserializes `[mps]` over the MPS preset: each key given replaces the preset's value whole
/// (a nested table such as `calibration` is taken as written, with its own defaults), the others
/// keep the preset's.
fn mps_over_preset<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<SensorConfig, D::Error> {
    use serde::de::Error as _;
    let given = toml::Table::deserialize(deserializer)?;
    let mut merged = toml::Table::try_from(SensorConfig::mps()).map_err(D::Error::custom)?;
    merged.extend(given);
    merged.try_into().map_err(D::Error::custom)
}

impl Default for Config {
    fn default() -> Self {
        Self {
            source: Source::Simulator,
            serial_poll_interval_s: 0.05,
            mox: SensorConfig::mox(),
            mps: SensorConfig::mps(),
            driver: DriverConfig::default(),
            pose_history_capacity: 256,
            max_pose_extrapolation_s: 0.2,
            sensor_clock_drift: 1e-4,
            max_sensor_latency_s: 1.0,
        }
    }
}

impl Config {
    /// The settings of one sensor.
    pub fn sensor(&self, kind: SensorKind) -> &SensorConfig {
        match kind {
            SensorKind::Mox => &self.mox,
            SensorKind::Mps => &self.mps,
        }
    }
}

/// A configuration value that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A field is out of its valid range.
    #[error("invalid config field {field}: {reason}")]
    Invalid {
        /// Field path.
        field: String,
        /// What is wrong.
        reason: &'static str,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partial_mps_table_keeps_the_mps_preset_for_what_it_omits() {
        let config: Config = toml::from_str("[mps]\nserial_port = \"/dev/ttyUSB1\"\n").unwrap();
        let expected = SensorConfig { serial_port: "/dev/ttyUSB1".into(), ..SensorConfig::mps() };
        assert_eq!(config.mps, expected);
        assert_ne!(config.mps.sample_rate_hz, SensorConfig::mox().sample_rate_hz);
        assert_eq!(config.mox, SensorConfig::mox());
        // unknown keys are still refused, naming the key
        let error = toml::from_str::<Config>("[mps]\nsample_rate = 1.0\n").unwrap_err().to_string();
        assert!(error.contains("sample_rate"), "{error}");
        // a whole table round-trips
        let text = toml::to_string(&Config::default()).unwrap();
        assert_eq!(toml::from_str::<Config>(&text).unwrap(), Config::default());
    }
}
