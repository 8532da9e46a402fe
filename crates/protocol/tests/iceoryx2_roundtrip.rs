//! Experiments establishing the iceoryx2 0.10.0 API we use (see docs/notes-iceoryx2.md).
//!
//! Every test runs under its own prefix so tests can run in parallel and never see another
//! stack. `ipc::Service` ports are not `Send` (single-threaded `Rc` inside), so each thread
//! creates its own node and ports, exactly like separate processes would.

mod common;

use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use shield_protocol::{
    EVENT_MEASUREMENT_READY, IsolatedDomain, OperatorAction, OperatorRequest, OperatorResponse,
    PlantMeasurement, QOS_LATEST, ResponseCode, SERVICE_COMMAND, SERVICE_MEASUREMENT,
    SERVICE_OPERATOR_REQUEST, ThrustCommand, check_schema, create_node, open_event,
    open_operator_service, open_pubsub,
};

fn node(config: &Config, name: &str) -> Node<ipc::Service> {
    NodeBuilder::new()
        .name(&NodeName::new(name).expect("node name"))
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .expect("node")
}

/// (a) publish-subscribe round trip between two threads, keep-newest semantics.
#[test]
fn pubsub_roundtrip_keeps_only_newest() {
    let domain = IsolatedDomain::new("pubsub").expect("domain");
    let config = domain.config().clone();
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (sent_tx, sent_rx) = mpsc::channel::<u64>();
    let (done_tx, done_rx) = mpsc::channel::<()>();

    let sub_config = config.clone();
    let subscriber_thread = thread::spawn(move || {
        let node = node(&sub_config, "sub");
        assert_eq!(node.signal_handling_mode(), SignalHandlingMode::Disabled);
        let service = node
            .service_builder(&ServiceName::new(SERVICE_MEASUREMENT).expect("name"))
            .publish_subscribe::<PlantMeasurement>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(2)
            .history_size(1)
            .max_publishers(1)
            .max_subscribers(8)
            .max_nodes(16)
            .open_or_create()
            .expect("service");
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .expect("subscriber");
        assert_eq!(subscriber.buffer_size(), 1);
        ready_tx.send(()).expect("ready");

        let last_seq = sent_rx.recv().expect("sent");
        // Five samples were sent into a buffer of one with safe overflow: only the newest.
        let sample = subscriber.receive().expect("receive").expect("a sample");
        let m: PlantMeasurement = *sample.payload();
        drop(sample);
        assert_eq!(m.seq, last_seq);
        assert_eq!(m, common::sample_measurement(last_seq));
        check_schema(m.schema_version).expect("schema");
        assert!(subscriber.receive().expect("receive").is_none());
        done_tx.send(()).expect("done");
    });

    let pub_config = config.clone();
    let publisher_thread = thread::spawn(move || {
        let node = node(&pub_config, "pub");
        let service = node
            .service_builder(&ServiceName::new(SERVICE_MEASUREMENT).expect("name"))
            .publish_subscribe::<PlantMeasurement>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(2)
            .history_size(1)
            .max_publishers(1)
            .max_subscribers(8)
            .max_nodes(16)
            .open_or_create()
            .expect("service");
        let publisher = service.publisher_builder().create().expect("publisher");
        ready_rx.recv().expect("subscriber ready");
        for seq in 1..=5 {
            let sample = publisher.loan_uninit().expect("loan");
            let sample = sample.write_payload(common::sample_measurement(seq));
            let delivered = sample.send().expect("send never blocks");
            assert_eq!(delivered, 1, "one subscriber connected");
        }
        // A second publisher is refused: the service is single-writer.
        assert!(service.publisher_builder().create().is_err());
        sent_tx.send(5).expect("sent");
        done_rx.recv().expect("done");
    });

    subscriber_thread.join().expect("subscriber thread");
    publisher_thread.join().expect("publisher thread");
}

/// Late joiner gets the last sample from the history (history_size 1).
#[test]
fn late_subscriber_gets_history_of_one() {
    let domain = IsolatedDomain::new("history").expect("domain");
    let config = domain.config().clone();
    let node = create_node(&config, "both").expect("node");
    let service = open_pubsub::<ThrustCommand>(&node, SERVICE_COMMAND, &QOS_LATEST).expect("svc");
    let publisher = service.publisher_builder().create().expect("publisher");
    for seq in 1..=3 {
        publisher
            .send_copy(ThrustCommand {
                seq,
                ..Default::default()
            })
            .expect("send");
    }
    let subscriber = service.subscriber_builder().create().expect("subscriber");
    // History is delivered when the publisher next updates its connections (on send) ...
    assert!(subscriber.receive().expect("receive").is_none());
    publisher
        .send_copy(ThrustCommand {
            seq: 4,
            ..Default::default()
        })
        .expect("send");
    // ... and the buffer of one keeps only the newest.
    let got = subscriber.receive().expect("receive").expect("sample");
    assert_eq!(got.seq, 4);
}

/// (b) event notifier/listener round trip with a timed wait in the listener.
#[test]
fn event_roundtrip_with_timed_wait() {
    let domain = IsolatedDomain::new("event").expect("domain");
    let config = domain.config().clone();
    let (ready_tx, ready_rx) = mpsc::channel::<()>();

    let l_config = config.clone();
    let listener_thread = thread::spawn(move || {
        let node = node(&l_config, "listener");
        let event = node
            .service_builder(&ServiceName::new(EVENT_MEASUREMENT_READY).expect("name"))
            .event()
            .max_notifiers(4)
            .max_listeners(4)
            .max_nodes(16)
            .open_or_create()
            .expect("event service");
        let listener = event.listener_builder().create().expect("listener");
        // Nothing pending: try_wait returns immediately with 0 notifications.
        assert_eq!(listener.try_wait(|_| {}).expect("try_wait"), 0);
        ready_tx.send(()).expect("ready");

        let start = Instant::now();
        let mut ids = Vec::new();
        let n = listener
            .timed_wait(
                |a| ids.push((a.id.as_value(), a.count)),
                Duration::from_secs(5),
            )
            .expect("timed_wait");
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "woken by the event"
        );
        assert!(n >= 1);
        assert_eq!(
            ids.first().map(|(id, _)| *id),
            Some(0),
            "default event id 0"
        );

        // timed_wait with nothing pending times out and returns 0.
        let start = Instant::now();
        let n = listener
            .timed_wait(|_| {}, Duration::from_millis(20))
            .expect("timed_wait");
        assert_eq!(n, 0);
        assert!(start.elapsed() >= Duration::from_millis(15));
    });

    let node = node(&config, "notifier");
    let event = open_event(&node, EVENT_MEASUREMENT_READY).expect("event service");
    let notifier = event.notifier_builder().create().expect("notifier");
    ready_rx.recv().expect("ready");
    let listeners = notifier.notify().expect("notify");
    assert_eq!(listeners, 1);
    listener_thread.join().expect("listener thread");
}

/// (c) request-response round trip; the server polls without blocking.
#[test]
fn request_response_roundtrip_nonblocking_server() {
    let domain = IsolatedDomain::new("reqres").expect("domain");
    let config = domain.config().clone();
    let (ready_tx, ready_rx) = mpsc::channel::<()>();

    let s_config = config.clone();
    let server_thread = thread::spawn(move || {
        let node = node(&s_config, "server");
        let service = node
            .service_builder(&ServiceName::new(SERVICE_OPERATOR_REQUEST).expect("name"))
            .request_response::<OperatorRequest, OperatorResponse>()
            .enable_safe_overflow_for_requests(true)
            .enable_safe_overflow_for_responses(true)
            .max_servers(1)
            .max_clients(4)
            .max_active_requests_per_client(4)
            .max_response_buffer_size(2)
            .max_nodes(16)
            .open_or_create()
            .expect("service");
        let server = service.server_builder().create().expect("server");
        // Non-blocking: nothing there yet.
        assert!(server.receive().expect("receive").is_none());
        ready_tx.send(()).expect("ready");

        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(active) = server.receive().expect("receive") {
                let req = *active.payload();
                check_schema(req.schema_version).expect("schema");
                assert_eq!(
                    OperatorAction::try_from(req.action),
                    Ok(OperatorAction::SetVelocity)
                );
                active
                    .send_copy(OperatorResponse {
                        request_id: req.request_id,
                        accepted: 1,
                        code: ResponseCode::Ok.as_u32(),
                        applied_value_mps: req.value_mps,
                        ..Default::default()
                    })
                    .expect("respond");
                // Keep `active` alive until the response is sent; dropping it ends the stream.
                break;
            }
            assert!(Instant::now() < deadline, "request arrived");
            thread::sleep(Duration::from_millis(1));
        }
    });

    let node = node(&config, "client");
    let service = open_operator_service(&node).expect("service");
    let client = service.client_builder().create().expect("client");
    ready_rx.recv().expect("ready");
    let pending = client
        .send_copy(OperatorRequest {
            request_id: 42,
            action: OperatorAction::SetVelocity.as_u32(),
            value_mps: 0.03,
            ..Default::default()
        })
        .expect("send request");

    let deadline = Instant::now() + Duration::from_secs(5);
    let response = loop {
        if let Some(r) = pending.receive().expect("receive response") {
            break *r.payload();
        }
        assert!(Instant::now() < deadline, "response arrived");
        thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(response.request_id, 42);
    assert_eq!(response.accepted, 1);
    assert_eq!(ResponseCode::try_from(response.code), Ok(ResponseCode::Ok));
    assert_eq!(response.applied_value_mps, 0.03);
    server_thread.join().expect("server thread");
}

/// Two stacks with different prefixes do not see each other's services.
#[test]
fn prefixes_isolate_stacks() {
    let domain_a = IsolatedDomain::new("isoa").expect("domain");
    let domain_b = IsolatedDomain::new("isob").expect("domain");
    let (a, b) = (domain_a.config().clone(), domain_b.config().clone());
    let node_a = create_node(&a, "a").expect("node a");
    let node_b = create_node(&b, "b").expect("node b");
    let svc_a =
        open_pubsub::<PlantMeasurement>(&node_a, SERVICE_MEASUREMENT, &QOS_LATEST).expect("svc a");
    let svc_b =
        open_pubsub::<PlantMeasurement>(&node_b, SERVICE_MEASUREMENT, &QOS_LATEST).expect("svc b");
    // Single-writer per stack, yet each stack has its own writer: they are separate services.
    let pub_a = svc_a.publisher_builder().create().expect("pub a");
    let _pub_b = svc_b.publisher_builder().create().expect("pub b");
    let sub_b = svc_b.subscriber_builder().create().expect("sub b");
    pub_a
        .send_copy(common::sample_measurement(1))
        .expect("send a");
    assert!(sub_b.receive().expect("receive").is_none());

    let mut nodes_in_a = 0;
    Node::<ipc::Service>::list(&a, |_| {
        nodes_in_a += 1;
        CallbackProgression::Continue
    })
    .expect("list");
    assert_eq!(nodes_in_a, 1, "only node a is listed under prefix a");
}

/// Helper for `dead_node_is_detected_and_cleaned_up`: run in a child process, creates a node
/// under the prefix given in the environment and aborts without dropping it.
#[test]
#[ignore = "helper, spawned by dead_node_is_detected_and_cleaned_up"]
fn child_creates_node_and_aborts() {
    let Ok(tag) = std::env::var("SHIELD_TEST_CHILD_PREFIX") else {
        return;
    };
    let config = shield_protocol::node_config_with_prefix(&tag).expect("prefix");
    let node = create_node(&config, "doomed").expect("node");
    let service =
        open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST).expect("svc");
    let _publisher = service.publisher_builder().create().expect("publisher");
    std::process::abort();
}

/// A crashed process leaves a dead node (and its single publisher slot); it is found with
/// `Node::list` and removed with `DeadNodeView::try_remove_stale_resources`.
#[test]
fn dead_node_is_detected_and_cleaned_up() {
    let domain = IsolatedDomain::new("dead").expect("domain");
    let (tag, config) = (domain.tag().to_owned(), domain.config().clone());
    let status = std::process::Command::new(std::env::current_exe().expect("exe"))
        .args([
            "--exact",
            "child_creates_node_and_aborts",
            "--ignored",
            "--nocapture",
        ])
        .env("SHIELD_TEST_CHILD_PREFIX", &tag)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .expect("spawn child");
    assert!(!status.success(), "child aborted");

    let mut dead = Vec::new();
    Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .expect("list");
    assert_eq!(dead.len(), 1, "the aborted child's node is dead");
    let view = dead.pop().expect("one");
    let name = view
        .details()
        .as_ref()
        .map(|d| d.name().as_str().to_owned());
    assert_eq!(name.as_deref(), Some("doomed"));
    view.try_remove_stale_resources().expect("cleanup");

    let mut remaining = 0;
    Node::<ipc::Service>::list(&config, |_| {
        remaining += 1;
        CallbackProgression::Continue
    })
    .expect("list");
    assert_eq!(remaining, 0);

    // The dead publisher no longer blocks the single-writer slot.
    let node = create_node(&config, "successor").expect("node");
    let service =
        open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST).expect("svc");
    service
        .publisher_builder()
        .create()
        .expect("publisher slot free again");
}

/// Opening a service with a different payload type is refused (type name/size/alignment).
#[test]
fn wrong_payload_type_is_refused() {
    let domain = IsolatedDomain::new("types").expect("domain");
    let node = create_node(domain.config(), "types").expect("node");
    let _cmd = open_pubsub::<ThrustCommand>(&node, SERVICE_COMMAND, &QOS_LATEST).expect("svc");
    let wrong = open_pubsub::<PlantMeasurement>(&node, SERVICE_COMMAND, &QOS_LATEST);
    assert!(wrong.is_err(), "PlantMeasurement on the command service");
}
