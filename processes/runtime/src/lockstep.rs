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
