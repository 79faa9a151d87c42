//! The teammates a planning stage has heard of, from their `NeighborState` messages: one entry
//! per robot id, its newest position, the freshest first. Shared by every waypoint stage (MI,
//! clustering) so they pick their team by the same rule.

use ipc_types::NeighborState;

/// One teammate as last heard.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeardTeammate {
    /// Its robot id.
    pub agent: u32,
    /// Its last reported position (m, ENU).
    pub position_m: [f64; 3],
    /// When that position was valid (ns since mission epoch).
    pub heard_ns: u64,
}

/// Why a `NeighborState` was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum HearError {
    /// It carries the own robot's id (an echo, or a misconfigured teammate).
    #[error("neighbour state with the own robot id")]
    OwnId,
    /// A coordinate is NaN or infinite.
    #[error("non-finite neighbour position")]
    NonFinite,
}

/// Teammates by id, most recently heard first (ties: lowest id), at most `capacity` of them: the
/// least recently heard is forgotten beyond it, so a flood of fake ids cannot grow the table.
#[derive(Debug, Clone)]
pub struct TeammateTable {
    own_agent: u32,
    capacity: usize,
    heard: Vec<HeardTeammate>,
}

impl TeammateTable {
    /// An empty table for robot `own_agent`, remembering at most `capacity` teammates.
    pub fn new(own_agent: u32, capacity: usize) -> Self {
        Self { own_agent, capacity, heard: Vec::with_capacity(capacity + 1) }
    }

    /// Takes one message. An older state than the one kept for that robot (e.g. replayed
    /// history) is accepted and ignored; a message that is not a teammate's usable state is
    /// refused.
    pub fn hear(&mut self, message: &NeighborState) -> Result<(), HearError> {
        if message.header.agent == self.own_agent {
            return Err(HearError::OwnId);
        }
        if !message.position_m.iter().all(|v| v.is_finite()) {
            return Err(HearError::NonFinite);
        }
        let heard = HeardTeammate { agent: message.header.agent, position_m: message.position_m, heard_ns: message.header.stamp_ns };
        match self.heard.iter_mut().find(|t| t.agent == heard.agent) {
            Some(known) if heard.heard_ns >= known.heard_ns => *known = heard,
            Some(_) => return Ok(()),
            None => self.heard.push(heard),
        }
        self.heard.sort_by(|a, b| b.heard_ns.cmp(&a.heard_ns).then(a.agent.cmp(&b.agent)));
        self.heard.truncate(self.capacity);
        Ok(())
    }

    /// The teammates, most recently heard first.
    pub fn heard(&self) -> &[HeardTeammate] {
        &self.heard
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(agent: u32, stamp_ns: u64, x: f64) -> NeighborState {
        let mut m = NeighborState::default();
        m.header.agent = agent;
        m.header.stamp_ns = stamp_ns;
        m.position_m = [x, 0.0, 2.0];
        m
    }

    #[test]
    fn keeps_the_newest_state_per_robot_freshest_first_within_capacity() {
        let mut table = TeammateTable::new(0, 3);
        assert_eq!(table.hear(&state(0, 5, 1.0)), Err(HearError::OwnId));
        assert_eq!(table.hear(&state(2, 5, f64::NAN)), Err(HearError::NonFinite));
        table.hear(&state(2, 10, 1.0)).unwrap();
        table.hear(&state(1, 20, 2.0)).unwrap();
        table.hear(&state(2, 8, 9.0)).unwrap(); // older than what is kept: ignored
        let order: Vec<_> = table.heard().iter().map(|t| (t.agent, t.heard_ns, t.position_m[0])).collect();
        assert_eq!(order, vec![(1, 20, 2.0), (2, 10, 1.0)]);
        table.hear(&state(3, 20, 3.0)).unwrap(); // tie on time: lower id first
        table.hear(&state(4, 30, 4.0)).unwrap(); // over capacity: the stalest (2) is forgotten
        let order: Vec<_> = table.heard().iter().map(|t| t.agent).collect();
        assert_eq!(order, vec![4, 1, 3]);
    }
}
