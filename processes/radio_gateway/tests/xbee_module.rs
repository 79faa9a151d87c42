//! The XBee link against a simulated module: the start check of its settings (AT `AP`, `NP`),
//! transmit failures reported by the module (0x74, payload too large) and every link counter
//! in the stage's `Health`.
//!
//! The simulated module answers as Digi's API reference describes: a local AT Command (0x08)
//! with an AT Command Response (0x88: frame id, command, status, value, numbers big-endian), a
//! Transmit Request (0x10) with a Transmit Status (0x8B: frame id, 0xFFFE, retries, delivery
//! status, discovery status), escaping in API mode 2, none in API mode 1, and nothing at all in
//! transparent mode (AP=0), where API frames are only data to send.

mod common;
use common::pty_pair;
use ipc_types::{MeasurementTopic, StageKind, VehicleStateTopic, MEASUREMENT_COMPENSATED};
use radio_gateway::link::{open_serial, LinkError, XbeeLink};
use radio_gateway::stage::{open_link, LinkAdapter, LinkConfig, RadioGatewayStage};
use radio_gateway::xbee::{encode_api_frame, XbeeDecoder, XbeeFrame, API_AT_COMMAND, DELIVERY_PAYLOAD_TOO_LARGE};
use radio_gateway::Config;
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};
use std::cell::RefCell;
use std::collections::{BTreeMap, VecDeque};
use std::io::{ErrorKind, Read, Write};
use std::rc::Rc;
use std::time::Duration;

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;
const KEY: &[u8] = b"xbee module test team key 32 by!";

/// A simulated XBee: host bytes in, the module's answers out.
struct Module {
    /// `AP`: 0 transparent (never answers), 1 API, 2 API escaped.
    api_mode: u8,
    /// `NP` as the module reports it.
    max_payload: u16,
    /// Largest RF payload it actually sends; longer ones get delivery status 0x74.
    sends_up_to: usize,
    decoder: XbeeDecoder,
    to_host: VecDeque<u8>,
    /// RF payloads it sent.
    transmitted: Vec<Vec<u8>>,
}

impl Module {
    fn new(api_mode: u8, max_payload: u16, sends_up_to: usize) -> Self {
        Self {
            api_mode,
            max_payload,
            sends_up_to,
            decoder: XbeeDecoder::new(1024, u64::MAX),
            to_host: VecDeque::new(),
            transmitted: Vec::new(),
        }
    }

    fn answer(&mut self, frame_data: &[u8]) {
        if self.api_mode == 2 {
            let mut out = Vec::new();
            encode_api_frame(frame_data, &mut out).expect("short frame");
            self.to_host.extend(out);
        } else {
            // API mode 1: the same frame without escapes
            let length = u16::try_from(frame_data.len()).expect("short frame").to_be_bytes();
            let sum = frame_data.iter().fold(0u8, |s, &b| s.wrapping_add(b));
            self.to_host.extend([0x7E, length[0], length[1]]);
            self.to_host.extend(frame_data);
            self.to_host.push_back(0xFF - sum);
        }
    }

    fn receive_from_host(&mut self, bytes: &[u8]) {
        if self.api_mode == 0 {
            return;
        }
        let mut frames = Vec::new();
        self.decoder.push(bytes, 0, &mut frames);
        for frame in frames {
            match frame {
                XbeeFrame::TransmitRequest { frame_id, rf_data, .. } => {
                    let status = if rf_data.len() > self.sends_up_to { DELIVERY_PAYLOAD_TOO_LARGE } else { 0 };
                    if status == 0 {
                        self.transmitted.push(rf_data);
                    }
                    if frame_id != 0 {
                        self.answer(&[0x8B, frame_id, 0xFF, 0xFE, 0, status, 0]);
                    }
                }
                XbeeFrame::Other { api_id: API_AT_COMMAND, data } if data.len() >= 3 => {
                    let (frame_id, command) = (data[0], [data[1], data[2]]);
                    let (status, value) = match &command {
                        b"AP" => (0, vec![self.api_mode]),
                        b"NP" => (0, self.max_payload.to_be_bytes().to_vec()),
                        _ => (2, Vec::new()),
                    };
                    let mut response = vec![0x88, frame_id, command[0], command[1], status];
                    response.extend(value);
                    self.answer(&response);
                }
                _ => {}
            }
        }
    }
}

/// The module as the host's serial port (in memory).
#[derive(Clone)]
struct SimulatedPort(Rc<RefCell<Module>>);

impl Read for SimulatedPort {
    fn read(&mut self, buffer: &mut [u8]) -> std::io::Result<usize> {
        let mut module = self.0.borrow_mut();
        if module.to_host.is_empty() {
            return Err(ErrorKind::WouldBlock.into());
        }
        let n = buffer.len().min(module.to_host.len());
        for (slot, byte) in buffer.iter_mut().zip(module.to_host.drain(..n)) {
            *slot = byte;
        }
        Ok(n)
    }
}

impl Write for SimulatedPort {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0.borrow_mut().receive_from_host(bytes);
        Ok(bytes.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

fn port(module: Module) -> (SimulatedPort, Rc<RefCell<Module>>) {
    let shared = Rc::new(RefCell::new(module));
    (SimulatedPort(shared.clone()), shared)
}

#[test]
fn the_start_check_accepts_api_mode_2_and_refuses_anything_else_with_what_to_change() {
    let timeout = Duration::from_millis(100);
    let (p, _) = port(Module::new(2, 256, 256));
    let settings = XbeeLink::new(p, 256, 50 * MS).check_module(timeout).expect("a module in API mode 2 with NP 256");
    assert_eq!((settings.api_mode, settings.max_payload_bytes), (2, 256));

    let (p, _) = port(Module::new(1, 256, 256));
    let error = XbeeLink::new(p, 256, 50 * MS).check_module(timeout).unwrap_err();
    assert!(matches!(error, LinkError::WrongApiMode(1)), "{error}");
    assert!(error.to_string().contains("AP=1") && error.to_string().contains("AP=2"), "{error}");

    let (p, _) = port(Module::new(0, 256, 256));
    let error = XbeeLink::new(p, 256, 50 * MS).check_module(timeout).unwrap_err();
    assert!(matches!(error, LinkError::NoAtResponse { .. }), "{error}");
    assert!(error.to_string().contains("transparent"), "{error}");

    let (p, _) = port(Module::new(2, 100, 100));
    let error = XbeeLink::new(p, 256, 50 * MS).check_module(timeout).unwrap_err();
    assert!(matches!(error, LinkError::PayloadLimit { module: 100, configured: 256 }), "{error}");
}

/// The real start path: `open_link` on a serial device (one end of a pty pair) whose other end
/// is the simulated module. A module in API mode 1 is refused before the stage runs.
#[test]
fn open_link_refuses_an_xbee_in_api_mode_1() {
    for (api_mode, accepted) in [(1u8, false), (2, true)] {
        let (socat, host_end, module_end) = pty_pair();
        let mut module_port = open_serial(&module_end, 115_200).expect("open the module's end");
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop_module = stop.clone();
        let module = std::thread::spawn(move || {
            let mut module = Module::new(api_mode, 256, 256);
            let mut buffer = [0u8; 256];
            while !stop_module.load(std::sync::atomic::Ordering::Relaxed) {
                match module_port.read(&mut buffer) {
                    Ok(n) if n > 0 => module.receive_from_host(&buffer[..n]),
                    _ => {}
                }
                let answer: Vec<u8> = module.to_host.drain(..).collect();
                if !answer.is_empty() {
                    module_port.write_all(&answer).expect("answer the host");
                }
            }
        });
        let config = LinkConfig::Xbee { device: host_end.clone(), baud_rate: 115_200, inter_byte_timeout_s: 0.05 };
        let result = open_link(&config, 0, 256);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        module.join().expect("module thread");
        drop(socat);
        match (result, accepted) {
            (Ok(_), true) => {}
            (Err(error), false) => {
                let text = error.to_string();
                assert!(text.contains("AP=1") && text.contains(&host_end), "{text}");
            }
            (Ok(_), false) => panic!("a module in API mode 1 was accepted"),
            (Err(error), true) => panic!("a module in API mode 2 was refused: {error}"),
        }
    }
}

/// Publishes agent 0's vehicle state at 50 Hz and a MOX measurement at 2 Hz until 10 s.
struct Robot {
    state: Output<VehicleStateTopic>,
    measurement: Output<MeasurementTopic>,
    next_ns: u64,
}

impl Stage for Robot {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        while self.next_ns <= ctx.now_ns() && self.next_ns <= 10 * S {
            let t = self.next_ns;
            ctx.publish(self.state, |m| {
                m.header.seq = t / (20 * MS);
                m.header.stamp_ns = t;
                m.position_m = [t as f64 * 1e-9, 1.0, 2.0];
            })?;
            if t > 0 && t.is_multiple_of(500 * MS) {
                ctx.publish(self.measurement, |m| {
                    m.header.seq = t / (10 * MS);
                    m.header.stamp_ns = t;
                    m.header.origin_ns = t;
                    m.sensor_kind = 1;
                    m.flags = MEASUREMENT_COMPENSATED;
                    m.value = 1.0;
                    m.sample_rate_hz = 2.0;
                })?;
            }
            self.next_ns += 20 * MS;
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        (self.next_ns <= 10 * S).then_some(self.next_ns)
    }
}

/// A module that sends state-only frames (60 bytes) but answers 0x74 to longer ones: each
/// refused frame is counted as failed and in `xbee_payload_too_large`, and `frames_sent` counts
/// only what the module sent. Every counter of the stage, the link's included, fits in Health.
#[test]
fn frames_the_module_refuses_as_too_large_are_counted_and_not_counted_as_sent() {
    let (p, module) = port(Module::new(2, 256, 60));
    let link = LinkAdapter::new(XbeeLink::new(p, 256, 50 * MS), None);
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let robot = Robot { state: ports.output::<VehicleStateTopic>(0), measurement: ports.output::<MeasurementTopic>(0), next_ns: 0 };
    host.add(Box::new(robot), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = RadioGatewayStage::new_with_link(Config::default(), 0, KEY, &mut ports, Box::new(link)).expect("stage");
    runtime::health::check_stage_counters(&stage).expect("every counter fits in Health");
    host.add(Box::new(stage), ports, 0);
    host.run(0, 12 * S, 100 * MS, |_, _| true).expect("run");

    let mut c = BTreeMap::new();
    host.stages().nth(1).expect("the gateway").counters(&mut |name, value| {
        c.insert(name, value);
    });
    let transmitted = module.borrow().transmitted.len() as u64;
    assert!(c["frames_failed"] > 0, "{c:?}");
    assert!(transmitted > 0, "state-only frames fit");
    assert_eq!(c["xbee_payload_too_large"], c["frames_failed"], "{c:?}");
    assert_eq!(c["xbee_transmit_failures"], c["frames_failed"]);
    assert_eq!(c["frames_sent"], transmitted, "{c:?}");
    let sent_bytes: u64 = module.borrow().transmitted.iter().map(|f| f.len() as u64).sum();
    assert_eq!(c["bytes_sent"], sent_bytes);
    for name in ["xbee_checksum_errors", "xbee_resyncs", "xbee_timeouts", "xbee_malformed", "unpublished_team_records"] {
        assert_eq!(c.get(name), Some(&0), "{name} exported");
    }
}
