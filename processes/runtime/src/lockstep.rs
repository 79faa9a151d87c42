//! The lockstep master: owned by the simulator, it publishes ticks and waits for every
//! participant's acknowledgement before time advances.

use crate::ipc::{HostError, TopicPublisher, TopicSubscriber};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use ipc_types::{
    open_stage_wake, stage_wake_service_name, wake_slot, ClockTickTopic, StageKind, TickAck, TickAckTopic, ACK_SERVICES, EVERY_TICK_NO,
    EVERY_TICK_UNLESS_LINK_REPORTED, JOIN_SEQ, NO_WAKEUP, WAKE_WORDS,
};
use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

/// Why a tick could not complete.
#[derive(Debug, thiserror::Error)]
pub enum LockstepError {
    /// Ports could not be created.
    #[error(transparent)]
    Host(#[from] HostError),
    /// Some participants did not acknowledge within the stall timeout.
    #[error("tick {seq} at {now_ns} ns: no acknowledgement within {timeout:?} from {missing:?}")]
    Stalled {
        /// Tick number.
        seq: u64,
        /// Simulated time of the tick.
        now_ns: u64,
        /// How long the master waited.
        timeout: Duration,
        /// `(agent, stage)` pairs that did not acknowledge.
        missing: Vec<(u32, StageKind)>,
    },
    /// The tick could not be published.
    #[error("cannot publish tick: {0}")]
    Publish(String),
    /// The process was asked to terminate.
    #[error("terminated while waiting for acknowledgements")]
    Terminated,
    /// The tick trace file could not be created.
    #[error("cannot create the tick trace {path:?}: {source}")]
    TickTrace {
        /// The file asked for.
        path: std::path::PathBuf,
        /// Why it failed.
        source: std::io::Error,
    },
}

/// What the participants reported for one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickOutcome {
    /// The earliest timer of any participant, if any.
    pub next_wakeup_ns: Option<u64>,
    /// Messages published while handling the tick.
    pub published: u32,
    /// Wall time spent waking the participants (ns): on a busy host a woken participant may run
    /// before the master wakes the next one, so this includes some of their work.
    pub notify_ns: u64,
    /// Wall time from the last wake-up to the last acknowledgement (ns).
    pub wait_ns: u64,
}

/// What the master knows of one participant between ticks.
struct Participant {
    /// Its notifier on the participant's wake-up event.
    wake: Notifier<ipc::Service>,
    /// When it runs next.
    schedule: Schedule,
}

/// When a participant runs next, as its acknowledgements told (the master's bookkeeping,
/// apart from the iceoryx2 ports so that it can be tested alone).
#[derive(Debug, Clone, PartialEq, Eq)]
struct Schedule {
    /// Runs at every tick (not event-driven, polls links, or not heard from yet).
    every_tick: bool,
    /// Its timer, as of its last acknowledgement.
    next_wakeup_ns: u64,
    /// Its soft timer (runs at the first tick from then on, makes none), as of its last acknowledgement.
    soft_wakeup_ns: u64,
    /// A message for it was published (or left waiting) since it last ran.
    has_input: bool,
    /// Service ids of its waking inputs.
    inputs: Vec<u64>,
    /// The master's own stage reports its writes to this participant's link.
    link_reported: bool,
}

impl Schedule {
    /// Not heard from yet: it runs at the first tick.
    fn new() -> Self {
        Self { every_tick: true, next_wakeup_ns: 0, soft_wakeup_ns: NO_WAKEUP, has_input: true, inputs: Vec::new(), link_reported: false }
    }

    fn runs_at(&self, now_ns: u64) -> bool {
        self.every_tick || self.has_input || self.next_wakeup_ns <= now_ns || self.soft_wakeup_ns <= now_ns
    }

    fn every_tick_of(&self, ack: &TickAck) -> bool {
        match ack.every_tick {
            EVERY_TICK_NO => false,
            EVERY_TICK_UNLESS_LINK_REPORTED => !self.link_reported,
            _ => true,
        }
    }

    fn inputs_of(ack: &TickAck) -> &[u64] {
        &ack.input_services[..(ack.input_service_count as usize).min(ACK_SERVICES)]
    }

    /// The first acknowledgement of tick `seq` under this key: it replaces what the previous
    /// run reported.
    fn record(&mut self, ack: &TickAck, seq: u64) {
        self.next_wakeup_ns = ack.next_wakeup_ns;
        self.soft_wakeup_ns = ack.soft_wakeup_ns;
        self.every_tick = self.every_tick_of(ack);
        // the barrier is no run: everyone runs at the first tick
        self.has_input = ack.pending_input != 0 || seq == 0;
        self.inputs = Self::inputs_of(ack).to_vec();
    }

    /// Another acknowledgement under a key already recorded: a second instance of the stage
    /// (a hot swap's make-before-break overlap, or a restart that read an older tick from
    /// history). Both instances listen to the key's wake-ups, so the key runs whenever either
    /// needs it: the earlier timers, either's inputs. Keeping only the first would let the new
    /// instance's idle timer hide the old one's replanning timer mid-swap.
    fn merge(&mut self, ack: &TickAck) {
        self.next_wakeup_ns = self.next_wakeup_ns.min(ack.next_wakeup_ns);
        self.soft_wakeup_ns = self.soft_wakeup_ns.min(ack.soft_wakeup_ns);
        self.every_tick |= self.every_tick_of(ack);
        self.has_input |= ack.pending_input != 0;
        for id in Self::inputs_of(ack) {
            if !self.inputs.contains(id) {
                self.inputs.push(*id);
            }
        }
    }
}

/// Publishes ticks and collects acknowledgements. A tick runs only the participants with
/// something to do (docs/ARCHITECTURE.md section 4): those that run at every tick, those with a
/// timer or a soft timer due (only the timers make ticks), and those subscribed to a service
/// published on since they last ran. The others are not woken, which is what lets a 31-process mission run
/// far faster than real time.
pub struct LockstepMaster {
    tick_out: TopicPublisher<ClockTickTopic>,
    ack_in: TopicSubscriber<TickAckTopic>,
    participants: BTreeMap<(u32, u32), Participant>,
    seq: u64,
    stall_timeout: Duration,
    /// Waits for acks that exceeded 10 ms (a slow or restarting participant).
    pub slow_ticks: u64,
    /// Participant activations, summed over ticks (each participant once per tick it ran).
    pub activations: u64,
    /// The participants woken at the last tick, as (agent, stage code).
    last_woken: BTreeSet<(u32, u32)>,
}

impl core::fmt::Debug for LockstepMaster {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LockstepMaster").field("seq", &self.seq).field("participants", &self.participants.keys()).finish()
    }
}

impl LockstepMaster {
    /// A master for the given participants (agent, stage). The first [`tick`](Self::tick) is the
    /// start barrier (tick 0), which waits until every participant has attached.
    pub fn new(
        node: &Node<ipc::Service>,
        participants: impl IntoIterator<Item = (u32, StageKind)>,
        stall_timeout: Duration,
    ) -> Result<Self, LockstepError> {
        let mut table = BTreeMap::new();
        for (agent, stage) in participants {
            let service = open_stage_wake(node, agent, stage).map_err(HostError::from)?;
            let wake = service
                .notifier_builder()
                .create()
                .map_err(|e| HostError::Port { service: stage_wake_service_name(agent, stage), reason: format!("{e:?}") })?;
            table.insert((agent, stage.code()), Participant { wake, schedule: Schedule::new() });
        }
        Ok(Self {
            tick_out: TopicPublisher::new(node, 0)?,
            ack_in: TopicSubscriber::new(node, 0)?,
            participants: table,
            seq: 0,
            stall_timeout,
            slow_ticks: 0,
            activations: 0,
            last_woken: BTreeSet::new(),
        })
    }

    /// The master's own stage reports its writes to the external link of `(agent, stage)`
    /// ([`crate::Stage::link_peers`]): a participant that polls links then runs only at those
    /// ticks, its timer's and its inputs'.
    pub fn report_links_of(&mut self, agent: u32, stage: StageKind) {
        if let Some(p) = self.participants.get_mut(&(agent, stage.code())) {
            p.schedule.link_reported = true;
        }
    }

    /// Runs the participant `(agent, stage)` at the next tick, as if a waking input had arrived:
    /// the master's own stage wrote to its external link ([`crate::Stage::link_writes`]).
    pub fn wake_for_link(&mut self, agent: u32, stage: StageKind) {
        if let Some(p) = self.participants.get_mut(&(agent, stage.code())) {
            p.schedule.has_input = true;
        }
    }

    /// The participants woken at the last tick, in (agent, stage) order.
    pub fn last_woken(&self) -> impl Iterator<Item = (u32, StageKind)> + '_ {
        self.last_woken.iter().map(|&(agent, code)| (agent, StageKind::from_code(code).unwrap_or(StageKind::Test)))
    }

    /// The number of the next tick.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Publishes tick `seq` at `now_ns` to the participants with something to do and blocks
    /// until each of them acknowledged it. `own_published` lists the services the master's own
    /// stage published on just before (their subscribers run at the next tick). The start
    /// barrier (tick 0) and the shutdown tick wake everyone.
    pub fn tick(
        &mut self,
        node: &Node<ipc::Service>,
        now_ns: u64,
        shutdown: bool,
        own_published: &[u64],
    ) -> Result<TickOutcome, LockstepError> {
        let seq = self.seq;
        self.seq += 1;
        let wake_all = seq == 0 || shutdown;
        let expected: BTreeSet<(u32, u32)> =
            self.participants.iter().filter(|(_, p)| wake_all || p.schedule.runs_at(now_ns)).map(|(&key, _)| key).collect();
        self.activations += expected.len() as u64;
        let mut wake = [0u64; WAKE_WORDS];
        for &(agent, code) in &expected {
            if let Some(bit) = wake_slot(agent, code) {
                wake[bit / 64] |= 1 << (bit % 64);
            }
        }
        self.tick_out
            .publish(now_ns, 0, |t| {
                t.header.seq = seq;
                t.header.stamp_ns = now_ns;
                t.shutdown = u32::from(shutdown);
                t.wake_all = u32::from(wake_all);
                t.wake = wake;
            })
            .map_err(|e| LockstepError::Publish(e.to_string()))?;
        let notify_started = Instant::now();
        self.notify(&expected);
        let mut acked: BTreeSet<(u32, u32)> = BTreeSet::new();
        let mut outcome = TickOutcome { next_wakeup_ns: None, published: 0, notify_ns: 0, wait_ns: 0 };
        let mut published_services: BTreeSet<u64> = own_published.iter().copied().collect();
        let mut everything_published = false;
        let started = Instant::now();
        outcome.notify_ns = started.duration_since(notify_started).as_nanos() as u64;
        let mut last_progress = started;
        loop {
            let participants = &mut self.participants;
            self.ack_in.drain(|ack| {
                let key = (ack.header.agent, ack.stage);
                if ack.header.seq == JOIN_SEQ {
                    // a restarted participant: its first run is at the next tick
                    if let Some(p) = participants.get_mut(&key) {
                        p.schedule.has_input = true;
                    }
                    return;
                }
                let Some(p) = participants.get_mut(&key) else { return };
                let first = ack.header.seq == seq && expected.contains(&key) && acked.insert(key);
                if first {
                    p.schedule.record(ack, seq);
                } else if ack.header.seq <= seq {
                    // a second instance under this key, this tick or a late one
                    p.schedule.merge(ack);
                } else {
                    return;
                }
                outcome.published += ack.published;
                let published = ack.published_service_count as usize;
                everything_published |= published > ACK_SERVICES;
                published_services.extend(&ack.published_services[..published.min(ACK_SERVICES)]);
                last_progress = Instant::now();
            });
            if acked.len() == expected.len() {
                break;
            }
            if !self.ack_in.wait(Duration::from_millis(10)) {
                // Late or restarted subscribers get the current tick from history now, and a
                // wake-up in case theirs was sent before they listened.
                self.tick_out.update_connections();
                self.notify(&expected.difference(&acked).copied().collect());
                if node.wait(Duration::ZERO).is_err() {
                    return Err(LockstepError::Terminated);
                }
                if last_progress.elapsed() > self.stall_timeout {
                    let missing =
                        expected.difference(&acked).map(|&(a, s)| (a, StageKind::from_code(s).unwrap_or(StageKind::Test))).collect();
                    return Err(LockstepError::Stalled { seq, now_ns, timeout: self.stall_timeout, missing });
                }
            }
        }
        for p in self.participants.values_mut() {
            let p = &mut p.schedule;
            if everything_published || p.inputs.iter().any(|id| published_services.contains(id)) {
                p.has_input = true;
            }
            // A participant that did not run keeps its earlier timer.
            if p.next_wakeup_ns != NO_WAKEUP {
                outcome.next_wakeup_ns = Some(outcome.next_wakeup_ns.map_or(p.next_wakeup_ns, |w| w.min(p.next_wakeup_ns)));
            }
        }
        outcome.wait_ns = started.elapsed().as_nanos() as u64;
        if outcome.wait_ns > 10_000_000 {
            self.slow_ticks += 1;
        }
        self.last_woken = expected;
        Ok(outcome)
    }

    fn notify(&self, who: &BTreeSet<(u32, u32)>) {
        for key in who {
            if let Some(p) = self.participants.get(key) {
                // A participant not listening yet polls the tick history on start.
                let _ = p.wake.notify();
            }
        }
    }
}

/// The next tick time after `now_ns`: the earliest wake-up of anyone (the master's own stage
/// and the participants), but never more than `max_step_ns` ahead and always strictly later.
pub fn next_tick_ns(now_ns: u64, own_wakeup_ns: Option<u64>, participants_wakeup_ns: Option<u64>, max_step_ns: u64) -> u64 {
    let limit = now_ns.saturating_add(max_step_ns.max(1));
    [own_wakeup_ns, participants_wakeup_ns]
        .into_iter()
        .flatten()
        .filter(|&w| w != NO_WAKEUP)
        .map(|w| w.max(now_ns + 1))
        .fold(limit, u64::min)
}

/// One line per tick of where the wall time went, for profiling a lockstep run
/// (`demait-sim --tick-trace FILE`; `demait mission --tick-trace` summarizes it). Columns,
/// space-separated: tick number, simulated time (ns), the tick's wall time from the previous
/// tick's end (ns; the master's own activation, the wake-ups and the wait), the master's own
/// activation (ns), [`TickOutcome::notify_ns`], [`TickOutcome::wait_ns`], and the participants
/// woken as `agent:stage` separated by commas (`-` for none). Wall times are not reproducible;
/// the simulated columns and the woken sets are.
pub struct TickTrace {
    out: Option<std::io::BufWriter<std::fs::File>>,
    last_end: Instant,
}

impl core::fmt::Debug for TickTrace {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("TickTrace").field("writing", &self.out.is_some()).finish()
    }
}

/// The first line of a tick trace.
pub const TICK_TRACE_HEADER: &str = "# seq sim_ns step_ns activate_ns notify_ns wait_ns woken";

impl TickTrace {
    /// Creates `path` and writes the header.
    pub fn create(path: &std::path::Path) -> Result<Self, LockstepError> {
        use std::io::Write;
        let error = |source| LockstepError::TickTrace { path: path.to_path_buf(), source };
        let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(error)?);
        writeln!(out, "{TICK_TRACE_HEADER}").map_err(error)?;
        Ok(Self { out: Some(out), last_end: Instant::now() })
    }

    /// Starts the first tick's wall time now: call it after the start barrier, whose wait is
    /// the processes' start-up, not a tick's work.
    pub fn start(&mut self) {
        self.last_end = Instant::now();
    }

    /// Appends the tick `master` just ran. A write error ends the trace (logged once), not the run.
    pub fn record(&mut self, master: &LockstepMaster, now_ns: u64, activate_ns: u64, outcome: &TickOutcome) {
        use std::io::Write;
        let end = Instant::now();
        let step_ns = end.duration_since(self.last_end).as_nanos() as u64;
        self.last_end = end;
        let Some(out) = self.out.as_mut() else { return };
        let seq = master.next_seq().saturating_sub(1);
        let mut line = write!(out, "{seq} {now_ns} {step_ns} {activate_ns} {} {} ", outcome.notify_ns, outcome.wait_ns);
        let mut separator = "";
        for (agent, stage) in master.last_woken() {
            line = line.and_then(|()| write!(out, "{separator}{agent}:{}", stage.name()));
            separator = ",";
        }
        line = line.and_then(|()| writeln!(out, "{}", if separator.is_empty() { "-" } else { "" }));
        if let Err(e) = line {
            tracing::warn!(error = %e, "tick trace write failed: trace ends here");
            self.out = None;
        }
    }

    /// Flushes what is buffered (also done on drop, without the error).
    pub fn finish(&mut self) {
        use std::io::Write;
        if let Some(out) = self.out.as_mut() {
            if let Err(e) = out.flush() {
                tracing::warn!(error = %e, "tick trace flush failed");
            }
        }
    }
}

/// How a lockstep master run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MasterReport {
    /// Ticks published, including the barrier and the shutdown tick.
    pub ticks: u64,
    /// Simulated time reached (ns).
    pub end_ns: u64,
    /// Ticks whose acknowledgements took over 10 ms.
    pub slow_ticks: u64,
    /// True when the run was stopped by a termination request rather than by its end.
    pub terminated: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn next_tick_takes_the_earliest_wakeup_within_the_step() {
        assert_eq!(next_tick_ns(100, Some(150), Some(120), 1000), 120);
        assert_eq!(next_tick_ns(100, None, None, 1000), 1100);
        assert_eq!(next_tick_ns(100, Some(5000), None, 1000), 1100);
        // a wake-up in the past or now still moves time forward
        assert_eq!(next_tick_ns(100, Some(50), None, 1000), 101);
        assert_eq!(next_tick_ns(100, Some(NO_WAKEUP), None, 1000), 1100);
    }

    fn ack(next_wakeup_ns: u64, pending_input: u32, inputs: &[u64]) -> TickAck {
        let mut a = TickAck { next_wakeup_ns, soft_wakeup_ns: NO_WAKEUP, every_tick: EVERY_TICK_NO, pending_input, ..Default::default() };
        a.input_service_count = inputs.len() as u32;
        a.input_services[..inputs.len()].copy_from_slice(inputs);
        a
    }

    #[test]
    fn a_second_instance_keeps_its_timer_and_inputs_under_a_shared_key() {
        // mid-swap: the new planner waits for input, the old one replans at 7 s
        let (new_instance, old_instance) = (ack(NO_WAKEUP, 0, &[11]), ack(7_000, 0, &[11, 12]));
        for (first, second) in [(new_instance, old_instance), (old_instance, new_instance)] {
            let mut s = Schedule::new();
            s.record(&first, 5);
            s.merge(&second);
            assert_eq!(s.next_wakeup_ns, 7_000, "the earlier timer wins, whichever instance acked first");
            assert!(!s.every_tick && !s.has_input);
            assert_eq!(s.inputs.len(), 2);
            assert!(s.inputs.contains(&11) && s.inputs.contains(&12));
            assert!(!s.runs_at(6_999) && s.runs_at(7_000));
        }
    }

    #[test]
    fn the_first_ack_of_a_tick_replaces_the_last_run_and_merges_only_add() {
        let mut s = Schedule::new();
        assert!(s.runs_at(0), "not heard from yet: runs at the first tick");
        s.record(&ack(9_000, 0, &[3]), 1);
        assert_eq!((s.next_wakeup_ns, s.has_input, s.every_tick), (9_000, false, false));
        // a later run's first ack may move the timer later: it is the stage's own word
        s.record(&ack(20_000, 0, &[3]), 2);
        assert_eq!(s.next_wakeup_ns, 20_000);
        // a merge never makes it run less
        s.merge(&ack(NO_WAKEUP, 1, &[]));
        assert_eq!(s.next_wakeup_ns, 20_000);
        assert!(s.has_input && s.inputs == vec![3]);
        let mut linked = Schedule::new();
        linked.link_reported = true;
        let mut polling = ack(NO_WAKEUP, 0, &[]);
        polling.every_tick = EVERY_TICK_UNLESS_LINK_REPORTED;
        linked.record(&polling, 1);
        assert!(!linked.every_tick, "the master reports its link writes");
        polling.every_tick = ipc_types::EVERY_TICK_YES;
        linked.merge(&polling);
        assert!(linked.every_tick);
    }
}
