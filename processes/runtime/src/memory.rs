//! The in-process host: many stages in one process over an in-memory bus, no iceoryx2, with the
//! same lockstep semantics as the process host (see the crate docs).

use crate::health::HealthRecorder;
use crate::lockstep::TickOutcome;
use crate::stage::{order_key, AnyMessage, Context, PortDeclarations, PublishError, Stage, StageError};
use ipc_types::{StageKind, Topic, NO_WAKEUP};
use std::any::Any;
use std::cell::RefCell;
use std::collections::{BTreeMap, VecDeque};
use std::marker::PhantomData;
use std::rc::Rc;

type Shared = Rc<dyn AnyMessage>;

#[derive(Default)]
struct Queue {
    items: VecDeque<Shared>,
    capacity: usize,
    overwritten: u64,
}

#[derive(Default)]
struct ServiceState {
    history: VecDeque<Shared>,
    history_capacity: usize,
    subscribers: Vec<Rc<RefCell<Queue>>>,
}

/// Sees every message published on an [`InProcess`] host, with its service name, after its
/// header is stamped (see [`InProcess::set_tap`]).
pub type Tap = Box<dyn FnMut(&str, &dyn AnyMessage)>;

/// The in-memory bus: one entry per service name, with iceoryx2's history and safe-overflow
/// buffer semantics.
#[derive(Default)]
struct Bus {
    services: BTreeMap<String, ServiceState>,
    /// The owner's view of every publish; not a subscriber, so no stage sees a reader more.
    tap: Option<Tap>,
}

impl Bus {
    fn subscribe(&mut self, name: &str, history: usize, buffer: usize) -> Rc<RefCell<Queue>> {
        let service = self.services.entry(name.to_string()).or_default();
        service.history_capacity = service.history_capacity.max(history);
        let mut queue = Queue { items: VecDeque::new(), capacity: buffer.max(1), overwritten: 0 };
        for m in &service.history {
            push_bounded(&mut queue, m.clone());
        }
        let queue = Rc::new(RefCell::new(queue));
        service.subscribers.push(queue.clone());
        queue
    }

    fn publish(&mut self, name: &str, history: usize, message: Shared) {
        if let Some(tap) = self.tap.as_mut() {
            tap(name, message.as_ref());
        }
        let service = self.services.entry(name.to_string()).or_default();
        service.history_capacity = service.history_capacity.max(history);
        for s in &service.subscribers {
            push_bounded(&mut s.borrow_mut(), message.clone());
        }
        if service.history_capacity > 0 {
            service.history.push_back(message);
            while service.history.len() > service.history_capacity {
                service.history.pop_front();
            }
        }
    }
}

fn push_bounded(queue: &mut Queue, message: Shared) {
    queue.items.push_back(message);
    while queue.items.len() > queue.capacity {
        queue.items.pop_front();
        queue.overwritten += 1;
    }
}

struct MemInput {
    queue: Rc<RefCell<Queue>>,
    pending: Vec<Shared>,
    highest_epoch: u32,
    topic_name: &'static str,
    /// Not a sampled input: a due message on it runs the stage.
    wakes: bool,
}

impl MemInput {
    /// Whether a message sent before `now_ns` waits here (one sent at `now_ns` is due only at
    /// a later tick, as in the process host).
    fn has_due(&self, now_ns: u64) -> bool {
        let due = |m: &Shared| m.header().sent_ns < now_ns;
        self.pending.iter().any(due) || self.queue.borrow().items.iter().any(due)
    }
}

struct MemOutput {
    service_name: String,
    topic_name: &'static str,
    history: usize,
    new_message: fn() -> Box<dyn AnyMessage>,
    /// Every message of this port still alive somewhere (queues, history, a stage's hands). One
    /// that only this list holds is refilled instead of allocating: a belief is 1.4 MB, and
    /// zeroing, filling and copying it into a fresh `Rc` at every update cost 20 % of a trial.
    recycled: Vec<Shared>,
}

/// Spare messages a port keeps for reuse beyond those in flight; more are freed.
const SPARE_MESSAGES_PER_PORT: usize = 2;

impl MemOutput {
    /// A message to fill: a spare one if no one else holds it, zeroed when small (as the process
    /// host's loan, see `ipc::ZEROED_PUBLISH_LIMIT_BYTES`), else a fresh zeroed one.
    fn loan(&mut self) -> Shared {
        if let Some(position) = self.recycled.iter().position(|m| Rc::strong_count(m) == 1) {
            let mut message = self.recycled.swap_remove(position);
            if let Some(m) = Rc::get_mut(&mut message) {
                if m.size_bytes() <= crate::ipc::ZEROED_PUBLISH_LIMIT_BYTES {
                    m.set_zero();
                }
                return message;
            }
        }
        Rc::from((self.new_message)())
    }

    /// Keeps `message` for reuse once every reader has dropped it.
    fn keep(&mut self, message: Shared) {
        self.recycled.push(message);
        let mut spare = 0;
        self.recycled.retain(|m| {
            let free = Rc::strong_count(m) == 1;
            spare += usize::from(free);
            !free || spare <= SPARE_MESSAGES_PER_PORT
        });
    }
}

struct Hosted {
    stage: Box<dyn Stage>,
    inputs: Vec<MemInput>,
    outputs: Vec<MemOutput>,
    recorder: HealthRecorder,
    epoch: u32,
    /// The robot of the stage's first per-robot port (trace labels only; -1 for none).
    agent: i64,
    /// Activated at least once (every stage runs at the first tick).
    activated: bool,
    /// Another stage writes this stage's external link and reports it ([`Stage::link_peers`]).
    link_reported: bool,
    /// That stage wrote to the link since this one last ran ([`Stage::link_writes`]).
    link_written: bool,
    /// CPU time of the calling thread spent in this stage's activations (ns).
    cpu_ns: u64,
}

impl Hosted {
    /// Whether this is the stage `kind` of robot `agent`.
    fn is(&self, agent: u32, kind: StageKind) -> bool {
        self.agent == i64::from(agent) && self.stage.kind() == kind
    }

    /// The process host's rule (`lockstep::LockstepMaster`): a stage runs at its first tick,
    /// while it needs every tick (or polls a link no stage reports), when its link was written,
    /// and when a waking input has a due message or its timer or soft timer is due.
    fn runs_at(&self, now_ns: u64) -> bool {
        !self.activated
            || self.link_written
            || self.stage.needs_every_tick()
            || (self.stage.polls_links() && !self.link_reported)
            || self.stage.next_wakeup_ns().is_some_and(|w| w <= now_ns)
            || self.stage.soft_wakeup_ns().is_some_and(|w| w <= now_ns)
            || self.inputs.iter().any(|i| i.wakes && i.has_due(now_ns))
    }
}

/// The agent in a per-robot service name `demait/<agent>/<topic>`.
fn service_agent(service_name: &str) -> Option<u32> {
    service_name.strip_prefix("demait/")?.split('/').next()?.parse().ok()
}

struct MemContext<'a> {
    now_ns: u64,
    epoch: u32,
    bus: &'a RefCell<Bus>,
    inputs: &'a mut [MemInput],
    outputs: &'a mut [MemOutput],
    recorder: &'a mut HealthRecorder,
    published: &'a mut u32,
}

fn take_due(input: &mut MemInput, now_ns: u64, due_before_ns: Option<u64>, recorder: &mut HealthRecorder, f: &mut dyn FnMut(&dyn Any)) {
    input.pending.extend(input.queue.borrow_mut().items.drain(..));
    if input.pending.is_empty() {
        return;
    }
    let newest = input.pending.iter().map(|m| m.header().epoch).max().unwrap_or(0);
    input.highest_epoch = input.highest_epoch.max(newest);
    let epoch = input.highest_epoch;
    let before = input.pending.len();
    input.pending.retain(|m| m.header().epoch >= epoch);
    recorder.count("stale_epoch_dropped", (before - input.pending.len()) as u64);
    input.pending.sort_by_key(|m| order_key(m.header()));
    let mut kept = Vec::with_capacity(input.pending.len());
    for message in input.pending.drain(..) {
        let header = *message.header();
        if due_before_ns.is_some_and(|t| header.sent_ns >= t) {
            kept.push(message);
            continue;
        }
        recorder.record_input(input.topic_name, now_ns.saturating_sub(header.sent_ns));
        f(message.as_any());
    }
    input.pending = kept;
}

impl Context for MemContext<'_> {
    fn now_ns(&self) -> u64 {
        self.now_ns
    }
    fn take_erased(&mut self, index: usize, f: &mut dyn FnMut(&dyn Any)) {
        if let Some(input) = self.inputs.get_mut(index) {
            take_due(input, self.now_ns, Some(self.now_ns), self.recorder, f);
        }
    }
    fn publish_erased(&mut self, index: usize, fill: &mut dyn FnMut(&mut dyn Any)) -> Result<(), PublishError> {
        let output = self.outputs.get_mut(index).ok_or(PublishError::UnknownPort(index))?;
        let mut message = output.loan();
        let Some(slot) = Rc::get_mut(&mut message) else {
            // loan() hands out only messages no one else holds.
            return Err(PublishError::Loan { service: output.service_name.clone(), reason: "message still shared".into() });
        };
        fill(slot.as_any_mut());
        let header = slot.header_mut();
        header.sent_ns = self.now_ns;
        header.epoch = self.epoch;
        // origin 0 means "not set" (no sensor sample at exactly the mission epoch).
        let origin_ns = header.origin_ns;
        if origin_ns != 0 && origin_ns <= self.now_ns {
            self.recorder.record_output_age(output.topic_name, self.now_ns - origin_ns);
        }
        self.bus.borrow_mut().publish(&output.service_name, output.history, message.clone());
        output.keep(message);
        *self.published += 1;
        Ok(())
    }
    fn record_latency(&mut self, hop: &'static str, latency_ns: u64) {
        self.recorder.record(hop, latency_ns);
    }
    fn has_readers(&self, index: usize) -> bool {
        // Every stage is added before the first tick and nothing restarts in-process, so the
        // subscriber list (stages and probes) is final.
        self.outputs.get(index).is_some_and(|o| self.bus.borrow().services.get(&o.service_name).is_some_and(|s| !s.subscribers.is_empty()))
    }
}

/// Hosts several stages in this process, stepped in lockstep by the caller.
#[derive(Default)]
pub struct InProcess {
    bus: RefCell<Bus>,
    stages: Vec<Hosted>,
    activations: u64,
    /// The stages' [`Stage::link_peers`] were read (at the first tick).
    link_peers_read: bool,
    /// The time of the tick being run, or of the last one (see [`InProcess::tick_clock`]).
    tick_ns: Rc<std::cell::Cell<u64>>,
    /// The owner's readers without a probe ([`InProcess::add_reader`]).
    readers: Vec<Rc<RefCell<Queue>>>,
}

impl core::fmt::Debug for InProcess {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("InProcess").field("stages", &self.stages.len()).finish()
    }
}

impl InProcess {
    /// An empty host.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a stage with its declared ports. Stages are activated in the order they were added
    /// (the simulator first, as in the process host where it steps before publishing the tick).
    pub fn add(&mut self, stage: Box<dyn Stage>, ports: PortDeclarations, epoch: u32) {
        let mut bus = self.bus.borrow_mut();
        let inputs = ports
            .inputs
            .iter()
            .map(|p| MemInput {
                queue: bus.subscribe(&p.service_name, p.qos.history, p.qos.buffer),
                pending: Vec::new(),
                highest_epoch: 0,
                topic_name: p.topic_name,
                wakes: p.wakes,
            })
            .collect();
        let outputs = ports
            .outputs
            .iter()
            .map(|p| MemOutput {
                service_name: p.service_name.clone(),
                topic_name: p.topic_name,
                history: p.qos.history,
                new_message: p.new_message,
                recycled: Vec::new(),
            })
            .collect();
        // Every stage here runs on the caller's (simulated) clock.
        let recorder = HealthRecorder::new(ipc_types::latency_clock::SIMULATED);
        let agent = ports.outputs.iter().chain(ports.inputs.iter()).find_map(|p| service_agent(&p.service_name));
        let agent = agent.map_or(-1, i64::from);
        self.stages.push(Hosted {
            stage,
            inputs,
            outputs,
            recorder,
            epoch,
            agent,
            activated: false,
            link_reported: false,
            link_written: false,
            cpu_ns: 0,
        });
    }

    /// Activates the stages due at `now_ns` (each sees what was sent before `now_ns`): those
    /// that need every tick, and the others when they have a due input or timer.
    pub fn tick(&mut self, now_ns: u64) -> Result<TickOutcome, StageError> {
        self.tick_ns.set(now_ns);
        let mut outcome = TickOutcome { next_wakeup_ns: None, published: 0, notify_ns: 0, wait_ns: 0 };
        let mut link_writes: Vec<(u32, StageKind)> = Vec::new();
        if !self.link_peers_read {
            self.link_peers_read = true;
            let mut peers = Vec::new();
            for hosted in &self.stages {
                hosted.stage.link_peers(&mut |agent, kind| peers.push((agent, kind)));
            }
            for hosted in &mut self.stages {
                hosted.link_reported = peers.iter().any(|&(agent, kind)| hosted.is(agent, kind));
            }
        }
        for index in 0..self.stages.len() {
            let hosted = &mut self.stages[index];
            if !hosted.runs_at(now_ns) {
                if let Some(w) = hosted.stage.next_wakeup_ns().filter(|&w| w != NO_WAKEUP) {
                    outcome.next_wakeup_ns = Some(outcome.next_wakeup_ns.map_or(w, |o| o.min(w)));
                }
                continue;
            }
            hosted.activated = true;
            hosted.link_written = false;
            self.activations += 1;
            let mut published = 0;
            let _span = tracing::debug_span!("step", stage = %hosted.stage.kind().name(), agent = hosted.agent, now_ns).entered();
            let started = crate::clock::monotonic_ns();
            let cpu_started = crate::clock::thread_cpu_ns();
            let mut ctx = MemContext {
                now_ns,
                epoch: hosted.epoch,
                bus: &self.bus,
                inputs: &mut hosted.inputs,
                outputs: &mut hosted.outputs,
                recorder: &mut hosted.recorder,
                published: &mut published,
            };
            match hosted.stage.step(&mut ctx) {
                Ok(()) => {}
                Err(StageError::Publish(e)) => {
                    hosted.recorder.count("publish_failures", 1);
                    tracing::warn!(error = %e, "publish failed");
                }
                Err(e) => return Err(e),
            }
            // this host watches no stage descriptor: replaced ones may be closed at once
            hosted.stage.release_descriptors();
            hosted.recorder.record_compute(crate::clock::monotonic_ns().saturating_sub(started));
            hosted.cpu_ns += crate::clock::thread_cpu_ns().saturating_sub(cpu_started);
            outcome.published += published;
            if let Some(w) = hosted.stage.next_wakeup_ns().filter(|&w| w != NO_WAKEUP) {
                outcome.next_wakeup_ns = Some(outcome.next_wakeup_ns.map_or(w, |o| o.min(w)));
            }
            // Stages after this one read its link writes in this tick, as the process master's
            // participants do after its own step.
            link_writes.clear();
            hosted.stage.link_writes(&mut |agent, kind| link_writes.push((agent, kind)));
            for &(agent, kind) in &link_writes {
                self.mark_link_written(agent, kind);
            }
        }
        Ok(outcome)
    }

    /// Runs the stage `kind` of robot `agent` when it is next due to be considered in this tick
    /// or the next, as if a waking input had arrived (its link was written).
    fn mark_link_written(&mut self, agent: u32, kind: StageKind) {
        for hosted in &mut self.stages {
            if hosted.is(agent, kind) {
                hosted.link_written = true;
            }
        }
    }

    /// CPU time (ns) each stage's activations took on the thread that ran the ticks, in the order
    /// the stages were added: (robot or −1, stage, ns). Parallel work a stage hands to other
    /// threads is not in it (a campaign trial runs its stages' parallel kernels on its own thread).
    pub fn stage_cpu_ns(&self) -> impl Iterator<Item = (i64, StageKind, u64)> + '_ {
        self.stages.iter().map(|h| (h.agent, h.stage.kind(), h.cpu_ns))
    }

    /// Stage activations so far, summed over stages (each stage once per tick it ran).
    pub fn activations(&self) -> u64 {
        self.activations
    }

    /// Runs ticks from `start_ns` until `end_ns` or until the first stage (the simulator) reports
    /// `finished()`, advancing time exactly as the process master does
    /// ([`crate::lockstep::next_tick_ns`]). `after_tick` sees the time of each tick.
    pub fn run(
        &mut self,
        start_ns: u64,
        end_ns: u64,
        max_step_ns: u64,
        mut after_tick: impl FnMut(&mut Self, u64) -> bool,
    ) -> Result<u64, StageError> {
        let mut now = start_ns;
        loop {
            let outcome = self.tick(now)?;
            let keep_going = after_tick(self, now);
            let finished = self.stages.first().is_some_and(|h| h.stage.finished());
            if !keep_going || finished || now >= end_ns {
                return Ok(now);
            }
            let own = self.stages.first().and_then(|h| h.stage.next_wakeup_ns());
            now = crate::lockstep::next_tick_ns(now, own, outcome.next_wakeup_ns, max_step_ns).min(end_ns.max(now + 1));
        }
    }

    /// A reader of a topic for the host's owner (reports, tests); sees what is published after
    /// this call, plus the service's history.
    pub fn probe<T: Topic>(&self, agent: u32) -> Probe<T> {
        let name = ipc_types::service_name::<T>(agent);
        let queue = self.bus.borrow_mut().subscribe(&name, T::QOS.history, usize::MAX / 2);
        Probe { queue, _topic: PhantomData }
    }

    /// The time of the tick being run (or of the last one run): for an owner's view of what the
    /// stages do outside the bus, such as what a stage writes to its link during its step.
    pub fn tick_clock(&self) -> Rc<std::cell::Cell<u64>> {
        self.tick_ns.clone()
    }

    /// Calls `tap` with every message published from now on, in publish order, with its service
    /// name (a recorder's view of the bus). The tap is no subscriber: [`Context::has_readers`]
    /// and every queue are as without it, so tapping changes nothing a stage sees.
    pub fn set_tap(&mut self, tap: Tap) {
        self.bus.borrow_mut().tap = Some(tap);
    }

    /// Publishes `message` on `service_name` with its header as it is (no stamping): for a replay
    /// that feeds recorded messages, with their recorded send times, to the stages hosted here.
    /// Stages see it as any publish (due at the first tick after its `sent_ns`); the tap sees it.
    pub fn inject(&self, service_name: &str, message: Box<dyn AnyMessage>) {
        self.bus.borrow_mut().publish(service_name, 0, Rc::from(message));
    }

    /// Adds a reader of `service_name` that keeps only the newest message: the service then has
    /// a reader ([`Context::has_readers`]) as it had in a recorded mission, without a probe to
    /// drain.
    pub fn add_reader(&mut self, service_name: &str) {
        let queue = self.bus.borrow_mut().subscribe(service_name, 0, 1);
        self.readers.push(queue);
    }

    /// The services that have at least one reader (a stage's input, a probe, an
    /// [`add_reader`](Self::add_reader)), by name: what [`Context::has_readers`] answers true
    /// for.
    pub fn read_services(&self) -> Vec<String> {
        self.bus.borrow().services.iter().filter(|(_, s)| !s.subscribers.is_empty()).map(|(name, _)| name.clone()).collect()
    }

    /// Health counters and histograms of stage `index` (in the order stages were added): input
    /// hops and output ages in simulated time, compute time in wall-clock time. This host
    /// publishes no Health message; its owner reads the recorders here.
    pub fn recorder(&self, index: usize) -> Option<&HealthRecorder> {
        self.stages.get(index).map(|h| &h.recorder)
    }

    /// Every hosted stage with its recorder, in activation order.
    pub fn recorders(&self) -> impl Iterator<Item = (&dyn Stage, &HealthRecorder)> {
        self.stages.iter().map(|h| (h.stage.as_ref(), &h.recorder))
    }

    /// The hosted stages, in activation order.
    pub fn stages(&self) -> impl Iterator<Item = &dyn Stage> {
        self.stages.iter().map(|h| h.stage.as_ref())
    }
}

/// A reader of one topic of an [`InProcess`] host.
pub struct Probe<T: Topic> {
    queue: Rc<RefCell<Queue>>,
    _topic: PhantomData<fn() -> T>,
}

impl<T: Topic> Probe<T> {
    /// Calls `f` with every message published since the last drain, in publish order.
    pub fn drain(&mut self, mut f: impl FnMut(&T::Msg)) {
        let items: Vec<Shared> = self.queue.borrow_mut().items.drain(..).collect();
        for m in items {
            if let Some(message) = m.as_any().downcast_ref::<T::Msg>() {
                f(message)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::{Input, Output};
    use ipc_types::{Belief, BeliefTopic, Estimate, EstimateTopic, StageKind};

    type Log<T> = Rc<RefCell<Vec<T>>>;

    /// Publishes an estimate and a belief at every tick; writes the estimate's ESS only on odd
    /// ticks, so a reused message that was not zeroed would show the previous tick's value.
    struct Writer {
        estimate_out: Output<EstimateTopic>,
        belief_out: Output<BeliefTopic>,
        ticks: u64,
        wanted: Log<(bool, bool)>,
    }

    impl Stage for Writer {
        fn kind(&self) -> StageKind {
            StageKind::Estimator
        }
        fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
            self.ticks += 1;
            let t = self.ticks;
            self.wanted.borrow_mut().push((ctx.wanted(self.estimate_out), ctx.wanted(self.belief_out)));
            ctx.publish(self.estimate_out, |m: &mut Estimate| {
                m.header.seq = t;
                if t % 2 == 1 {
                    m.effective_sample_size = t as f64;
                }
            })?;
            ctx.publish(self.belief_out, |m: &mut Belief| {
                m.header.seq = t;
                m.particle_count = t as u32;
            })?;
            Ok(())
        }
    }

    /// Reads the estimates every third tick, so several wait in (and are held by) its queue.
    struct Reader {
        estimate_in: Input<EstimateTopic>,
        ticks: u64,
        seen: Log<(u64, f64)>,
    }

    impl Stage for Reader {
        fn kind(&self) -> StageKind {
            StageKind::WaypointOptimizer
        }
        fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
            self.ticks += 1;
            if self.ticks % 3 == 0 {
                let seen = self.seen.clone();
                ctx.take(self.estimate_in, |m| seen.borrow_mut().push((m.header.seq, m.effective_sample_size)));
            }
            Ok(())
        }
    }

    fn writer_host(with_reader: bool) -> (InProcess, Log<(bool, bool)>, Log<(u64, f64)>) {
        let mut host = InProcess::new();
        let (wanted, seen) = (Log::default(), Log::default());
        let mut ports = PortDeclarations::new();
        let writer = Writer { estimate_out: ports.output(0), belief_out: ports.output(0), ticks: 0, wanted: wanted.clone() };
        host.add(Box::new(writer), ports, 0);
        if with_reader {
            let mut ports = PortDeclarations::new();
            let reader = Reader { estimate_in: ports.input(0), ticks: 0, seen: seen.clone() };
            host.add(Box::new(reader), ports, 0);
        }
        (host, wanted, seen)
    }

    #[test]
    fn reused_messages_are_never_aliased_and_small_ones_start_zeroed() {
        let (mut host, _, seen) = writer_host(true);
        let mut beliefs = host.probe::<BeliefTopic>(0);
        let mut belief_seqs = Vec::new();
        for tick in 1..=30u64 {
            host.tick(tick * 1_000_000).expect("tick");
            if tick % 4 == 0 {
                // the probe holds beliefs across ticks too
                beliefs.drain(|m| belief_seqs.push((m.header.seq, m.particle_count)));
            }
        }
        beliefs.drain(|m| belief_seqs.push((m.header.seq, m.particle_count)));
        let want_beliefs: Vec<(u64, u32)> = (1..=30u64).map(|t| (t, t as u32)).collect();
        assert_eq!(belief_seqs, want_beliefs);
        // each estimate arrives with its own content: no later fill overwrote a queued one, and
        // an even tick's ESS is zero, not the previous odd tick's
        let seen = seen.borrow();
        assert!(seen.len() >= 20, "{seen:?}");
        assert!(seen.windows(2).all(|w| w[0].0 < w[1].0), "{seen:?}");
        for &(seq, ess) in seen.iter() {
            assert_eq!(ess, if seq % 2 == 1 { seq as f64 } else { 0.0 }, "seq {seq}");
        }
        // a few live copies per port, not one per tick
        let live: Vec<usize> = host.stages[0].outputs.iter().map(|o| o.recycled.len()).collect();
        assert!(live.iter().all(|&n| n <= 8), "{live:?}");
    }

    /// A link writer (the simulator's role): writes robot 1's controller link at the ticks in
    /// `write_at`, and reports that link as its peer when `reports`.
    struct LinkWriter {
        write_at: Vec<u64>,
        written_now: bool,
        reports: bool,
    }

    impl Stage for LinkWriter {
        fn kind(&self) -> StageKind {
            StageKind::Simulator
        }
        fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
            self.written_now = self.write_at.contains(&ctx.now_ns());
            Ok(())
        }
        fn link_peers(&self, out: &mut dyn FnMut(u32, StageKind)) {
            if self.reports {
                out(1, StageKind::Controller);
            }
        }
        fn link_writes(&self, out: &mut dyn FnMut(u32, StageKind)) {
            if self.written_now {
                out(1, StageKind::Controller);
            }
        }
    }

    /// A stage of robot 1 that polls a link and has a timer every 10 ticks; logs when it ran.
    struct LinkReader {
        _estimate_in: Input<EstimateTopic>,
        ran_at: Log<u64>,
    }

    impl Stage for LinkReader {
        fn kind(&self) -> StageKind {
            StageKind::Controller
        }
        fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
            self.ran_at.borrow_mut().push(ctx.now_ns());
            Ok(())
        }
        fn needs_every_tick(&self) -> bool {
            false
        }
        fn polls_links(&self) -> bool {
            true
        }
        fn next_wakeup_ns(&self) -> Option<u64> {
            let last = self.ran_at.borrow().last().copied().unwrap_or(0);
            Some((last / 10 + 1) * 10)
        }
    }

    fn link_host(reports: bool) -> Vec<u64> {
        let mut host = InProcess::new();
        let writer = LinkWriter { write_at: vec![3, 4, 17], written_now: false, reports };
        host.add(Box::new(writer), PortDeclarations::new(), 0);
        let ran_at = Log::default();
        let mut ports = PortDeclarations::new();
        let reader = LinkReader { _estimate_in: ports.input(1), ran_at: ran_at.clone() };
        host.add(Box::new(reader), ports, 0);
        for now in 1..=25u64 {
            host.tick(now).expect("tick");
        }
        let ran = ran_at.borrow().clone();
        ran
    }

    #[test]
    fn a_link_polling_stage_runs_at_its_peers_writes_only_when_they_are_reported() {
        // reported: the first tick, the writes (in the same tick, after the writer), the timer
        assert_eq!(link_host(true), vec![1, 3, 4, 10, 17, 20]);
        // not reported (a harness that writes the link itself): every tick, as a poller must
        assert_eq!(link_host(false), (1..=25).collect::<Vec<u64>>());
    }

    /// An event-driven stage with a soft timer 7 ns after each of its runs; logs when it ran.
    struct SoftSleeper {
        ran_at: Log<u64>,
    }

    impl Stage for SoftSleeper {
        fn kind(&self) -> StageKind {
            StageKind::RadioGateway
        }
        fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
            self.ran_at.borrow_mut().push(ctx.now_ns());
            Ok(())
        }
        fn needs_every_tick(&self) -> bool {
            false
        }
        fn soft_wakeup_ns(&self) -> Option<u64> {
            self.ran_at.borrow().last().map(|t| t + 7)
        }
    }

    #[test]
    fn a_soft_timer_runs_the_stage_at_the_next_tick_and_makes_none() {
        let mut host = InProcess::new();
        let ran_at = Log::default();
        host.add(Box::new(SoftSleeper { ran_at: ran_at.clone() }), PortDeclarations::new(), 0);
        for now in (5..=50u64).step_by(5) {
            let outcome = host.tick(now).expect("tick");
            assert_eq!(outcome.next_wakeup_ns, None, "a soft timer makes no tick");
        }
        // first tick 5; soft 12 → tick 15; 22 → 25; 32 → 35; 42 → 45
        assert_eq!(*ran_at.borrow(), vec![5, 15, 25, 35, 45]);
    }

    #[test]
    fn a_tap_sees_every_publish_and_is_no_reader() {
        let (mut host, wanted, _) = writer_host(false);
        let seen: Log<(String, u64, u64)> = Log::default();
        let log = seen.clone();
        host.set_tap(Box::new(move |service, m| log.borrow_mut().push((service.to_string(), m.header().seq, m.header().sent_ns))));
        host.tick(5).expect("tick");
        host.tick(9).expect("tick");
        // no stage reads either output, with the tap as without it
        assert_eq!(*wanted.borrow(), vec![(false, false), (false, false)]);
        let want = vec![
            ("demait/0/estimate".to_string(), 1, 5),
            ("demait/0/belief".to_string(), 1, 5),
            ("demait/0/estimate".to_string(), 2, 9),
            ("demait/0/belief".to_string(), 2, 9),
        ];
        assert_eq!(*seen.borrow(), want);
    }

    #[test]
    fn injected_messages_keep_their_header_and_an_added_reader_counts() {
        let (mut host, wanted, seen) = writer_host(true);
        // a reader's estimate input, fed from outside: due at the first tick after its send time
        let mut estimate = ipc_types::boxed_zeroed::<Estimate>();
        estimate.header.seq = 77;
        estimate.header.sent_ns = 4;
        estimate.effective_sample_size = 0.5;
        host.add_reader("demait/0/belief");
        host.inject("demait/0/estimate", estimate);
        for now in [4, 5, 6] {
            host.tick(now).expect("tick");
        }
        // the reader reads at its third tick (6), in delivery order: the writer's of tick 4
        // (seq 1), the injected one (sent at 4, seq 77), the writer's of tick 5
        assert_eq!(*seen.borrow(), vec![(1, 1.0), (77, 0.5), (2, 0.0)]);
        assert_eq!(*wanted.borrow(), vec![(true, true); 3]);
        assert_eq!(host.read_services(), vec!["demait/0/belief".to_string(), "demait/0/estimate".to_string()]);
    }

    #[test]
    fn readers_are_known_in_process() {
        let (mut host, wanted, _) = writer_host(true);
        host.tick(1).expect("tick");
        // the estimate has a reader, the belief none
        assert_eq!(*wanted.borrow(), vec![(true, false)]);
        let (mut host, wanted, _) = writer_host(false);
        let _report = host.probe::<BeliefTopic>(0);
        host.tick(1).expect("tick");
        // a probe (the mission's report) counts as a reader
        assert_eq!(*wanted.borrow(), vec![(false, true)]);
    }
}
