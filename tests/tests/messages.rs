//! Every message type crosses a real process boundary through iceoryx2 and arrives
//! bit-identical (but for `sent_ns`, which each publisher stamps).

mod support;

use ipc_types::*;
use rand::{RngCore, SeedableRng};
use runtime::ipc::{TopicPublisher, TopicSubscriber};
use std::time::{Duration, Instant};

const SENT_NS_BYTES: core::ops::Range<usize> = 32..40;

fn random_message<M: Message>(rng: &mut rand_chacha::ChaCha8Rng) -> Box<M> {
    let mut m = boxed_zeroed::<M>();
    // SAFETY: plain old data without padding: any bytes are a valid value.
    let bytes = unsafe { core::slice::from_raw_parts_mut(&mut *m as *mut M as *mut u8, core::mem::size_of::<M>()) };
    rng.fill_bytes(bytes);
    m.header_mut().epoch = 0;
    m
}

fn round_trip<T: Topic>(node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>, rng: &mut rand_chacha::ChaCha8Rng) {
    let mut publisher = TopicPublisher::<T>::new(node, 1).unwrap();
    let mut subscriber = TopicSubscriber::<T>::new(node, 2).unwrap();
    let sent = random_message::<T::Msg>(rng);
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut received: Option<Box<T::Msg>> = None;
    // Publish until the echo has connected to our publisher and answered.
    while received.is_none() && Instant::now() < deadline {
        let copy = *sent;
        publisher.publish(sent.header().sent_ns, 0, |m| *m = copy).unwrap();
        subscriber.wait(Duration::from_millis(50));
        subscriber.drain(|m| {
            let mut b = boxed_zeroed::<T::Msg>();
            *b = *m;
            received = Some(b);
        });
    }
    let received = received.unwrap_or_else(|| panic!("no echo of {}", T::NAME));
    let (a, b) = (as_bytes(&*sent), as_bytes(&*received));
    assert_eq!(a.len(), b.len());
    assert_eq!(a[..SENT_NS_BYTES.start], b[..SENT_NS_BYTES.start], "{} header differs", T::NAME);
    assert!(a[SENT_NS_BYTES.end..] == b[SENT_NS_BYTES.end..], "{} payload differs", T::NAME);
}

#[test]
fn every_message_type_arrives_bit_identical() {
    let prefix = runtime::iox::unique_prefix("msg");
    let mut echo = support::spawn_stage("echo", &prefix, &[]);
    let node = runtime::ipc::tool_node("message_test", Some(&prefix)).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    round_trip::<RawSensorTopic>(&node, &mut rng);
    round_trip::<MeasurementTopic>(&node, &mut rng);
    round_trip::<VehicleStateTopic>(&node, &mut rng);
    round_trip::<NeighborStateTopic>(&node, &mut rng);
    round_trip::<BeliefTopic>(&node, &mut rng);
    round_trip::<ClusteredBeliefTopic>(&node, &mut rng);
    round_trip::<EstimateTopic>(&node, &mut rng);
    round_trip::<MleOutTopic>(&node, &mut rng);
    round_trip::<WaypointsTopic>(&node, &mut rng);
    round_trip::<TrajectoryTopic>(&node, &mut rng);
    round_trip::<Ping64Topic>(&node, &mut rng);
    assert_eq!(support::terminate(&mut echo), Some(0), "echo did not exit cleanly on SIGTERM");
}
