//! The process host: one stage, iceoryx2 ports, an event-driven WaitSet loop.

use crate::clock::{Clock, LockstepClock, WallClock};
use crate::health::HealthRecorder;
use crate::stage::{order_key, AnyMessage, Context, PortDeclarations, PublishError, Stage, StageError};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::waitset::WaitSetRunResult;
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;
use ipc_types::{
    health_state, open_clock_tick, open_stage_wake, open_tick_ack, ClockTick, Health, Message, OpenServiceError, StageKind, TickAck, Topic,
    TopicService, NO_WAKEUP,
};
use std::any::Any;
use std::marker::PhantomData;
use std::time::Duration;

type Ipc = ipc::Service;

/// Messages up to this size are zeroed before the stage fills them. Larger ones (beliefs) are
/// not: the shared-memory chunk is always initialised (zero at creation, then earlier samples),
/// so skipping the memset keeps a 1.4 MB publish zero-copy; the stage writes what it means, and
/// bytes past a message's counts are stale.
pub const ZEROED_PUBLISH_LIMIT_BYTES: usize = 64 * 1024;

/// Why a host could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    /// The iceoryx2 configuration (prefix) is invalid.
    #[error(transparent)]
    Config(#[from] crate::iox::IoxConfigError),
    /// The iceoryx2 node could not be created.
    #[error("cannot create iceoryx2 node {name:?}: {reason}")]
    Node {
        /// Node name.
        name: String,
        /// Cause.
        reason: String,
    },
    /// A service could not be opened.
    #[error(transparent)]
    Open(#[from] OpenServiceError),
    /// A port could not be created.
    #[error("cannot create port on {service}: {reason}")]
    Port {
        /// Service name.
        service: String,
        /// Cause.
        reason: String,
    },
    /// The WaitSet failed.
    #[error("waitset: {0}")]
    WaitSet(String),
    /// The stage failed fatally.
    #[error(transparent)]
    Stage(#[from] StageError),
    /// The stage's counters do not fit in `Health` (or hide one another).
    #[error("{stage} counters: {error}")]
    Counters {
        /// The stage.
        stage: &'static str,
        /// What is wrong.
        error: crate::health::CounterError,
    },
}

fn port_error(service: &str, reason: impl core::fmt::Debug) -> HostError {
    HostError::Port { service: service.to_string(), reason: format!("{reason:?}") }
}

/// Opens a topic's iceoryx2 ports for a host; built by [`PortDeclarations`].
pub(crate) trait ErasedOpener {
    fn open_input(&self, node: &Node<Ipc>) -> Result<Box<dyn IpcInput>, HostError>;
    fn open_output(&self, node: &Node<Ipc>) -> Result<Box<dyn IpcOutput>, HostError>;
}

pub(crate) struct TypedOpener<T: Topic> {
    agent: u32,
    _topic: PhantomData<fn() -> T>,
}

impl<T: Topic> TypedOpener<T> {
    pub(crate) fn new(agent: u32) -> Self {
        Self { agent, _topic: PhantomData }
    }
}

impl<T: Topic> ErasedOpener for TypedOpener<T> {
    fn open_input(&self, node: &Node<Ipc>) -> Result<Box<dyn IpcInput>, HostError> {
        Ok(Box::new(TypedInput::<T>::open(node, self.agent)?))
    }
    fn open_output(&self, node: &Node<Ipc>) -> Result<Box<dyn IpcOutput>, HostError> {
        Ok(Box::new(TypedOutput::<T>::open(node, self.agent)?))
    }
}

/// An input port: subscriber, its wake-up listener, and messages received but not yet due.
pub(crate) trait IpcInput {
    fn listener(&self) -> &Listener<Ipc>;
    fn take(&mut self, now_ns: u64, due_before_ns: Option<u64>, f: &mut dyn FnMut(&dyn Any), health: &mut HealthRecorder);
    /// Whether messages wait here: held back as not yet due, or not yet received (a receive
    /// error counts as waiting, so the stage runs and the error shows).
    fn has_waiting(&self) -> bool;
}

struct TypedInput<T: Topic> {
    subscriber: Subscriber<Ipc, T::Msg, ()>,
    listener: Listener<Ipc>,
    pending: Vec<Sample<Ipc, T::Msg, ()>>,
    highest_epoch: u32,
    _service: TopicService<Ipc, T::Msg>,
}

impl<T: Topic> TypedInput<T> {
    fn open(node: &Node<Ipc>, agent: u32) -> Result<Self, HostError> {
        let service = ipc_types::open_topic::<T, Ipc>(node, agent)?;
        let subscriber = service.data.subscriber_builder().buffer_size(T::QOS.buffer).create().map_err(|e| port_error(&service.name, e))?;
        let listener = service.event.listener_builder().create().map_err(|e| port_error(&service.name, e))?;
        Ok(Self { subscriber, listener, pending: Vec::new(), highest_epoch: 0, _service: service })
    }
}

impl<T: Topic> IpcInput for TypedInput<T> {
    fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }

    fn has_waiting(&self) -> bool {
        !self.pending.is_empty() || self.subscriber.has_samples().unwrap_or(true)
    }

    fn take(&mut self, now_ns: u64, due_before_ns: Option<u64>, f: &mut dyn FnMut(&dyn Any), health: &mut HealthRecorder) {
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => self.pending.push(sample),
                Ok(None) => break,
                // Over the borrow limit: the rest stays queued in iceoryx2 for the next take.
                Err(_) => {
                    health.count("receive_deferred", 1);
                    break;
                }
            }
        }
        if self.pending.is_empty() {
            return;
        }
        // A newer epoch (hot-swapped publisher) supersedes the old instance's samples.
        let newest_epoch = self.pending.iter().map(|s| Message::header(s.payload()).epoch).max().unwrap_or(0);
        self.highest_epoch = self.highest_epoch.max(newest_epoch);
        let epoch = if T::EPOCH_ORDERED { self.highest_epoch } else { 0 };
        let before = self.pending.len();
        self.pending.retain(|s| Message::header(s.payload()).epoch >= epoch);
        health.count("stale_epoch_dropped", (before - self.pending.len()) as u64);
        self.pending.sort_by_key(|s| order_key(Message::header(s.payload())));
        let mut kept = Vec::with_capacity(self.pending.len());
        for sample in self.pending.drain(..) {
            let header = *Message::header(sample.payload());
            if due_before_ns.is_some_and(|t| header.sent_ns >= t) {
                kept.push(sample);
                continue;
            }
            health.record_input(T::NAME, now_ns.saturating_sub(header.sent_ns));
            f(sample.payload() as &dyn Any);
        }
        self.pending = kept;
    }
}

/// An output port: publisher and its wake-up notifier.
pub(crate) trait IpcOutput {
    /// Publishes; returns the `origin_ns` the stage wrote (for the output-age histogram).
    fn publish(&mut self, sent_ns: u64, epoch: u32, fill: &mut dyn FnMut(&mut dyn Any)) -> Result<u64, PublishError>;
    fn topic_name(&self) -> &'static str;
    fn update_connections(&self);
}

struct TypedOutput<T: Topic> {
    publisher: Publisher<Ipc, T::Msg, ()>,
    notifier: Notifier<Ipc>,
    service: TopicService<Ipc, T::Msg>,
}

impl<T: Topic> TypedOutput<T> {
    fn open(node: &Node<Ipc>, agent: u32) -> Result<Self, HostError> {
        let service = ipc_types::open_topic::<T, Ipc>(node, agent)?;
        let publisher = create_publisher(&service)?;
        let notifier = service
            .event
            .notifier_builder()
            .default_event_id(EventId::new(ipc_types::EVENT_DATA))
            .create()
            .map_err(|e| port_error(&service.name, e))?;
        Ok(Self { publisher, notifier, service })
    }
}

/// Creates a publisher; if the service is full of a dead node's ports, cleans them and retries
/// (iceoryx2 notes 1.7).
fn create_publisher<M: Message>(service: &TopicService<Ipc, M>) -> Result<Publisher<Ipc, M, ()>, HostError> {
    for _ in 0..3 {
        match service.data.publisher_builder().max_loaned_samples(2).create() {
            Ok(p) => return Ok(p),
            Err(PublisherCreateError::ExceedsMaxSupportedPublishers) => {
                let cleaned = service.data.try_cleanup_dead_nodes();
                tracing::warn!(service = %service.name, ?cleaned, "publisher limit reached; cleaned dead nodes");
            }
            Err(e) => return Err(port_error(&service.name, e)),
        }
    }
    Err(port_error(&service.name, "publisher limit reached after cleanup"))
}

impl<T: Topic> IpcOutput for TypedOutput<T> {
    fn publish(&mut self, sent_ns: u64, epoch: u32, fill: &mut dyn FnMut(&mut dyn Any)) -> Result<u64, PublishError> {
        let name = || self.service.name.clone();
        let mut uninit = self.publisher.loan_uninit().map_err(|e| PublishError::Loan { service: name(), reason: format!("{e:?}") })?;
        let ptr = uninit.payload_mut().as_mut_ptr();
        // SAFETY: `T::Msg` is plain old data without padding, so any bytes form a valid value;
        // the chunk is shared memory that is always initialised (see ZEROED_PUBLISH_LIMIT_BYTES).
        // The header is the first field of every message (repr(C)), so it sits at offset 0.
        let mut sample = unsafe {
            if core::mem::size_of::<T::Msg>() <= ZEROED_PUBLISH_LIMIT_BYTES {
                ptr.write_bytes(0, 1);
            } else {
                (ptr as *mut ipc_types::Header).write(ipc_types::Header::default());
            }
            uninit.assume_init()
        };
        fill(sample.payload_mut() as &mut dyn Any);
        let header = Message::header_mut(sample.payload_mut());
        header.sent_ns = sent_ns;
        header.epoch = epoch;
        let origin_ns = header.origin_ns;
        sample.send().map_err(|e| PublishError::Send { service: name(), reason: format!("{e:?}") })?;
        self.notifier.notify().map_err(|e| PublishError::Send { service: name(), reason: format!("notify: {e:?}") })?;
        Ok(origin_ns)
    }

    fn topic_name(&self) -> &'static str {
        T::NAME
    }

    fn update_connections(&self) {
        let _ = self.publisher.update_connections();
    }
}

struct IpcContext<'a> {
    now_ns: u64,
    /// In flight: the clock, so hops are measured at the actual receive and publish instants
    /// (`sent_ns` is the real publish time, not the activation's start). `None` under lockstep,
    /// where both are the tick time.
    wall: Option<WallClock>,
    due_before_ns: Option<u64>,
    epoch: u32,
    inputs: &'a mut [Box<dyn IpcInput>],
    outputs: &'a mut [Box<dyn IpcOutput>],
    health: &'a mut HealthRecorder,
    published: &'a mut u32,
    /// Bit i: output i published during this activation (outputs past 63 set bit 63).
    published_outputs: &'a mut u64,
}

impl Context for IpcContext<'_> {
    fn now_ns(&self) -> u64 {
        self.now_ns
    }
    fn take_erased(&mut self, index: usize, f: &mut dyn FnMut(&dyn Any)) {
        if let Some(input) = self.inputs.get_mut(index) {
            let received_ns = self.wall.map_or(self.now_ns, |c| c.now_ns());
            input.take(received_ns, self.due_before_ns, f, self.health);
        }
    }
    fn publish_erased(&mut self, index: usize, fill: &mut dyn FnMut(&mut dyn Any)) -> Result<(), PublishError> {
        let output = self.outputs.get_mut(index).ok_or(PublishError::UnknownPort(index))?;
        let sent_ns = self.wall.map_or(self.now_ns, |c| c.now_ns());
        let origin_ns = output.publish(sent_ns, self.epoch, fill)?;
        // origin 0 means "not set" (no sensor sample at exactly the mission epoch).
        if origin_ns != 0 && origin_ns <= sent_ns {
            self.health.record_output_age(output.topic_name(), sent_ns - origin_ns);
        }
        *self.published += 1;
        *self.published_outputs |= 1 << index.min(63);
        Ok(())
    }
    fn record_latency(&mut self, hop: &'static str, latency_ns: u64) {
        self.health.record(hop, latency_ns);
    }
}

/// How the host gets its time.
#[derive(Debug, Clone, Copy)]
pub enum TimeSource {
    /// Flight: monotonic clock, activations on input, descriptor readiness or timers.
    Wall(WallClock),
    /// Simulation: the simulator's lockstep ticks.
    Lockstep,
}

/// Options of a process host.
#[derive(Debug, Clone)]
pub struct HostOptions {
    /// The robot this stage serves.
    pub agent: u32,
    /// Hot-swap generation stamped on every output.
    pub epoch: u32,
    /// iceoryx2 resource prefix (`None`: environment or default).
    pub iox_prefix: Option<String>,
    /// Time source.
    pub time: TimeSource,
    /// Health heartbeat period (ns of the host's clock).
    pub health_period_ns: u64,
}

/// Hosts one stage in this process over iceoryx2.
pub struct IpcHost {
    stage: Box<dyn Stage>,
    options: HostOptions,
    node: Node<Ipc>,
    inputs: Vec<Box<dyn IpcInput>>,
    outputs: Vec<Box<dyn IpcOutput>>,
    /// Per input: whether an arrival wakes the stage (not a sampled input).
    input_wakes: Vec<bool>,
    /// [`ipc_types::service_id`] of each waking input's service (the tick acknowledgement's list).
    waking_input_ids: Vec<u64>,
    /// [`ipc_types::service_id`] of each output's service.
    output_ids: Vec<u64>,
    health_out: TypedOutput<ipc_types::HealthTopic>,
    recorder: HealthRecorder,
    next_health_ns: u64,
    health_seq: u64,
    counters_dropped_logged: bool,
    /// On the real-time base: the real-time clock's divergence from this process's clock last
    /// reported (ns), so that each step is logged once.
    clock_step_reported_ns: i128,
}

/// A step of the real-time clock after a stage started that is worth a warning (ns): 100 ms,
/// far beyond chrony's slewing between two heartbeats, far below the radio's tolerance.
const CLOCK_STEP_WARN_NS: i128 = 100_000_000;

impl core::fmt::Debug for IpcHost {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("IpcHost").field("stage", &self.stage.kind()).field("options", &self.options).finish()
    }
}

impl IpcHost {
    /// Creates the node and every declared port, after checking that every counter of the
    /// stage fits in its `Health` ([`crate::health::check_stage_counters`]).
    pub fn new(stage: Box<dyn Stage>, ports: PortDeclarations, options: HostOptions) -> Result<Self, HostError> {
        crate::health::check_stage_counters(stage.as_ref()).map_err(|error| HostError::Counters { stage: stage.kind().name(), error })?;
        let config = crate::iox::config(options.iox_prefix.as_deref())?;
        let node_name = format!("a{}_{}", options.agent, stage.kind().name());
        let node = NodeBuilder::new()
            .name(&NodeName::new(&node_name).map_err(|e| HostError::Node { name: node_name.clone(), reason: format!("{e:?}") })?)
            .config(&config)
            .create::<Ipc>()
            .map_err(|e| HostError::Node { name: node_name.clone(), reason: format!("{e:?}") })?;
        let inputs = ports.inputs.iter().map(|p| p.opener.open_input(&node)).collect::<Result<Vec<_>, _>>()?;
        let outputs = ports.outputs.iter().map(|p| p.opener.open_output(&node)).collect::<Result<Vec<_>, _>>()?;
        let health_out = TypedOutput::<ipc_types::HealthTopic>::open(&node, options.agent)?;
        let input_wakes: Vec<bool> = ports.inputs.iter().map(|p| p.wakes).collect();
        let waking_input_ids = ports.inputs.iter().filter(|p| p.wakes).map(|p| ipc_types::service_id(&p.service_name)).collect();
        let output_ids = ports.outputs.iter().map(|p| ipc_types::service_id(&p.service_name)).collect();
        tracing::info!(node = %node_name, inputs = ?ports.input_names(), outputs = ?ports.output_names(), "stage attached");
        let host_clock = match options.time {
            TimeSource::Wall(_) => ipc_types::latency_clock::WALL,
            TimeSource::Lockstep => ipc_types::latency_clock::SIMULATED,
        };
        Ok(Self {
            stage,
            options,
            node,
            inputs,
            outputs,
            input_wakes,
            waking_input_ids,
            output_ids,
            health_out,
            recorder: HealthRecorder::new(host_clock),
            next_health_ns: 0,
            health_seq: 0,
            counters_dropped_logged: false,
            clock_step_reported_ns: 0,
        })
    }

    /// The iceoryx2 node (for tools that need more ports).
    pub fn node(&self) -> &Node<Ipc> {
        &self.node
    }

    /// One activation; returns the messages published and the bitmask of outputs published on.
    fn activate(&mut self, now_ns: u64, due_before_ns: Option<u64>) -> Result<(u32, u64), HostError> {
        let mut published = 0;
        let mut published_outputs = 0u64;
        let kind = self.stage.kind();
        let _span = tracing::debug_span!("step", stage = %kind.name(), agent = self.options.agent, now_ns).entered();
        let started = crate::clock::monotonic_ns();
        let mut ctx = IpcContext {
            now_ns,
            wall: match self.options.time {
                TimeSource::Wall(clock) => Some(clock),
                TimeSource::Lockstep => None,
            },
            due_before_ns,
            epoch: self.options.epoch,
            inputs: &mut self.inputs,
            outputs: &mut self.outputs,
            health: &mut self.recorder,
            published: &mut published,
            published_outputs: &mut published_outputs,
        };
        match self.stage.step(&mut ctx) {
            Ok(()) => {}
            Err(StageError::Publish(e)) => {
                self.recorder.count("publish_failures", 1);
                tracing::warn!(error = %e, "publish failed");
            }
            Err(e) => return Err(e.into()),
        }
        self.recorder.record_compute(crate::clock::monotonic_ns().saturating_sub(started));
        self.recorder.count("activations", 1);
        if matches!(self.options.time, TimeSource::Lockstep) {
            // lockstep watches no stage descriptor: replaced ones may be closed at once
            self.stage.release_descriptors();
        }
        Ok((published, published_outputs))
    }

    /// The service ids of the outputs in `mask` (bit 63 stands for every output from 63 on).
    fn published_service_ids(&self, mask: u64) -> Vec<u64> {
        self.output_ids.iter().enumerate().filter(|(i, _)| mask & (1 << (*i).min(63)) != 0).map(|(_, &id)| id).collect()
    }

    /// On the real-time base, warns once per step when the system clock has moved away from
    /// this process's mission time (it keeps counting on the monotonic clock: restart the
    /// supervisor to follow a clock that was set after it started).
    fn check_clock_step(&mut self) {
        let TimeSource::Wall(clock) = self.options.time else { return };
        let Some(divergence_ns) = clock.realtime_divergence_ns(crate::clock::ClockReading::now()) else { return };
        if (divergence_ns - self.clock_step_reported_ns).abs() > CLOCK_STEP_WARN_NS {
            self.clock_step_reported_ns = divergence_ns;
            tracing::warn!(
                stage = self.stage.kind().name(),
                step_s = divergence_ns as f64 * 1e-9,
                "the system clock stepped since this stage started; its mission time does not follow \
                 (restart the supervisor once the clock is synchronised, see chronyc tracking)"
            );
        }
    }

    fn publish_health(&mut self, now_ns: u64, state: u32) {
        if now_ns < self.next_health_ns && state == health_state::READY {
            return;
        }
        self.next_health_ns = now_ns.saturating_add(self.options.health_period_ns);
        self.check_clock_step();
        let mut stage_counters = Vec::new();
        self.stage.counters(&mut |name, value| stage_counters.push((name, value)));
        let mut teammate_clocks = Vec::new();
        self.stage.teammate_clocks(&mut |clock| teammate_clocks.push(clock));
        self.health_seq += 1;
        let (agent, seq, kind, recorder) = (self.options.agent, self.health_seq, self.stage.kind(), &self.recorder);
        let mut dropped = 0;
        let result = self.health_out.publish(now_ns, self.options.epoch, &mut |any| {
            if let Some(h) = any.downcast_mut::<Health>() {
                h.header.agent = agent;
                h.header.seq = seq;
                h.header.stamp_ns = now_ns;
                h.stage = kind.code();
                h.state = state;
                h.process_id = std::process::id();
                dropped = recorder.fill(h, &stage_counters);
                crate::health::fill_teammate_clocks(h, &teammate_clocks);
            }
        });
        if dropped > 0 && !self.counters_dropped_logged {
            // only a stage whose counters grew after the start check gets here
            tracing::error!(dropped, stage = %kind.name(), "Health holds too few counters: the last slot counts those left out");
            self.counters_dropped_logged = true;
        }
        if let Err(e) = result {
            tracing::debug!(error = %e, "health publish failed");
        }
    }

    /// Runs until SIGTERM/SIGINT (or, in lockstep, the simulator's shutdown tick).
    pub fn run(mut self) -> Result<(), HostError> {
        match self.options.time {
            TimeSource::Wall(clock) => self.run_wall(clock),
            TimeSource::Lockstep => self.run_lockstep(),
        }
    }

    fn run_wall(&mut self, clock: WallClock) -> Result<(), HostError> {
        self.publish_health(clock.now_ns(), health_state::READY);
        loop {
            let watched = self.stage.wake_descriptors();
            let outcome = self.wait_and_activate(clock, &watched)?;
            // The WaitSet and its attachments are gone: the stage may close replaced descriptors.
            self.stage.release_descriptors();
            if outcome == WallOutcome::Terminated {
                break;
            }
        }
        self.publish_health(clock.now_ns(), health_state::STOPPING);
        tracing::info!(stage = self.stage.kind().name(), "terminated cleanly");
        Ok(())
    }

    /// Waits on the inputs, the descriptors `watched` and the timers, and activates the stage,
    /// until termination or until the stage's descriptors differ from `watched` (a reopened
    /// port): then the WaitSet is dropped, detaching the old descriptors while they are still
    /// open, and the caller builds a new one for the new set.
    fn wait_and_activate(&mut self, clock: WallClock, watched: &[i32]) -> Result<WallOutcome, HostError> {
        let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| HostError::WaitSet(format!("{e:?}")))?;
        let descriptors: Vec<DescriptorAttachment> =
            watched.iter().filter_map(|&fd| FileDescriptor::non_owning_new(fd).map(DescriptorAttachment)).collect();
        // The guards borrow the listeners; the listeners live in `self.inputs`, which the loop
        // below also needs mutably, so attach raw-descriptor views of them instead.
        let listener_views: Vec<DescriptorAttachment> = self
            .inputs
            .iter()
            .zip(&self.input_wakes)
            .filter(|(_, &wakes)| wakes)
            .filter_map(|(i, _)| {
                // SAFETY: the descriptor stays open while `self.inputs` lives (this whole call).
                let raw = unsafe { i.listener().file_descriptor().native_handle() };
                FileDescriptor::non_owning_new(raw).map(DescriptorAttachment)
            })
            .collect();
        let mut guards = Vec::new();
        for attachment in listener_views.iter().chain(descriptors.iter()) {
            guards.push(waitset.attach_notification(attachment).map_err(|e| HostError::WaitSet(format!("{e:?}")))?);
        }
        // A stage with nothing to wait on still needs its heartbeat: the health period bounds the wait.
        let health_tick = waitset
            .attach_interval(Duration::from_nanos(self.options.health_period_ns.max(1_000_000)))
            .map_err(|e| HostError::WaitSet(format!("{e:?}")))?;
        let outcome = loop {
            let now = clock.now_ns();
            // in flight a soft timer is a timer at least 1 ms ahead (one already past cannot spin)
            let soft = self.stage.soft_wakeup_ns().map(|t| t.max(now.saturating_add(SOFT_TIMER_MIN_DELAY_NS)));
            let timer = [self.stage.next_wakeup_ns(), soft].into_iter().flatten().min();
            let timeout = timer.map_or(Duration::from_secs(3600), |t| Duration::from_nanos(t.saturating_sub(now)));
            let result = waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
                .map_err(|e| HostError::WaitSet(format!("{e:?}")))?;
            if matches!(result, WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) {
                break WallOutcome::Terminated;
            }
            for input in &self.inputs {
                let _ = input.listener().try_wait(|_| {});
            }
            let now = clock.now_ns();
            self.activate(now, None)?;
            self.publish_health(now, health_state::READY);
            if self.stage.wake_descriptors() != watched {
                break WallOutcome::DescriptorsChanged;
            }
        };
        // detach everything before the WaitSet goes
        drop(health_tick);
        drop(guards);
        drop(waitset);
        Ok(outcome)
    }

    fn run_lockstep(&mut self) -> Result<(), HostError> {
        let agent = self.options.agent;
        let kind = self.stage.kind();
        let tick_service = open_clock_tick(&self.node, agent)?;
        let tick_in = tick_service.data.subscriber_builder().buffer_size(4).create().map_err(|e| port_error(&tick_service.name, e))?;
        // Woken only by this participant's own wake-up event, i.e. at the ticks it runs (the tick
        // service's event would wake every participant at every tick).
        let wake_service = open_stage_wake(&self.node, agent, kind)?;
        let wake_listener = wake_service.listener_builder().create().map_err(|e| port_error("clock/wake", e))?;
        let mut ack_out = TypedOutput::<ipc_types::TickAckTopic>::open(&self.node, agent)?;
        let _ack_service = open_tick_ack(&self.node, agent)?;
        let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| HostError::WaitSet(format!("{e:?}")))?;
        let _guard = waitset.attach_notification(&wake_listener).map_err(|e| HostError::WaitSet(format!("{e:?}")))?;
        // History reaches a new subscriber only on the master's next send or update: the master
        // updates while it waits for acks, and a restarted stage finds the current tick.
        let mut clock = LockstepClock::default();
        let mut last_tick: Option<u64> = None;
        let code = kind.code();
        // Too many inputs to list (the master cannot tell which messages are ours) or no slot in
        // the wake set: run always.
        let always = self.waking_input_ids.len() > ipc_types::ACK_SERVICES || ipc_types::wake_slot(agent, code).is_none();
        // Announce this instance: after a restart the master would otherwise wake it only for
        // input or for the timer of the instance that died (its first run is at the next tick).
        let join = ack_out.publish(0, self.options.epoch, &mut |any| {
            if let Some(a) = any.downcast_mut::<TickAck>() {
                a.header.agent = agent;
                a.header.seq = ipc_types::JOIN_SEQ;
                a.stage = code;
                a.next_wakeup_ns = NO_WAKEUP;
                a.soft_wakeup_ns = NO_WAKEUP;
                a.every_tick = every_tick_code(always, self.stage.as_ref());
            }
        });
        if let Err(e) = join {
            return Err(HostError::Port { service: "clock/ack".into(), reason: e.to_string() });
        }
        loop {
            let mut ticks: Vec<ClockTick> = Vec::new();
            while let Ok(Some(sample)) = tick_in.receive() {
                ticks.push(*sample.payload());
            }
            ticks.sort_by_key(|t| t.header.seq);
            for tick in ticks {
                if last_tick.is_some_and(|l| tick.header.seq <= l) {
                    continue;
                }
                last_tick = Some(tick.header.seq);
                if !tick.wakes(agent, code) {
                    continue;
                }
                clock.advance_to(tick.header.stamp_ns);
                let now = clock.now_ns();
                let (published, published_outputs) =
                    if tick.header.seq == 0 || tick.shutdown != 0 { (0, 0) } else { self.activate(now, Some(now))? };
                // The last health carries the final counters (a mission's accounting reads them).
                self.publish_health(now, if tick.shutdown != 0 { health_state::STOPPING } else { health_state::READY });
                let next_wakeup_ns = self.stage.next_wakeup_ns().unwrap_or(NO_WAKEUP);
                let soft_wakeup_ns = self.stage.soft_wakeup_ns().unwrap_or(NO_WAKEUP);
                let pending_input = self.inputs.iter().zip(&self.input_wakes).any(|(i, &wakes)| wakes && i.has_waiting());
                let every_tick = every_tick_code(always, self.stage.as_ref());
                let published_ids = self.published_service_ids(published_outputs);
                let inputs = &self.waking_input_ids;
                let seq = tick.header.seq;
                let ack = ack_out.publish(now, self.options.epoch, &mut |any| {
                    if let Some(a) = any.downcast_mut::<TickAck>() {
                        a.header.agent = agent;
                        a.header.seq = seq;
                        a.header.stamp_ns = now;
                        a.stage = code;
                        a.published = published;
                        a.next_wakeup_ns = next_wakeup_ns;
                        a.soft_wakeup_ns = soft_wakeup_ns;
                        a.every_tick = every_tick;
                        a.pending_input = u32::from(pending_input);
                        a.published_service_count = published_ids.len() as u32;
                        for (slot, id) in a.published_services.iter_mut().zip(&published_ids) {
                            *slot = *id;
                        }
                        a.input_service_count = inputs.len().min(ipc_types::ACK_SERVICES) as u32;
                        for (slot, id) in a.input_services.iter_mut().zip(inputs) {
                            *slot = *id;
                        }
                    }
                });
                if let Err(e) = ack {
                    return Err(HostError::Port { service: "clock/ack".into(), reason: e.to_string() });
                }
                if tick.shutdown != 0 {
                    tracing::info!(stage = kind.name(), "simulation over");
                    return Ok(());
                }
            }
            let result = waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, Duration::from_millis(200))
                .map_err(|e| HostError::WaitSet(format!("{e:?}")))?;
            if matches!(result, WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) {
                tracing::info!(stage = kind.name(), "terminated cleanly");
                return Ok(());
            }
            let _ = wake_listener.try_wait(|_| {});
        }
    }
}

/// In flight, a soft timer ([`Stage::soft_wakeup_ns`]) fires no sooner than this after the
/// activation that set it: a soft time already past (the stage may run late) must not spin.
const SOFT_TIMER_MIN_DELAY_NS: u64 = 1_000_000;

/// What a participant's ack says of running at every tick ([`TickAck::every_tick`]).
fn every_tick_code(always: bool, stage: &dyn Stage) -> u32 {
    if always || stage.needs_every_tick() {
        ipc_types::EVERY_TICK_YES
    } else if stage.polls_links() {
        ipc_types::EVERY_TICK_UNLESS_LINK_REPORTED
    } else {
        ipc_types::EVERY_TICK_NO
    }
}

/// Options of a lockstep master run (the simulator process).
#[derive(Debug, Clone)]
pub struct MasterOptions {
    /// Every stage process that must acknowledge each tick.
    pub participants: Vec<(u32, StageKind)>,
    /// Simulated end time (ns); the run also ends when the own stage reports `finished()`.
    pub end_ns: u64,
    /// Largest simulated step between ticks (ns).
    pub max_step_ns: u64,
    /// How long to wait for a missing acknowledgement before giving up.
    pub stall_timeout: Duration,
    /// Write a [`crate::lockstep::TickTrace`] of every tick to this file.
    pub tick_trace: Option<std::path::PathBuf>,
}

impl IpcHost {
    /// Runs the own stage as the lockstep master: at each tick time the own stage is activated
    /// first (it sees what was sent before `t`), then the tick is published and every participant
    /// acknowledges; time advances to the earliest wake-up. A termination request (SIGTERM) ends
    /// the run early with a shutdown tick, so every participant exits cleanly.
    pub fn run_master(mut self, options: MasterOptions) -> Result<crate::lockstep::MasterReport, crate::lockstep::LockstepError> {
        use crate::lockstep::{next_tick_ns, LockstepError, LockstepMaster, MasterReport, TickTrace};
        let mut trace = options.tick_trace.as_deref().map(TickTrace::create).transpose()?;
        let mut master = LockstepMaster::new(&self.node, options.participants.iter().copied(), options.stall_timeout)?;
        self.stage.link_peers(&mut |agent, kind| master.report_links_of(agent, kind));
        master.tick(&self.node, 0, false, &[])?; // start barrier: everyone attached
        if let Some(trace) = trace.as_mut() {
            trace.start();
        }
        let mut now = 0u64;
        let mut terminated = false;
        loop {
            let activate_started = std::time::Instant::now();
            let (_, own_published) = self.activate(now, Some(now))?;
            let activate_ns = activate_started.elapsed().as_nanos() as u64;
            self.stage.link_writes(&mut |agent, kind| master.wake_for_link(agent, kind));
            self.publish_health(now, health_state::READY);
            let own_published = self.published_service_ids(own_published);
            let outcome = match master.tick(&self.node, now, false, &own_published) {
                Ok(o) => o,
                Err(LockstepError::Terminated) => {
                    terminated = true;
                    break;
                }
                Err(e) => return Err(e),
            };
            if let Some(trace) = trace.as_mut() {
                trace.record(&master, now, activate_ns, &outcome);
            }
            if self.node.wait(Duration::ZERO).is_err() {
                terminated = true;
                break;
            }
            if self.stage.finished() || now >= options.end_ns {
                break;
            }
            now = next_tick_ns(now, self.stage.next_wakeup_ns(), outcome.next_wakeup_ns, options.max_step_ns)
                .min(options.end_ns.max(now + 1));
        }
        let shutdown_at = now + 1;
        // Participants may already be gone after a termination request; do not wait long for them.
        let _ = master.tick(&self.node, shutdown_at, true, &[]);
        if let Some(trace) = trace.as_mut() {
            trace.finish();
        }
        Ok(MasterReport { ticks: master.next_seq(), end_ns: now, slow_ticks: master.slow_ticks, terminated })
    }
}

/// Why [`IpcHost::wait_and_activate`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WallOutcome {
    /// SIGTERM / SIGINT.
    Terminated,
    /// The stage's wake descriptors changed: watch the new set.
    DescriptorsChanged,
}

/// A raw descriptor attached to a WaitSet without owning it.
#[derive(Debug)]
struct DescriptorAttachment(FileDescriptor);

impl FileDescriptorBased for DescriptorAttachment {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.0
    }
}
impl SynchronousMultiplexing for DescriptorAttachment {}

/// Convenience for tools and tests: a typed publisher with its notifier on any topic.
pub struct TopicPublisher<T: Topic> {
    inner: TypedOutput<T>,
}

impl<T: Topic> TopicPublisher<T> {
    /// Opens the topic of `agent` on `node` and creates a publisher.
    pub fn new(node: &Node<Ipc>, agent: u32) -> Result<Self, HostError> {
        Ok(Self { inner: TypedOutput::open(node, agent)? })
    }
    /// Publishes a message written by `fill`, stamping `sent_ns` and `epoch`.
    pub fn publish(&mut self, sent_ns: u64, epoch: u32, fill: impl FnOnce(&mut T::Msg)) -> Result<(), PublishError> {
        let mut fill = Some(fill);
        self.inner
            .publish(sent_ns, epoch, &mut |any| {
                if let (Some(m), Some(f)) = (any.downcast_mut::<T::Msg>(), fill.take()) {
                    f(m)
                }
            })
            .map(|_origin_ns| ())
    }
    /// Lets late subscribers receive history now.
    pub fn update_connections(&self) {
        self.inner.update_connections();
    }
}

/// Convenience for tools and tests: a typed subscriber with its listener on any topic.
pub struct TopicSubscriber<T: Topic> {
    inner: TypedInput<T>,
    recorder: HealthRecorder,
}

impl<T: Topic> TopicSubscriber<T> {
    /// Opens the topic of `agent` on `node` and creates a subscriber.
    pub fn new(node: &Node<Ipc>, agent: u32) -> Result<Self, HostError> {
        Ok(Self { inner: TypedInput::open(node, agent)?, recorder: HealthRecorder::default() })
    }
    /// The wake-up listener.
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.inner.listener
    }
    /// Blocks up to `timeout` for a wake-up, consuming it.
    pub fn wait(&self, timeout: Duration) -> bool {
        let mut woke = false;
        let _ = self.inner.listener.timed_wait(|_| woke = true, timeout);
        woke
    }
    /// Calls `f` with every received message (all epochs ≥ the newest seen), in delivery order.
    pub fn drain(&mut self, mut f: impl FnMut(&T::Msg)) {
        let recorder = &mut self.recorder;
        self.inner.take(
            0,
            None,
            &mut |any| {
                if let Some(m) = any.downcast_ref::<T::Msg>() {
                    f(m)
                }
            },
            recorder,
        );
    }
}

/// Creates a plain node for tools and tests under the given prefix.
pub fn tool_node(name: &str, iox_prefix: Option<&str>) -> Result<Node<Ipc>, HostError> {
    let config = crate::iox::config(iox_prefix)?;
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| HostError::Node { name: name.into(), reason: format!("{e:?}") })?)
        .config(&config)
        .create::<Ipc>()
        .map_err(|e| HostError::Node { name: name.into(), reason: format!("{e:?}") })
}

#[allow(unused)]
fn _assert_any_message_object_safe(_: &dyn AnyMessage) {}

/// The stage kind of an ack, if valid.
pub fn ack_stage(ack: &TickAck) -> Option<StageKind> {
    StageKind::from_code(ack.stage)
}
