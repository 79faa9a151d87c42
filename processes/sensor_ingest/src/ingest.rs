//! The sensor ingest algorithm (pure; time injected): samples in, measurements out.

use crate::compensation::{CompensationError, HysteresisCompensator};
use crate::driver::SensorClock;
use crate::pose::{PoseHistory, PushError, VehicleSample};
use crate::protocol::{SensorLine, STATUS_FAULT};
use crate::{calibration::CalibrationError, Config, ConfigError, SensorConfig, SensorKind};
use serde::{Deserialize, Serialize};

/// A published measurement (maps onto `ipc_types::Measurement`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// When the sensor sampled (mission ns).
    pub stamp_ns: u64,
    /// Which sensor.
    pub sensor_kind: SensorKind,
    /// Its published rate f_s (Hz).
    pub sample_rate_hz: f64,
    /// Concentration compensated for the eq 10 lag (calibrated unit), in
    /// `[0, max_concentration]`: a compensated value below zero is clamped to zero (see
    /// [`crate::calibration::Calibration`], "Physical range").
    pub concentration: f64,
    /// Calibrated concentration before compensation (what the sensor reads), clamped at zero
    /// in the same way.
    pub concentration_uncompensated: f64,
    /// Native reading before calibration.
    pub raw_reading: f64,
    /// Robot position at `stamp_ns` (ENU, m).
    pub position_m: [f64; 3],
}

/// Why a sample was not published.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SampleRejected {
    /// The line's sensor id matches no enabled sensor.
    #[error("unknown sensor id")]
    UnknownSensor,
    /// The sensor flagged a fault.
    #[error("sensor reports a fault")]
    SensorFault,
    /// Reading or concentration outside the configured range.
    #[error("out of range")]
    OutOfRange,
    /// NaN or infinite.
    #[error("non-finite")]
    NonFinite,
    /// Not newer than the previous sample of this sensor.
    #[error("out of order")]
    OutOfOrder,
    /// The sensor is still warming up (the filter was fed).
    #[error("warming up")]
    WarmingUp,
    /// Between two published samples (decimated to f_s; the filter was fed).
    #[error("decimated")]
    Decimated,
    /// No robot position at the stamp.
    #[error("no position at the sample stamp")]
    NoPosition,
}

/// Stage counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct IngestCounters {
    /// Measurements published.
    pub published: u64,
    /// Samples with an unknown sensor id.
    pub unknown_sensor: u64,
    /// Samples flagged faulty by the sensor.
    pub sensor_fault: u64,
    /// Samples rejected outside the calibration's physical range (a sensor fault), or whose
    /// compensated value exceeds `max_concentration`.
    pub out_of_range: u64,
    /// Published samples whose compensated or uncompensated concentration was below zero and
    /// was clamped to zero.
    pub clamped_to_zero: u64,
    /// Non-finite samples.
    pub non_finite: u64,
    /// Samples out of order.
    pub out_of_order: u64,
    /// Samples withheld during warm-up.
    pub warming_up: u64,
    /// Samples decimated.
    pub decimated: u64,
    /// Samples without a position.
    pub no_position: u64,
    /// Vehicle states rejected (non-finite or out of order).
    pub vehicle_states_rejected: u64,
    /// Sensor restarts detected (clock ran backwards): warm-up restarts.
    pub sensor_restarts: u64,
    /// Compensator restarts after gaps.
    pub compensator_restarts: u64,
}

#[derive(Debug, Clone)]
struct Channel {
    kind: SensorKind,
    config: SensorConfig,
    compensator: HysteresisCompensator,
    clock: SensorClock,
    /// End of the warm-up (mission ns), set by the first sample after a (re)start.
    warm_until_ns: Option<u64>,
    next_due_ns: Option<u64>,
    last_stamp_ns: Option<u64>,
    /// Sensor uptime of the last stamped sample (restart detection).
    last_uptime_ns: Option<u64>,
}

impl Channel {
    fn restart(&mut self) {
        self.last_uptime_ns = None;
        self.compensator.reset();
        self.warm_until_ns = None;
        self.next_due_ns = None;
        self.last_stamp_ns = None;
    }
}

/// The sensor ingest stage (pure; time injected).
#[derive(Debug, Clone)]
pub struct SensorIngest {
    channels: Vec<Channel>,
    poses: PoseHistory,
    counters: IngestCounters,
}

fn check_positive(field: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::Invalid { field: field.to_string(), reason: "must be finite and > 0" })
    }
}

fn check_non_negative(field: &str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::Invalid { field: field.to_string(), reason: "must be finite and ≥ 0" })
    }
}

impl SensorIngest {
    /// A stage for `config` (validated).
    pub fn new(config: &Config) -> Result<Self, ConfigError> {
        let mut channels = Vec::new();
        for kind in SensorKind::ALL {
            let c = config.sensor(kind);
            if !c.enabled {
                continue;
            }
            let name = format!("{kind:?}").to_lowercase();
            check_positive(&format!("{name}.sample_rate_hz"), c.sample_rate_hz)?;
            check_non_negative(&format!("{name}.warm_up_s"), c.warm_up_s)?;
            check_non_negative(&format!("{name}.lag.rise_time_constant_s"), c.lag.rise_time_constant_s)?;
            check_non_negative(&format!("{name}.lag.recovery_time_constant_s"), c.lag.recovery_time_constant_s)?;
            check_non_negative(&format!("{name}.filter_time_constant_s"), c.filter_time_constant_s)?;
            check_positive(&format!("{name}.max_gap_s"), c.max_gap_s)?;
            if channels.iter().any(|ch: &Channel| ch.config.sensor_id == c.sensor_id) {
                return Err(ConfigError::Invalid { field: format!("{name}.sensor_id"), reason: "two sensors share an id" });
            }
            channels.push(Channel {
                kind,
                config: c.clone(),
                compensator: HysteresisCompensator::new(c.lag, c.filter_time_constant_s, c.max_gap_s)
                    .with_switch_deadband(c.switch_deadband_per_s),
                clock: SensorClock::new(config.sensor_clock_drift, (config.max_sensor_latency_s.max(0.0) * 1e9) as u64),
                warm_until_ns: None,
                next_due_ns: None,
                last_stamp_ns: None,
                last_uptime_ns: None,
            });
        }
        check_non_negative("max_pose_extrapolation_s", config.max_pose_extrapolation_s)?;
        Ok(Self {
            channels,
            poses: PoseHistory::new(config.pose_history_capacity, config.max_pose_extrapolation_s),
            counters: IngestCounters::default(),
        })
    }

    /// Counters so far.
    pub fn counters(&self) -> IngestCounters {
        self.counters
    }

    /// Store the robot's state (from `VehicleState`).
    pub fn push_vehicle_state(&mut self, stamp_ns: u64, position_m: [f64; 3], velocity_m_s: [f64; 3]) -> Result<(), PushError> {
        let r = self.poses.push(VehicleSample { stamp_ns, position_m, velocity_m_s });
        if r.is_err() {
            self.counters.vehicle_states_rejected += 1;
        }
        r
    }

    /// The port of a sensor was reopened: forget the clock mapping (the sensor may have been
    /// power-cycled; a restart is then detected from its clock).
    pub fn on_port_reopened(&mut self, kind: SensorKind) {
        if let Some(ch) = self.channels.iter_mut().find(|c| c.kind == kind) {
            ch.clock.reset();
        }
    }

    /// A decoded serial line received at `host_now_ns`.
    pub fn on_line(&mut self, line: &SensorLine, host_now_ns: u64) -> Result<Measurement, SampleRejected> {
        let Some(index) = self.channels.iter().position(|c| c.config.sensor_id == line.sensor_id) else {
            self.counters.unknown_sensor += 1;
            return Err(SampleRejected::UnknownSensor);
        };
        if line.status & STATUS_FAULT != 0 {
            self.counters.sensor_fault += 1;
            return Err(SampleRejected::SensorFault);
        }
        let channel = &mut self.channels[index];
        let (stamp_ns, restarted) = channel.clock.map(line.sensor_clock_ms, host_now_ns);
        if restarted {
            tracing::warn!(kind = ?channel.kind, "sensor restarted: warm-up begins again");
            self.counters.sensor_restarts += 1;
            channel.restart();
        }
        if channel.warm_until_ns.is_none() {
            // the sensor clock counts from its power-up: only the rest of the warm-up is left
            let uptime_ns = line.sensor_clock_ms.saturating_mul(1_000_000);
            let warm_up_ns = (channel.config.warm_up_s * 1e9) as u64;
            channel.warm_until_ns = Some(stamp_ns.saturating_add(warm_up_ns.saturating_sub(uptime_ns)));
        }
        self.process(index, stamp_ns, line.raw_value)
    }

    /// A raw sample already stamped in mission time (the simulator's `RawSensorSample`, or a
    /// recording), with the sensor's own uptime at the sample (`sensor_clock_ns`: ns since it
    /// powered up) and its status word. The warm-up is what is left of it at the first sample
    /// (a simulated sensor powered up long before the epoch publishes at once); an uptime that
    /// runs backwards is a sensor restart (warm-up again), as for serial lines.
    pub fn on_stamped_sample(
        &mut self,
        kind: SensorKind,
        stamp_ns: u64,
        sensor_clock_ns: u64,
        raw_reading: f64,
        status: u32,
    ) -> Result<Measurement, SampleRejected> {
        let Some(index) = self.channels.iter().position(|c| c.kind == kind) else {
            self.counters.unknown_sensor += 1;
            return Err(SampleRejected::UnknownSensor);
        };
        if status & u32::from(STATUS_FAULT) != 0 {
            self.counters.sensor_fault += 1;
            return Err(SampleRejected::SensorFault);
        }
        let channel = &mut self.channels[index];
        if channel.last_uptime_ns.is_some_and(|last| sensor_clock_ns < last) {
            tracing::warn!(kind = ?channel.kind, "sensor restarted: warm-up begins again");
            self.counters.sensor_restarts += 1;
            channel.restart();
        }
        channel.last_uptime_ns = Some(sensor_clock_ns);
        if channel.warm_until_ns.is_none() {
            let warm_up_ns = (channel.config.warm_up_s * 1e9) as u64;
            channel.warm_until_ns = Some(stamp_ns.saturating_add(warm_up_ns.saturating_sub(sensor_clock_ns)));
        }
        self.process(index, stamp_ns, raw_reading)
    }

    /// A raw sample from the simulator (no serial line; stamped by the simulator). The sensor
    /// counts as powered up at its first sample.
    pub fn on_raw_sample(&mut self, kind: SensorKind, stamp_ns: u64, raw_reading: f64) -> Result<Measurement, SampleRejected> {
        let Some(index) = self.channels.iter().position(|c| c.kind == kind) else {
            self.counters.unknown_sensor += 1;
            return Err(SampleRejected::UnknownSensor);
        };
        let channel = &mut self.channels[index];
        if channel.warm_until_ns.is_none() {
            channel.warm_until_ns = Some(stamp_ns.saturating_add((channel.config.warm_up_s * 1e9) as u64));
        }
        self.process(index, stamp_ns, raw_reading)
    }

    fn process(&mut self, index: usize, stamp_ns: u64, raw_reading: f64) -> Result<Measurement, SampleRejected> {
        let Some(channel) = self.channels.get_mut(index) else {
            return Err(SampleRejected::UnknownSensor);
        };
        let concentration_uncompensated = match channel.config.calibration.apply(raw_reading) {
            Ok(c) => c,
            Err(CalibrationError::NonFinite) => {
                self.counters.non_finite += 1;
                return Err(SampleRejected::NonFinite);
            }
            Err(CalibrationError::OutOfRange) => {
                self.counters.out_of_range += 1;
                return Err(SampleRejected::OutOfRange);
            }
        };
        let compensated = match channel.compensator.update(stamp_ns, concentration_uncompensated) {
            Ok(c) => c,
            Err(CompensationError::NonFinite) => {
                self.counters.non_finite += 1;
                return Err(SampleRejected::NonFinite);
            }
            Err(CompensationError::OutOfOrder) => {
                self.counters.out_of_order += 1;
                return Err(SampleRejected::OutOfOrder);
            }
        };
        if compensated.restarted && channel.last_stamp_ns.is_some() {
            self.counters.compensator_restarts += 1;
        }
        channel.last_stamp_ns = Some(stamp_ns);
        // a rising overshoot past the sensor's range cannot be trusted (the filter was fed)
        if compensated.value > channel.config.calibration.max_concentration {
            self.counters.out_of_range += 1;
            return Err(SampleRejected::OutOfRange);
        }
        if stamp_ns < channel.warm_until_ns.unwrap_or(0) {
            self.counters.warming_up += 1;
            return Err(SampleRejected::WarmingUp);
        }
        // decimate to f_s on a schedule with a quarter-period tolerance for jitter
        let period_ns = (1e9 / channel.config.sample_rate_hz) as u64;
        let tolerance_ns = period_ns / 4;
        if let Some(due) = channel.next_due_ns {
            if stamp_ns.saturating_add(tolerance_ns) < due {
                self.counters.decimated += 1;
                return Err(SampleRejected::Decimated);
            }
        }
        let position_m = match self.poses.position_at(stamp_ns) {
            Ok(p) => p,
            Err(error) => {
                tracing::debug!(%error, "no position for sample");
                self.counters.no_position += 1;
                return Err(SampleRejected::NoPosition);
            }
        };
        let next = channel.next_due_ns.unwrap_or(stamp_ns).saturating_add(period_ns);
        // after a gap the schedule restarts from this sample instead of bursting to catch up
        channel.next_due_ns = Some(if next + tolerance_ns < stamp_ns { stamp_ns.saturating_add(period_ns) } else { next });
        self.counters.published += 1;
        // below zero is zero concentration (noise, or the compensation's undershoot after a fall)
        if compensated.value < 0.0 || concentration_uncompensated < 0.0 {
            self.counters.clamped_to_zero += 1;
        }
        Ok(Measurement {
            stamp_ns,
            sensor_kind: channel.kind,
            sample_rate_hz: channel.config.sample_rate_hz,
            concentration: compensated.value.max(0.0),
            concentration_uncompensated: concentration_uncompensated.max(0.0),
            raw_reading,
            position_m,
        })
    }
}
