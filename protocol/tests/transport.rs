//! Round trips over real iceoryx2 services (ipc: shared memory; one test
//! also on local::Service), the version check and run-id isolation.

use iceoryx2::prelude::*;
use protocol::PROTOCOL_VERSION;
use protocol::actor_to_replay::{TransitionHeader, flags};
use protocol::learner_to_replay::PriorityEntry;
use protocol::replay_to_learner::{BatchHeader, BatchViewMut};
use protocol::transport::{
    ActorHostLink, ActorLink, Delivery, LearnerLink, MAX_BATCH_CREDITS, RemoteActorsLink,
    ReplayLink, RunId, TransportError,
};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

fn run_id(tag: &str) -> RunId {
    static N: AtomicU32 = AtomicU32::new(0);
    RunId::new(&format!(
        "t{}-{}-{}",
        std::process::id(),
        tag,
        N.fetch_add(1, Ordering::Relaxed)
    ))
    .unwrap()
}

const W: u32 = 8;
const H: u32 = 6;

fn recv_transition<S: Service>(replay: &ReplayLink<S>) -> protocol::transport::TransitionSample<S> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(t) = replay.recv_transition().unwrap() {
            return t;
        }
        assert!(Instant::now() < deadline, "no transition arrived");
        replay.wait(Duration::from_millis(10)).unwrap();
    }
}

fn transition_round_trip<S: Service>() {
    let id = run_id("tr");
    let replay = ReplayLink::<S>::open(&id, 1 << 16).unwrap();
    let mut actor = ActorLink::<S>::open(&id, 7, (W, H, 3), Duration::from_secs(1)).unwrap();
    for step in 0..3u32 {
        let mut t = actor.loan().unwrap();
        for (i, b) in t.frame_mut().iter_mut().enumerate() {
            *b = (i as u32 + step) as u8;
        }
        let h = t.header_mut();
        h.step = step;
        h.episode_id = 4;
        h.flags = if step == 0 { flags::FIRST } else { 0 };
        h.action[0] = step as f32 * 0.5;
        h.action_dim = 9;
        h.sparse_reward = 1.0;
        assert_eq!(actor.publish(t).unwrap(), Delivery::Delivered);
    }
    for step in 0..3u32 {
        let t = recv_transition(&replay);
        let h = t.header();
        assert_eq!(h.protocol_version, PROTOCOL_VERSION);
        assert_eq!(h.actor_id, 7);
        assert_eq!(h.sequence, step as u64);
        assert_eq!(h.step, step);
        assert_eq!(h.incarnation, actor.incarnation());
        assert_eq!(h.action[0], step as f32 * 0.5);
        assert_eq!((h.frame_width, h.frame_height, h.frame_channels), (W, H, 3));
        assert_eq!(t.frame().len(), (W * H * 3) as usize);
        assert!(
            t.frame()
                .iter()
                .enumerate()
                .all(|(i, &b)| b == (i as u32 + step) as u8)
        );
    }
    assert_eq!(actor.counters().delivered, 3);
}

#[test]
fn transition_round_trip_ipc() {
    transition_round_trip::<ipc::Service>();
}

#[test]
fn transition_round_trip_local() {
    transition_round_trip::<local::Service>();
}

#[test]
fn no_replay_server_is_counted_not_an_error() {
    let id = run_id("norecv");
    let mut actor =
        ActorLink::<ipc::Service>::open(&id, 1, (W, H, 3), Duration::from_millis(50)).unwrap();
    let t = actor.loan().unwrap();
    assert_eq!(actor.publish(t).unwrap(), Delivery::NoReceiver);
    assert_eq!(actor.counters().dropped_no_receiver, 1);
}

#[test]
fn full_queue_backpressures_then_drops() {
    let id = run_id("bp");
    let replay = ReplayLink::<ipc::Service>::open(&id, 1 << 16).unwrap();
    let mut actor =
        ActorLink::<ipc::Service>::open(&id, 1, (W, H, 3), Duration::from_millis(20)).unwrap();
    // The subscriber connects when it first looks for data; it then never
    // reads, so the actor's queue fills.
    assert!(replay.recv_transition().unwrap().is_none());
    let mut outcomes = Vec::new();
    for _ in 0..protocol::transport::TRANSITION_QUEUE + 2 {
        let t = actor.loan().unwrap();
        outcomes.push(actor.publish(t).unwrap());
    }
    let delivered = outcomes
        .iter()
        .filter(|d| **d == Delivery::Delivered)
        .count();
    assert_eq!(delivered, protocol::transport::TRANSITION_QUEUE);
    assert_eq!(actor.counters().dropped_backpressure, 2);
}

#[test]
fn batch_priorities_and_params_round_trip() {
    let id = run_id("batch");
    let header = BatchHeader {
        batch_size: 4,
        n_step: 3,
        action_dim: 9,
        frame_width: W,
        frame_height: H,
        batch_seq: 11,
        ..Default::default()
    };
    let layout = header.layout();
    let replay = ReplayLink::<ipc::Service>::open(&id, layout.total_bytes).unwrap();
    let learner = LearnerLink::<ipc::Service>::open(&id, 4, 1024).unwrap();

    learner
        .request_batches(MAX_BATCH_CREDITS as u32, 0)
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    let credit = loop {
        if let Some(p) = replay.recv_priorities().unwrap() {
            break p;
        }
        assert!(Instant::now() < deadline);
        replay.wait(Duration::from_millis(10)).unwrap();
    };
    assert_eq!(credit.header().credits, MAX_BATCH_CREDITS as u32);
    assert!(credit.entries().is_empty());
    drop(credit);

    let mut loan = replay.loan_batch(header).unwrap();
    {
        let mut v = BatchViewMut::new(layout, loan.bytes_mut()).unwrap();
        v.keys.copy_from_slice(&[10, 20, 30, 40]);
        v.weights.copy_from_slice(&[1.0, 0.5, 0.25, 0.125]);
        v.steps.fill(3);
        v.last_flags.fill(0);
        v.actions.fill(0.1);
        v.sparse_rewards.fill(1.0);
        v.dense_rewards.fill(0.5);
        v.discounts.fill(1.0);
        v.d_scores.fill(0.7);
        v.frames.fill(0);
        v.frame_mut(3, 3).fill(200);
    }
    assert_eq!(replay.send_batch(loan).unwrap(), 1);

    let batch = learner
        .recv_batch(Duration::from_secs(10))
        .unwrap()
        .expect("batch");
    let v = batch.view().unwrap();
    assert_eq!(v.header.batch_seq, 11);
    assert_eq!(v.keys, &[10, 20, 30, 40]);
    assert_eq!(v.weights[3], 0.125);
    assert!(v.frame(3, 3).iter().all(|&b| b == 200));
    assert!(v.frame(3, 2).iter().all(|&b| b == 0));
    let entries: Vec<_> = v
        .keys
        .iter()
        .map(|&key| PriorityEntry {
            key,
            priority: key as f32,
            reserved: 0,
        })
        .collect();
    learner
        .send_priorities(v.header.batch_seq, &entries, 1, 1)
        .unwrap();
    drop(batch);
    let deadline = Instant::now() + Duration::from_secs(10);
    let update = loop {
        if let Some(p) = replay.recv_priorities().unwrap() {
            break p;
        }
        assert!(Instant::now() < deadline);
        replay.wait(Duration::from_millis(10)).unwrap();
    };
    assert_eq!(update.header().batch_seq, 11);
    assert_eq!(update.header().credits, 1);
    assert_eq!(update.entries(), entries.as_slice());

    // Parameters: an actor that connects after the publication still gets
    // the newest blob (history 1); older versions are skipped.
    for version in 1..=2u64 {
        let mut p = learner.loan_params(100).unwrap();
        p.blob_mut().fill(version as u8);
        learner.publish_params(p, version, 3, version * 10).unwrap();
    }
    let mut actor =
        ActorLink::<ipc::Service>::open(&id, 0, (W, H, 3), Duration::from_secs(1)).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    let params = loop {
        learner.update_connections().unwrap();
        if let Some(p) = actor.latest_params().unwrap() {
            break p;
        }
        assert!(Instant::now() < deadline);
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(params.header().param_version, 2);
    assert_eq!(params.header().layout_version, 3);
    assert_eq!(params.blob().len(), 100);
    assert!(params.blob().iter().all(|&b| b == 2));
    assert_eq!(
        params.blob().as_ptr() as usize % 8,
        0,
        "blob is 8-byte aligned"
    );
}

#[test]
fn protocol_version_mismatch_names_both_versions() {
    let id = run_id("ver");
    let _replay = ReplayLink::<ipc::Service>::open(&id, 1 << 12).unwrap();
    let err = match ActorLink::<ipc::Service>::open_with_version(
        &id,
        0,
        (W, H, 3),
        Duration::from_secs(1),
        PROTOCOL_VERSION + 41,
    ) {
        Err(e) => e,
        Ok(_) => panic!("a link of another protocol version must not open"),
    };
    assert!(
        matches!(err, TransportError::VersionMismatch { .. }),
        "{err}"
    );
    let text = err.to_string();
    assert!(
        text.contains(&format!("version {}", PROTOCOL_VERSION + 41)),
        "{text}"
    );
    assert!(
        text.contains(&format!("version {PROTOCOL_VERSION}")),
        "{text}"
    );
    assert!(text.contains("actor_to_replay"), "{text}");
}

#[test]
fn two_run_ids_do_not_see_each_other() {
    let a = run_id("isoA");
    let b = run_id("isoB");
    let replay_a = ReplayLink::<ipc::Service>::open(&a, 1 << 12).unwrap();
    let replay_b = ReplayLink::<ipc::Service>::open(&b, 1 << 12).unwrap();
    let mut actor_a =
        ActorLink::<ipc::Service>::open(&a, 0, (W, H, 3), Duration::from_secs(1)).unwrap();
    for _ in 0..5 {
        let t = actor_a.loan().unwrap();
        assert_eq!(actor_a.publish(t).unwrap(), Delivery::Delivered);
    }
    let mut got_a = 0;
    while got_a < 5 {
        let _ = recv_transition(&replay_a);
        got_a += 1;
    }
    replay_b.wait(Duration::from_millis(50)).unwrap();
    assert!(replay_b.recv_transition().unwrap().is_none());
}

#[test]
fn run_ids_are_validated() {
    assert!(RunId::new("run_1.a-b").is_ok());
    for bad in ["", "a/b", "with space", &"x".repeat(49)] {
        let e = RunId::new(bad).unwrap_err();
        assert!(e.to_string().contains("invalid run id"), "{e}");
    }
}

#[test]
fn header_defaults_are_sane() {
    let h = TransitionHeader::default();
    assert_eq!(h.protocol_version, PROTOCOL_VERSION);
    assert_eq!(h.discount, 1.0);
    assert!(h.d_score.is_nan());
}

/// iceoryx2 creates its global management segment with mode 0666: a node
/// takes the group and other bits off those of its user (and of its
/// prefix), and touches nothing else.
#[test]
fn global_segments_of_this_user_are_closed_to_others() {
    use std::os::unix::fs::PermissionsExt;
    let dir = std::env::temp_dir().join(format!("vima-global-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let make = |name: &str, mode: u32| {
        let path = dir.join(name);
        std::fs::write(&path, b"0123456789abcdef").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    };
    let global = make("iox2_9204dd_node.0_10_0.global_mgmt", 0o666);
    let data = make("iox2_0354a2_1584.data", 0o644);
    let foreign = make("other_9204dd_node.0_10_0.global_mgmt", 0o666);
    let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(
        protocol::transport::restrict_global_segments(&dir, "iox2_"),
        1
    );
    assert_eq!(mode(&global), 0o600);
    assert_eq!(mode(&data), 0o644, "only the global segment is changed");
    assert_eq!(
        mode(&foreign),
        0o666,
        "another prefix is another installation's"
    );
    assert_eq!(
        protocol::transport::restrict_global_segments(&dir, "iox2_"),
        0
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A transport error is typed per operation and keeps iceoryx2's own error
/// as its source: a third loan on an actor link (which allows two) is a
/// `Loan` error naming the service, whose source is iceoryx2's
/// `LoanError::ExceedsMaxLoans`.
#[test]
fn a_transport_error_keeps_the_iceoryx2_error_as_its_typed_source() {
    use std::error::Error;
    let id = run_id("typed");
    let mut actor =
        ActorLink::<local::Service>::open(&id, 0, (W, H, 3), Duration::from_millis(10)).unwrap();
    let _a = actor.loan().unwrap();
    let _b = actor.loan().unwrap();
    let err = match actor.loan() {
        Err(e) => e,
        Ok(_) => panic!("a third loan must fail"),
    };
    let TransportError::Loan { service, .. } = &err else {
        panic!("expected a Loan error, got {err:?}");
    };
    assert!(service.ends_with("actor_to_replay"), "{service}");
    let source = err.source().expect("a source");
    assert_eq!(
        source.downcast_ref::<iceoryx2::port::LoanError>(),
        Some(&iceoryx2::port::LoanError::ExceedsMaxLoans),
        "{source:?}"
    );
    // Printed as the binaries print errors: the operation, then the cause.
    let chain = format!("{err}: {source}");
    assert!(
        chain.contains("cannot loan") && chain.contains("ExceedsMaxLoans"),
        "{chain}"
    );
}

/// The bridge's two stand-ins, with two run ids as the two hosts: an
/// actor's transitions reach the other side's replay server with the header
/// its own link stamped (actor id, incarnation, sequence), and the other
/// side's learner's blob reaches the actor with its header unchanged.
#[test]
fn relayed_transitions_and_params_keep_their_headers() {
    let (learner_host, actor_host) = (run_id("relay-a"), run_id("relay-b"));
    let replay = ReplayLink::<ipc::Service>::open(&learner_host, 1 << 16).unwrap();
    let learner = LearnerLink::<ipc::Service>::open(&learner_host, 4, 1024).unwrap();
    let mut remote =
        RemoteActorsLink::<ipc::Service>::open(&learner_host, "bridge", Duration::from_secs(1))
            .unwrap();
    let bridge = ActorHostLink::<ipc::Service>::open(&actor_host, "bridge", 1024).unwrap();
    let mut actor =
        ActorLink::<ipc::Service>::open(&actor_host, 5, (W, H, 3), Duration::from_secs(1)).unwrap();
    for step in 0..3u32 {
        let mut t = actor.loan().unwrap();
        t.frame_mut().fill(step as u8 + 1);
        t.header_mut().step = step;
        assert_eq!(actor.publish(t).unwrap(), Delivery::Delivered);
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut relayed = 0;
    while relayed < 3 {
        assert!(Instant::now() < deadline, "the bridge got {relayed} of 3");
        match bridge.recv_transition().unwrap() {
            Some(t) => {
                let (h, frame) = (*t.header(), t.frame().to_vec());
                drop(t);
                assert_eq!(remote.forward(&h, &frame).unwrap(), Delivery::Delivered);
                relayed += 1;
            }
            None => {
                bridge.wait(Duration::from_millis(10)).unwrap();
            }
        }
    }
    assert_eq!(remote.actors(), 1);
    for step in 0..3u32 {
        let t = recv_transition(&replay);
        let h = t.header();
        assert_eq!((h.actor_id, h.sequence, h.step), (5, step as u64, step));
        assert_eq!(h.incarnation, actor.incarnation());
        assert!(t.frame().iter().all(|&b| b == step as u8 + 1));
    }

    let mut p = learner.loan_params(64).unwrap();
    p.blob_mut().fill(9);
    learner.publish_params(p, 4, 2, 40).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    let (h, blob) = loop {
        learner.update_connections().unwrap();
        if let Some(p) = remote.latest_params().unwrap() {
            break (*p.header(), p.blob().to_vec());
        }
        assert!(
            Instant::now() < deadline,
            "no blob on the learner host's side"
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(bridge.publish_params(&h, &blob).unwrap(), 1);
    let got = actor.latest_params().unwrap().expect("the relayed blob");
    assert_eq!(got.header().param_version, 4);
    assert_eq!(got.header().learner_incarnation, learner.incarnation());
    assert_eq!(got.blob(), &blob[..]);
}
