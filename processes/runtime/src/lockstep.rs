//! The lockstep master: owned by the simulator, it publishes ticks and waits for every
//! participant's acknowledgement before time advances.

use crate::ipc::{HostError, TopicPublisher, TopicSubscriber};
use iceoryx2::prelude::*;
use ipc_types::{ClockTickTopic, StageKind, TickAckTopic, NO_WAKEUP};
use std::collections::BTreeSet;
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
}

/// What the participants reported for one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickOutcome {
    /// The earliest timer of any participant, if any.
    pub next_wakeup_ns: Option<u64>,
    /// Messages published while handling the tick.
    pub published: u32,
}

/// Publishes ticks and collects acknowledgements.
pub struct LockstepMaster {
    tick_out: TopicPublisher<ClockTickTopic>,
    ack_in: TopicSubscriber<TickAckTopic>,
    participants: BTreeSet<(u32, u32)>,
    seq: u64,
    stall_timeout: Duration,
    /// Waits for acks that exceeded 10 ms (a slow or restarting participant).
    pub slow_ticks: u64,
}

impl core::fmt::Debug for LockstepMaster {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LockstepMaster").field("seq", &self.seq).field("participants", &self.participants).finish()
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
        Ok(Self {
            tick_out: TopicPublisher::new(node, 0)?,
            ack_in: TopicSubscriber::new(node, 0)?,
            participants: participants.into_iter().map(|(a, s)| (a, s.code())).collect(),
            seq: 0,
            stall_timeout,
            slow_ticks: 0,
        })
    }

    /// The number of the next tick.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Publishes tick `seq` at `now_ns` and blocks until every participant acknowledged it.
    pub fn tick(&mut self, node: &Node<ipc::Service>, now_ns: u64, shutdown: bool) -> Result<TickOutcome, LockstepError> {
        let seq = self.seq;
        self.seq += 1;
        self.tick_out
            .publish(now_ns, 0, |t| {
                t.header.seq = seq;
                t.header.stamp_ns = now_ns;
                t.shutdown = u32::from(shutdown);
            })
            .map_err(|e| LockstepError::Publish(e.to_string()))?;
        let mut acked: BTreeSet<(u32, u32)> = BTreeSet::new();
        let mut outcome = TickOutcome { next_wakeup_ns: None, published: 0 };
        let started = Instant::now();
        let mut last_progress = started;
        loop {
            let participants = &self.participants;
            self.ack_in.drain(|ack| {
                let key = (ack.header.agent, ack.stage);
                if ack.header.seq == seq && participants.contains(&key) && acked.insert(key) {
                    outcome.published += ack.published;
                    if ack.next_wakeup_ns != NO_WAKEUP {
                        outcome.next_wakeup_ns = Some(outcome.next_wakeup_ns.map_or(ack.next_wakeup_ns, |w| w.min(ack.next_wakeup_ns)));
                    }
                    last_progress = Instant::now();
                }
            });
            if acked.len() == self.participants.len() {
                break;
            }
            if !self.ack_in.wait(Duration::from_millis(10)) {
                // Late or restarted subscribers get the current tick from history now.
                self.tick_out.update_connections();
                if node.wait(Duration::ZERO).is_err() {
                    return Err(LockstepError::Terminated);
                }
                if last_progress.elapsed() > self.stall_timeout {
                    let missing = self
                        .participants
                        .difference(&acked)
                        .map(|&(a, s)| (a, StageKind::from_code(s).unwrap_or(StageKind::Test)))
                        .collect();
                    return Err(LockstepError::Stalled { seq, now_ns, timeout: self.stall_timeout, missing });
                }
            }
        }
        if started.elapsed() > Duration::from_millis(10) {
            self.slow_ticks += 1;
        }
        Ok(outcome)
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
}
