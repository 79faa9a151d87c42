//! The belief keeper: the supervisor's copy of each robot's last `Belief`.
//!
//! iceoryx2 0.10 keeps a service's history in the *publisher's* memory, so when the estimator is
//! killed its last belief (what a restarted estimator resumes from, docs/ARCHITECTURE.md
//! section 5) vanishes with it. The keeper subscribes to every robot's `belief` service and republishes the newest belief
//! it has seen, unchanged (same header, same `sent_ns`), as a second publisher with a history of
//! one: a restarted estimator's subscriber then receives it from the keeper's history. The
//! estimator only reads its `belief` input during its restore window after start, so the copies
//! change nothing while no estimator restarts.

use ipc_types::BeliefTopic;
use runtime::ipc::{HostError, TopicPublisher, TopicSubscriber};

/// One robot's belief relay.
struct Kept {
    input: TopicSubscriber<BeliefTopic>,
    output: TopicPublisher<BeliefTopic>,
    /// (epoch, seq) of the newest belief republished.
    newest: Option<(u32, u64)>,
}

/// Keeps and republishes the last belief of every robot.
pub struct BeliefKeeper {
    robots: Vec<Kept>,
    /// Beliefs republished (all robots).
    pub republished: u64,
    /// Republish failures (logged).
    pub failures: u64,
}

impl std::fmt::Debug for BeliefKeeper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BeliefKeeper").field("robots", &self.robots.len()).field("republished", &self.republished).finish()
    }
}

impl BeliefKeeper {
    /// A keeper for robots `0..agents` on `node`.
    pub fn new(node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>, agents: u32) -> Result<Self, HostError> {
        let robots = (0..agents)
            .map(|agent| Ok(Kept { input: TopicSubscriber::new(node, agent)?, output: TopicPublisher::new(node, agent)?, newest: None }))
            .collect::<Result<Vec<_>, HostError>>()?;
        Ok(Self { robots, republished: 0, failures: 0 })
    }

    /// Republishes every belief newer than the kept one, straight from the received sample into
    /// the keeper's own (one 1.4 MB copy each, no intermediate buffer), and hands the kept one to
    /// subscribers that attached since the last call.
    pub fn poll(&mut self) {
        for kept in &mut self.robots {
            let (output, newest) = (&mut kept.output, &mut kept.newest);
            let (mut republished, mut failures) = (0, 0);
            kept.input.drain(|belief| {
                let key = (belief.header.epoch, belief.header.seq);
                if newest.is_some_and(|k| key <= k) {
                    return;
                }
                match output.publish(belief.header.sent_ns, belief.header.epoch, |out| out.clone_from(belief)) {
                    Ok(()) => {
                        *newest = Some(key);
                        republished += 1;
                    }
                    Err(e) => {
                        failures += 1;
                        tracing::warn!(agent = belief.header.agent, error = %e, "belief keeper cannot republish");
                    }
                }
            });
            self.republished += republished;
            self.failures += failures;
            if republished == 0 {
                kept.output.update_connections();
            }
        }
    }
}
