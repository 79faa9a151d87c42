//! Chaos testing of a multi-process mission: SIGKILL a random stage of a random robot every so
//! many simulated seconds, and measure how long the supervisor takes to bring it back.
//!
//! The victim is drawn from a seeded RNG (the mission seed), so a chaos mission kills the same
//! stages at the same simulated times every run; the wall-clock recovery times of course vary.
//! Recovery time is from the `kill(2)` to the first `Health` message published by a process of
//! the same (robot, stage) with a different process id: a restarted stage publishes its health
//! once it has opened every port, before its first step.

use ipc_types::StageKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::time::Instant;

/// The stage kinds a chaos mission kills (the simulator is the world, not a stage).
pub const VICTIM_STAGES: [StageKind; 6] = [
    StageKind::SensorIngest,
    StageKind::Estimator,
    StageKind::WaypointOptimizer,
    StageKind::TrajectoryPlanner,
    StageKind::Controller,
    StageKind::RadioGateway,
];

/// One kill awaiting its stage's return.
#[derive(Debug, Clone, Copy)]
struct PendingKill {
    killed_at: Instant,
    old_process_id: u32,
}

/// What a chaos mission did (`result.json` → `chaos`).
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct ChaosReport {
    /// SIGKILLs sent.
    pub kills: u64,
    /// Killed stages seen back (a health message from a new process).
    pub recovered: u64,
    /// Longest kill → first health of the new process (ms).
    pub max_recovery_ms: f64,
    /// Median of the same (ms).
    pub median_recovery_ms: f64,
    /// Kills as (simulated s, robot, stage).
    pub schedule: Vec<(f64, u32, String)>,
}

/// Draws victims and measures recoveries.
#[derive(Debug)]
pub struct ChaosMonkey {
    period_ns: u64,
    next_kill_ns: u64,
    agents: u32,
    rng: ChaCha8Rng,
    /// Last known process id per (robot, stage code).
    process_ids: BTreeMap<(u32, u32), u32>,
    pending: BTreeMap<(u32, u32), PendingKill>,
    recoveries_ms: Vec<f64>,
    report: ChaosReport,
}

impl ChaosMonkey {
    /// A monkey killing every `period_s` simulated seconds among `agents` robots.
    pub fn new(period_s: f64, agents: u32, seed: u64) -> Self {
        let period_ns = (period_s.max(0.01) * 1e9) as u64;
        Self {
            period_ns,
            next_kill_ns: period_ns,
            agents: agents.max(1),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xC4A0_5EED),
            process_ids: BTreeMap::new(),
            pending: BTreeMap::new(),
            recoveries_ms: Vec::new(),
            report: ChaosReport::default(),
        }
    }

    /// The victim due at simulated time `now_ns`, if any: (robot, stage). The caller kills it and
    /// calls [`killed`](Self::killed). A victim still recovering from an earlier kill is skipped
    /// (its new process id is not known yet, so its recovery could not be measured).
    pub fn due(&mut self, now_ns: u64) -> Option<(u32, StageKind)> {
        if now_ns < self.next_kill_ns {
            return None;
        }
        self.next_kill_ns = self.next_kill_ns.saturating_add(self.period_ns).max(now_ns + 1);
        let agent = self.rng.gen_range(0..self.agents);
        let stage = VICTIM_STAGES[self.rng.gen_range(0..VICTIM_STAGES.len())];
        if self.pending.contains_key(&(agent, stage.code())) || !self.process_ids.contains_key(&(agent, stage.code())) {
            return None;
        }
        Some((agent, stage))
    }

    /// Records a SIGKILL sent to (robot, stage) at simulated time `now_ns`.
    pub fn killed(&mut self, agent: u32, stage: StageKind, now_ns: u64) {
        let old_process_id = self.process_ids.get(&(agent, stage.code())).copied().unwrap_or(0);
        self.pending.insert((agent, stage.code()), PendingKill { killed_at: Instant::now(), old_process_id });
        self.report.kills += 1;
        self.report.schedule.push((now_ns as f64 * 1e-9, agent, stage.name().to_string()));
    }

    /// Feeds a health message's identity: a new process id after a kill ends a recovery.
    pub fn health(&mut self, agent: u32, stage_code: u32, process_id: u32) {
        let key = (agent, stage_code);
        if let Some(p) = self.pending.get(&key).copied() {
            if process_id != p.old_process_id {
                self.pending.remove(&key);
                let ms = p.killed_at.elapsed().as_secs_f64() * 1e3;
                self.recoveries_ms.push(ms);
                self.report.recovered += 1;
                self.report.max_recovery_ms = self.report.max_recovery_ms.max(ms);
            }
        }
        self.process_ids.insert(key, process_id);
    }

    /// The report so far.
    pub fn report(&self) -> ChaosReport {
        let mut r = self.report.clone();
        let mut v = self.recoveries_ms.clone();
        v.sort_by(f64::total_cmp);
        r.median_recovery_ms = v.get(v.len() / 2).copied().unwrap_or(0.0);
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kills_on_schedule_only_known_stages_and_measures_recovery() {
        let mut m = ChaosMonkey::new(1.0, 2, 7);
        assert_eq!(m.due(500_000_000), None, "before the first period");
        // Nothing known yet: no victim.
        assert_eq!(m.due(1_000_000_000), None);
        for agent in 0..2 {
            for s in VICTIM_STAGES {
                m.health(agent, s.code(), 100 + agent * 10 + s.code());
            }
        }
        let (agent, stage) = m.due(2_000_000_000).expect("a victim at 2 s");
        m.killed(agent, stage, 2_000_000_000);
        // The same victim cannot be drawn again while pending; the old pid does not end it.
        m.health(agent, stage.code(), 100 + agent * 10 + stage.code());
        assert_eq!(m.report().recovered, 0);
        m.health(agent, stage.code(), 9999);
        let r = m.report();
        assert_eq!((r.kills, r.recovered), (1, 1));
        assert!(r.max_recovery_ms >= 0.0 && r.max_recovery_ms < 1000.0);
    }

    #[test]
    fn same_seed_same_schedule() {
        let run = |seed| {
            let mut m = ChaosMonkey::new(1.0, 3, seed);
            for agent in 0..3 {
                for s in VICTIM_STAGES {
                    m.health(agent, s.code(), 1);
                }
            }
            let mut v = Vec::new();
            for t in 1..20u64 {
                if let Some((a, s)) = m.due(t * 1_000_000_000) {
                    v.push((a, s));
                    // Recover at once so every draw is possible again.
                    m.killed(a, s, t);
                    m.health(a, s.code(), 1000 + t as u32);
                }
            }
            v
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }
}
