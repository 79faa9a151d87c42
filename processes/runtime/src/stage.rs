//! The contract between a stage and its host.

use ipc_types::{Header, Message, Qos, StageKind, Topic};
use std::any::Any;
use std::marker::PhantomData;

/// Handle of a declared input; `Copy`, stored in the stage.
pub struct Input<T: Topic> {
    pub(crate) index: usize,
    _topic: PhantomData<fn() -> T>,
}
impl<T: Topic> Clone for Input<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T: Topic> Copy for Input<T> {}
impl<T: Topic> core::fmt::Debug for Input<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Input({}#{})", T::NAME, self.index)
    }
}

/// Handle of a declared output; `Copy`, stored in the stage.
pub struct Output<T: Topic> {
    pub(crate) index: usize,
    _topic: PhantomData<fn() -> T>,
}
impl<T: Topic> Clone for Output<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T: Topic> Copy for Output<T> {}
impl<T: Topic> core::fmt::Debug for Output<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Output({}#{})", T::NAME, self.index)
    }
}

/// A message seen through its header, without knowing its type (hosts use it for ordering).
pub trait AnyMessage: Any {
    /// The common header.
    fn header(&self) -> &Header;
    /// The common header, mutable.
    fn header_mut(&mut self) -> &mut Header;
    /// As `Any`, to downcast.
    fn as_any(&self) -> &dyn Any;
    /// As `Any`, to downcast, mutable.
    fn as_any_mut(&mut self) -> &mut dyn Any;
    /// The message's size in bytes.
    fn size_bytes(&self) -> usize;
    /// Sets every byte to zero (a valid value of every message).
    fn set_zero(&mut self);
}

impl<T: Message> AnyMessage for T {
    fn header(&self) -> &Header {
        Message::header(self)
    }
    fn header_mut(&mut self) -> &mut Header {
        Message::header_mut(self)
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
    fn as_any_mut(&mut self) -> &mut dyn Any {
        self
    }
    fn size_bytes(&self) -> usize {
        core::mem::size_of::<T>()
    }
    fn set_zero(&mut self) {
        // SAFETY: every `Message` is PlainOldDataWithoutPadding + Zeroable: all-zero bytes are a
        // valid value, and writing them in place avoids a (possibly 1.4 MB) value on the stack.
        unsafe { core::ptr::write_bytes(self as *mut T, 0, 1) }
    }
}

/// The deterministic delivery order of messages on one port.
pub(crate) fn order_key(header: &Header) -> (u64, u32, u64, u64) {
    (header.sent_ns, header.agent, header.seq, header.stamp_ns)
}

/// What a host needs to know about one declared port.
pub(crate) struct PortSpec {
    pub(crate) service_name: String,
    pub(crate) qos: Qos,
    pub(crate) topic_name: &'static str,
    pub(crate) opener: Box<dyn crate::ipc::ErasedOpener>,
    pub(crate) new_message: fn() -> Box<dyn AnyMessage>,
    /// An arrival on this input wakes the stage (false: a [`PortDeclarations::sampled_input`]).
    pub(crate) wakes: bool,
    /// The robot of a per-robot topic; `None` for a team-wide one.
    pub(crate) agent: Option<u32>,
}

/// One declared port as a tool sees it (a stage graph, a listing): no iceoryx2 behind it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortInfo<'a> {
    /// The full service name (`demait/<agent>/<topic>`, or `demait/<topic>` when team-wide).
    pub service_name: &'a str,
    /// The topic part of the service name ([`Topic::NAME`]).
    pub topic_name: &'static str,
    /// The robot of a per-robot topic; `None` for a team-wide one.
    pub agent: Option<u32>,
    /// Whether an arrival wakes the stage: false for a [`PortDeclarations::sampled_input`],
    /// true for every other input and every output.
    pub wakes: bool,
}

impl PortSpec {
    fn info(&self) -> PortInfo<'_> {
        PortInfo { service_name: &self.service_name, topic_name: self.topic_name, agent: self.agent, wakes: self.wakes }
    }
}

fn new_boxed<T: Message>() -> Box<dyn AnyMessage> {
    ipc_types::boxed_zeroed::<T>()
}

/// The inputs and outputs a stage declares when it is built.
#[derive(Default)]
pub struct PortDeclarations {
    pub(crate) inputs: Vec<PortSpec>,
    pub(crate) outputs: Vec<PortSpec>,
}

impl PortDeclarations {
    /// No ports yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Declares an input: the topic `T` of robot `agent` (ignored for team-wide topics).
    pub fn input<T: Topic>(&mut self, agent: u32) -> Input<T> {
        self.inputs.push(Self::spec::<T>(agent));
        Input { index: self.inputs.len() - 1, _topic: PhantomData }
    }

    /// Declares an input whose arrivals do not wake the stage: it is read when the stage runs
    /// for another reason (a waking input, its timer). For state the stage only samples, such as
    /// the vehicle's 50 Hz telemetry in a planner that replans at 1 Hz; the stage must be content
    /// with what the port buffers meanwhile (its QoS `buffer`, oldest dropped first).
    pub fn sampled_input<T: Topic>(&mut self, agent: u32) -> Input<T> {
        self.inputs.push(PortSpec { wakes: false, ..Self::spec::<T>(agent) });
        Input { index: self.inputs.len() - 1, _topic: PhantomData }
    }

    /// Declares an output: the topic `T` of robot `agent`.
    pub fn output<T: Topic>(&mut self, agent: u32) -> Output<T> {
        self.outputs.push(Self::spec::<T>(agent));
        Output { index: self.outputs.len() - 1, _topic: PhantomData }
    }

    fn spec<T: Topic>(agent: u32) -> PortSpec {
        PortSpec {
            service_name: ipc_types::service_name::<T>(agent),
            qos: T::QOS,
            topic_name: T::NAME,
            opener: Box::new(crate::ipc::TypedOpener::<T>::new(agent)),
            new_message: new_boxed::<T::Msg>,
            wakes: true,
            agent: match T::SCOPE {
                ipc_types::Scope::Agent => Some(agent),
                ipc_types::Scope::Team => None,
            },
        }
    }

    /// The declared inputs, in declaration order.
    pub fn inputs(&self) -> impl Iterator<Item = PortInfo<'_>> {
        self.inputs.iter().map(PortSpec::info)
    }

    /// The declared outputs, in declaration order.
    pub fn outputs(&self) -> impl Iterator<Item = PortInfo<'_>> {
        self.outputs.iter().map(PortSpec::info)
    }

    /// Service names of the declared inputs, in declaration order.
    pub fn input_names(&self) -> Vec<String> {
        self.inputs.iter().map(|p| p.service_name.clone()).collect()
    }

    /// Service names of the declared outputs, in declaration order.
    pub fn output_names(&self) -> Vec<String> {
        self.outputs.iter().map(|p| p.service_name.clone()).collect()
    }
}

/// Why a publish failed (the host logs and counts it; the stage may go on).
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    /// No free sample to loan (all held by slow subscribers).
    #[error("cannot loan a sample on {service}: {reason}")]
    Loan {
        /// The service.
        service: String,
        /// The cause.
        reason: String,
    },
    /// The sample could not be delivered.
    #[error("cannot send on {service}: {reason}")]
    Send {
        /// The service.
        service: String,
        /// The cause.
        reason: String,
    },
    /// The port index does not belong to this stage.
    #[error("unknown output port {0}")]
    UnknownPort(usize),
}

/// Why a stage activation failed.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The stage cannot go on (the host exits non-zero and the supervisor restarts it).
    #[error("fatal: {0}")]
    Fatal(String),
    /// A publish failed.
    #[error(transparent)]
    Publish(#[from] PublishError),
}

/// What a stage sees of its host during one activation.
pub trait Context {
    /// Now, from the host's clock (simulated in lockstep, monotonic in flight).
    fn now_ns(&self) -> u64;
    /// Calls `f` with every pending message of input `index` that is due, in delivery order.
    fn take_erased(&mut self, index: usize, f: &mut dyn FnMut(&dyn Any));
    /// Loans a zeroed (or, for large messages, reused) message of output `index`, lets `fill`
    /// write it, stamps `sent_ns` and `epoch`, and publishes it.
    fn publish_erased(&mut self, index: usize, fill: &mut dyn FnMut(&mut dyn Any)) -> Result<(), PublishError>;
    /// Records a latency sample (ns) under a hop name in the stage's health histograms.
    fn record_latency(&mut self, hop: &'static str, latency_ns: u64);
    /// Whether anything can read output `index`, so a stage may skip computing a costly message
    /// no one wants. True unless the host knows better: the process host answers true, because a
    /// swapped-in reader may subscribe at any time and reads the service history.
    fn has_readers(&self, index: usize) -> bool {
        let _ = index;
        true
    }
}

impl<'a> dyn Context + 'a {
    /// Calls `f` with every due message of `input`, in delivery order.
    pub fn take<T: Topic>(&mut self, input: Input<T>, mut f: impl FnMut(&T::Msg)) {
        self.take_erased(input.index, &mut |any| {
            if let Some(message) = any.downcast_ref::<T::Msg>() {
                f(message)
            }
        })
    }

    /// The newest due message of `input` (older ones are consumed and dropped).
    pub fn take_latest<T: Topic>(&mut self, input: Input<T>) -> Option<Box<T::Msg>> {
        let mut latest: Option<Box<T::Msg>> = None;
        self.take_erased(input.index, &mut |any| {
            if let Some(message) = any.downcast_ref::<T::Msg>() {
                match latest.as_mut() {
                    Some(slot) => **slot = *message,
                    None => {
                        let mut b = ipc_types::boxed_zeroed::<T::Msg>();
                        *b = *message;
                        latest = Some(b);
                    }
                }
            }
        });
        latest
    }

    /// Whether anything can read `output` (see [`Context::has_readers`]).
    pub fn wanted<T: Topic>(&self, output: Output<T>) -> bool {
        self.has_readers(output.index)
    }

    /// Publishes on `output` a message written by `fill`.
    pub fn publish<T: Topic>(&mut self, output: Output<T>, fill: impl FnOnce(&mut T::Msg)) -> Result<(), PublishError> {
        let mut fill = Some(fill);
        self.publish_erased(output.index, &mut |any| {
            if let (Some(message), Some(fill)) = (any.downcast_mut::<T::Msg>(), fill.take()) {
                fill(message)
            }
        })
    }
}

/// A stage: a plain value the host activates.
pub trait Stage {
    /// Which stage this is (health, acks, logs).
    fn kind(&self) -> StageKind;
    /// One activation: take inputs, publish outputs. Called in flight whenever a waking input
    /// arrives, an external descriptor is readable, or the wake-up time passes. In lockstep at
    /// the ticks where the same holds (a waking input sent before the tick, or the wake-up time
    /// reached), at its first tick, and at every tick while
    /// [`needs_every_tick`](Self::needs_every_tick).
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError>;
    /// Whether, in lockstep, the stage must run at the next tick even with no waking input and
    /// no timer due. Asked after each activation. True (the default) for stages that poll links
    /// the message bus cannot see (MAVLink, radio) and for stages not checked for event-driven
    /// running; an event-driven stage answers false, except while it waits for a sampled input
    /// (it then runs at each tick until the input is there, as if that input woke it). A stage
    /// that answers false must change nothing in a `step` with nothing to take, and its
    /// `next_wakeup_ns` must name every time it needs to run.
    fn needs_every_tick(&self) -> bool {
        true
    }
    /// The next time (ns since mission epoch) the stage wants to run without new input.
    fn next_wakeup_ns(&self) -> Option<u64> {
        None
    }
    /// A timer that need not be met exactly, and may already be past: in flight it is a timer
    /// like [`next_wakeup_ns`](Self::next_wakeup_ns) but at least 1 ms ahead; in lockstep the
    /// stage runs at the first tick at or after it, and no tick is made for it. For work that may as well wait for the next tick
    /// (the simulator ticks at its physics rate anyway), so that the stage adds no ticks.
    fn soft_wakeup_ns(&self) -> Option<u64> {
        None
    }
    /// Raw descriptors (sockets, serial ports) whose readability should wake the stage in flight.
    /// Asked after every activation: the host watches the new set from then on.
    fn wake_descriptors(&self) -> Vec<i32> {
        Vec::new()
    }
    /// The host watches no descriptor that the last [`wake_descriptors`](Self::wake_descriptors)
    /// left out any more: a stage that replaced a port (a reopen) keeps the old one open until
    /// this call and closes it here. A descriptor closed while still registered in the host's
    /// WaitSet leaves a registration iceoryx2 cannot remove (`epoll` ENOENT), and its number may
    /// be reused by the new port, which would then never wake the stage.
    fn release_descriptors(&mut self) {}
    /// Counters for the health message: call `out(name, value)` for each.
    fn counters(&self, _out: &mut dyn FnMut(&'static str, u64)) {}
    /// Teammates' clocks as measured from their messages, for the health message (the radio
    /// gateway's): call `out` for each, in agent order.
    fn teammate_clocks(&self, _out: &mut dyn FnMut(ipc_types::TeammateClock)) {}
    /// Whether the stage reads an external link (MAVLink, radio) the message bus cannot see. In
    /// flight its [`wake_descriptors`](Self::wake_descriptors) wake it. In lockstep it runs at
    /// every tick, as if [`needs_every_tick`](Self::needs_every_tick), unless the lockstep
    /// master's own stage writes that link and reports it ([`link_peers`](Self::link_peers)):
    /// it then runs at the ticks where the master wrote to it ([`link_writes`](Self::link_writes)).
    /// A stage answering true must otherwise satisfy the contract of an event-driven stage.
    fn polls_links(&self) -> bool {
        false
    }
    /// For the lockstep master's own stage (the simulator): calls `out(agent, stage)` for each
    /// participant whose external link it alone writes and reports through
    /// [`link_writes`](Self::link_writes). Asked once, before the first tick.
    fn link_peers(&self, _out: &mut dyn FnMut(u32, StageKind)) {}
    /// For the lockstep master's own stage: calls `out(agent, stage)` for each link peer its
    /// last `step` wrote to. Lockstep runs them at this tick as if a waking input had arrived.
    fn link_writes(&self, _out: &mut dyn FnMut(u32, StageKind)) {}
    /// For the lockstep master's own stage (the simulator): true when the simulation is over.
    fn finished(&self) -> bool {
        false
    }
}
