//! Service names, QoS and the one `open_<topic>()` function per service.
//!
//! Every process opens a service only through these functions, so the QoS requirements are the
//! same everywhere (an `open` with a stricter requirement than the creator's would fail).

use crate::messages::*;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::service_name::ServiceNameError;

/// Nodes that may attach to a team-wide service: 10 robots × 6 stages, the simulator, the
/// supervisor, tools, and room for one overlapping instance per stage during a hot swap.
pub const TEAM_MAX_NODES: usize = 160;
/// Nodes that may attach to one robot's service: its 6 stages, overlapping swap instances, the
/// simulator, the supervisor and a few tools.
pub const AGENT_MAX_NODES: usize = 32;

/// Event id a publisher notifies after each send.
pub const EVENT_DATA: usize = 1;
/// Event id iceoryx2 emits when a notifier is created.
pub const EVENT_NOTIFIER_CREATED: usize = 252;
/// Event id iceoryx2 emits when a notifier is dropped.
pub const EVENT_NOTIFIER_DROPPED: usize = 253;
/// Event id iceoryx2 emits after a dead notifier's node was cleaned up.
pub const EVENT_NOTIFIER_DEAD: usize = 254;

/// Whether a service exists once per robot or once per team.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// `demait/<agent>/<topic>`.
    Agent,
    /// `demait/<topic>` (the `agent` argument is ignored).
    Team,
}

/// Quality of service of one pub-sub service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late subscriber receives on connect.
    pub history: usize,
    /// Samples a subscriber buffers before the oldest is overwritten.
    pub buffer: usize,
    /// Samples a subscriber may hold at once.
    pub borrowed: usize,
    /// Publishers at once (≥ 2 so an old and a new instance can overlap during a hot swap).
    pub max_publishers: usize,
    /// Subscribers at once.
    pub max_subscribers: usize,
    /// Nodes at once.
    pub max_nodes: usize,
}

/// A service: its message type, name and QoS. Implemented by one marker type per topic.
pub trait Topic: 'static {
    /// The message type.
    type Msg: Message;
    /// The topic part of the service name.
    const NAME: &'static str;
    /// Per robot or per team.
    const SCOPE: Scope;
    /// Its QoS.
    const QOS: Qos;
    /// Whether a single stage publishes on the service, so that a sample of a newer `epoch` (a
    /// hot-swapped replacement) supersedes the older instance's samples. False for the services
    /// every stage publishes on (health, tick acknowledgements), whose epochs are unrelated.
    const EPOCH_ORDERED: bool = true;
}

/// The full service name of a topic for an agent.
pub fn service_name<T: Topic>(agent: u32) -> String {
    match T::SCOPE {
        Scope::Agent => format!("demait/{agent}/{}", T::NAME),
        Scope::Team => format!("demait/{}", T::NAME),
    }
}

/// Why a service could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenServiceError {
    /// The service name is not valid for iceoryx2.
    #[error("invalid service name {name:?}: {source:?}")]
    InvalidName {
        /// The name.
        name: String,
        /// The cause.
        source: ServiceNameError,
    },
    /// The pub-sub part could not be opened or created (incompatible QoS or type, or a crash
    /// mid-creation: see the iceoryx2 notes 1.7).
    #[error("cannot open pub-sub service {name:?}: {source:?}")]
    PublishSubscribe {
        /// The name.
        name: String,
        /// The cause.
        source: PublishSubscribeOpenOrCreateError,
    },
    /// The event part could not be opened or created.
    #[error("cannot open event service {name:?}: {source:?}")]
    Event {
        /// The name.
        name: String,
        /// The cause.
        source: EventOpenOrCreateError,
    },
}

/// The two halves of a topic's service: data (pub-sub) and wake-up (event).
pub struct TopicService<S: iceoryx2::service::Service, M: Message> {
    /// The pub-sub half.
    pub data: PubSubFactory<S, M, ()>,
    /// The event half, notified after each send.
    pub event: EventFactory<S>,
    /// The full service name.
    pub name: String,
}

impl<S: iceoryx2::service::Service, M: Message> core::fmt::Debug for TopicService<S, M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("TopicService").field("name", &self.name).finish()
    }
}

/// Opens (or creates) a topic's pub-sub and event services with the topic's QoS.
pub fn open_topic<T: Topic, S: iceoryx2::service::Service>(
    node: &Node<S>,
    agent: u32,
) -> Result<TopicService<S, T::Msg>, OpenServiceError> {
    let name = service_name::<T>(agent);
    let service_name = ServiceName::new(&name).map_err(|source| OpenServiceError::InvalidName { name: name.clone(), source })?;
    let qos = T::QOS;
    let data = node
        .service_builder(&service_name)
        .publish_subscribe::<T::Msg>()
        .history_size(qos.history)
        .subscriber_max_buffer_size(qos.buffer)
        .subscriber_max_borrowed_samples(qos.borrowed)
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|source| OpenServiceError::PublishSubscribe { name: name.clone(), source })?;
    let event = node
        .service_builder(&service_name)
        .event()
        .max_nodes(qos.max_nodes)
        .max_notifiers(qos.max_publishers + 2)
        .max_listeners(qos.max_subscribers + 2)
        .notifier_created_event(EventId::new(EVENT_NOTIFIER_CREATED))
        .notifier_dropped_event(EventId::new(EVENT_NOTIFIER_DROPPED))
        .notifier_dead_event(EventId::new(EVENT_NOTIFIER_DEAD))
        .open_or_create()
        .map_err(|source| OpenServiceError::Event { name: name.clone(), source })?;
    Ok(TopicService { data, event, name })
}

/// Nodes that may attach to one participant's wake-up event: the participant (and a hot-swap
/// overlap) and the simulator.
const WAKE_MAX_NODES: usize = 16;

/// The name of the lockstep wake-up event of one participant.
pub fn stage_wake_service_name(agent: u32, stage: StageKind) -> String {
    format!("demait/{agent}/clock/wake/{}", stage.name())
}

/// Opens (or creates) the lockstep wake-up event of participant `(agent, stage)`: the simulator
/// notifies it when a tick is in the participant's wake set, so a stage with nothing to do at a
/// tick is not woken at all.
pub fn open_stage_wake<S: iceoryx2::service::Service>(
    node: &Node<S>,
    agent: u32,
    stage: StageKind,
) -> Result<EventFactory<S>, OpenServiceError> {
    let name = stage_wake_service_name(agent, stage);
    let service_name = ServiceName::new(&name).map_err(|source| OpenServiceError::InvalidName { name: name.clone(), source })?;
    node.service_builder(&service_name)
        .event()
        .max_nodes(WAKE_MAX_NODES)
        .max_notifiers(4)
        .max_listeners(8)
        .open_or_create()
        .map_err(|source| OpenServiceError::Event { name, source })
}

macro_rules! topic {
    ($(#[$doc:meta])* $marker:ident, $open:ident, $msg:ty, $name:literal, $scope:expr, $qos:expr, epochs_unrelated) => {
        topic!($(#[$doc])* $marker, $open, $msg, $name, $scope, $qos, false);
    };
    ($(#[$doc:meta])* $marker:ident, $open:ident, $msg:ty, $name:literal, $scope:expr, $qos:expr) => {
        topic!($(#[$doc])* $marker, $open, $msg, $name, $scope, $qos, true);
    };
    ($(#[$doc:meta])* $marker:ident, $open:ident, $msg:ty, $name:literal, $scope:expr, $qos:expr, $ordered:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy)]
        pub struct $marker;
        impl Topic for $marker {
            type Msg = $msg;
            const NAME: &'static str = $name;
            const SCOPE: Scope = $scope;
            const QOS: Qos = $qos;
            const EPOCH_ORDERED: bool = $ordered;
        }
        #[doc = concat!("Opens the `", $name, "` service (see [`", stringify!($marker), "`]).")]
        pub fn $open<S: iceoryx2::service::Service>(
            node: &Node<S>,
            agent: u32,
        ) -> Result<TopicService<S, $msg>, OpenServiceError> {
            open_topic::<$marker, S>(node, agent)
        }
    };
}

const fn agent_qos(history: usize, buffer: usize, max_subscribers: usize) -> Qos {
    Qos { history, buffer, borrowed: buffer, max_publishers: 2, max_subscribers, max_nodes: AGENT_MAX_NODES }
}

topic!(
    /// Raw sensor samples from the simulator to sensor ingest.
    RawSensorTopic, open_raw_sensor, RawSensorSample, "raw_sensor", Scope::Agent, agent_qos(4, 32, 4)
);
topic!(
    /// Own compensated measurements. History covers the estimator's replay window after a
    /// restart: 2.5 samples/s for over 2 minutes.
    MeasurementTopic, open_measurement, Measurement, "measurement", Scope::Agent, agent_qos(512, 512, 6)
);
topic!(
    /// Teammates' measurements relayed by the radio gateway; history for the estimator's replay
    /// (4 teammates × 2.5 samples/s for over a minute).
    TeamMeasurementTopic, open_team_measurement, Measurement, "team_measurement", Scope::Agent, agent_qos(1024, 1024, 4)
);
topic!(
    /// The robot's own state from autopilot telemetry.
    VehicleStateTopic, open_vehicle_state, VehicleState, "vehicle_state", Scope::Agent, agent_qos(1, 64, 8)
);
topic!(
    /// Teammates' states received over the radio.
    NeighborStateTopic, open_neighbor_state, NeighborState, "neighbor_state", Scope::Agent, agent_qos(MAX_AGENTS, 128, 6)
);
topic!(
    /// The full belief, for restart and for viewers. Large: one history sample, small buffers.
    /// Three publishers: the estimator, its replacement during a restart or swap, and the
    /// supervisor's belief keeper (which holds the history a killed estimator's publisher loses).
    BeliefTopic, open_belief, Belief, "belief", Scope::Agent,
    Qos { max_publishers: 3, ..agent_qos(1, 1, 4) }
);
topic!(
    /// The clustered belief for the waypoint planner.
    ClusteredBeliefTopic, open_clustered_belief, ClusteredBelief, "clustered_belief", Scope::Agent, agent_qos(1, 4, 4)
);
topic!(
    /// The estimator's summary.
    EstimateTopic, open_estimate, Estimate, "estimate", Scope::Agent, agent_qos(1, 64, 6)
);
topic!(
    /// This robot's MLE particle, to share with the team (estimator → radio gateway).
    MleOutTopic, open_mle_out, MleShare, "mle_out", Scope::Agent, agent_qos(1, 16, 4)
);
topic!(
    /// Teammates' MLE particles (radio gateway → estimator).
    MleInTopic, open_mle_in, MleShare, "mle_in", Scope::Agent, agent_qos(MAX_AGENTS, 64, 4)
);
topic!(
    /// Informative waypoints for the team (waypoint optimizer → trajectory planner).
    WaypointsTopic, open_waypoints, Waypoints, "waypoints", Scope::Agent, agent_qos(1, 4, 4)
);
topic!(
    /// This robot's trajectory (trajectory planner → controller).
    TrajectoryTopic, open_trajectory, Trajectory, "trajectory", Scope::Agent, agent_qos(1, 4, 4)
);
topic!(
    /// Every stage's heartbeat for one robot.
    HealthTopic, open_health, Health, "health", Scope::Agent,
    Qos { history: 8, buffer: 64, borrowed: 64, max_publishers: 16, max_subscribers: 4, max_nodes: AGENT_MAX_NODES },
    epochs_unrelated
);
topic!(
    /// The simulator's lockstep tick.
    ClockTickTopic, open_clock_tick, ClockTick, "clock/tick", Scope::Team,
    Qos { history: 1, buffer: 4, borrowed: 4, max_publishers: 2, max_subscribers: 96, max_nodes: TEAM_MAX_NODES }
);
topic!(
    /// Stages' acknowledgements of ticks.
    TickAckTopic, open_tick_ack, TickAck, "clock/ack", Scope::Team,
    Qos { history: 0, buffer: 256, borrowed: 256, max_publishers: 96, max_subscribers: 2, max_nodes: TEAM_MAX_NODES },
    epochs_unrelated
);
topic!(
    /// The simulator's ground truth (reports and tests only).
    GroundTruthTopic, open_ground_truth, GroundTruth, "sim/ground_truth", Scope::Team,
    Qos { history: 1, buffer: 16, borrowed: 16, max_publishers: 2, max_subscribers: 4, max_nodes: TEAM_MAX_NODES }
);
topic!(
    /// A 64-byte test topic (runtime tests, IPC benchmark).
    Ping64Topic, open_ping64, Ping64, "test/ping64", Scope::Agent, agent_qos(4, 64, 4)
);
topic!(
    /// A belief-sized test topic (IPC benchmark of a large zero-copy payload).
    PingBeliefTopic, open_ping_belief, Belief, "test/ping_belief", Scope::Agent, agent_qos(0, 2, 2)
);
topic!(
    /// The return path of the IPC benchmark's ping-pong.
    PongTopic, open_pong, Ping64, "test/pong", Scope::Agent, agent_qos(0, 64, 2)
);
