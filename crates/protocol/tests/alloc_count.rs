//! Heap allocations per call of the iceoryx2 0.10.0 hot-path APIs.
//!
//! Own test binary because of the counting `#[global_allocator]`. Counting is per thread
//! (const thread-local, no lazy init), so the test harness's own threads do not disturb it.
//! Run with `cargo test -p shield-protocol --test alloc_count -- --nocapture` to see the table.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Duration;

use iceoryx2::prelude::*;
use shield_protocol::{
    EVENT_MEASUREMENT_READY, IsolatedDomain, OperatorRequest, OperatorResponse, PlantMeasurement,
    QOS_LATEST, SERVICE_MEASUREMENT, create_node, open_event, open_operator_service, open_pubsub,
};

struct CountingAlloc;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

fn count(size: usize) {
    // try_with: never panic inside the allocator (e.g. during thread teardown).
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
    let _ = BYTES.try_with(|c| c.set(c.get() + size as u64));
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

fn snapshot() -> (u64, u64) {
    (ALLOCS.with(Cell::get), BYTES.with(Cell::get))
}

const WARMUP: u64 = 100;
const ITERS: u64 = 1000;

/// Result of one measured path.
struct Row {
    path: &'static str,
    allocs: u64,
    bytes: u64,
}

impl Row {
    fn per_call(&self) -> f64 {
        self.allocs as f64 / ITERS as f64
    }
}

/// Runs `setup` (not counted) then `measured` (counted), `ITERS` times after warm-up.
fn measure(path: &'static str, mut setup: impl FnMut(u64), mut measured: impl FnMut(u64)) -> Row {
    for i in 0..WARMUP {
        setup(i);
        measured(i);
    }
    let mut allocs = 0;
    let mut bytes = 0;
    for i in WARMUP..WARMUP + ITERS {
        setup(i);
        let (a0, b0) = snapshot();
        measured(i);
        let (a1, b1) = snapshot();
        allocs += a1 - a0;
        bytes += b1 - b0;
    }
    Row {
        path,
        allocs,
        bytes,
    }
}

#[test]
fn allocations_per_hot_path_call() {
    let domain = IsolatedDomain::new("alloc").expect("domain");
    let config = domain.config().clone();
    let node = create_node(&config, "alloc").expect("node");
    let mut rows = Vec::new();

    // --- publish-subscribe with the agreed keep-newest QoS ------------------------------
    let pubsub =
        open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST).expect("svc");
    let publisher = pubsub.publisher_builder().create().expect("publisher");
    let subscriber = pubsub.subscriber_builder().create().expect("subscriber");
    let drain = || while subscriber.receive().expect("receive").is_some() {};

    rows.push(measure(
        "publisher.loan_uninit() + write_payload + send()",
        |_| drain(),
        |i| {
            let s = publisher.loan_uninit().expect("loan");
            s.write_payload(common::sample_measurement(i))
                .send()
                .expect("send");
        },
    ));
    rows.push(measure(
        "publisher.loan_uninit() alone (+ drop)",
        |_| drain(),
        |_| {
            let s = publisher.loan_uninit().expect("loan");
            drop(s);
        },
    ));
    rows.push(measure(
        "publisher.loan() (Default) + send()",
        |_| drain(),
        |i| {
            let mut s = publisher.loan().expect("loan");
            *s.payload_mut() = common::sample_measurement(i);
            s.send().expect("send");
        },
    ));
    rows.push(measure(
        "publisher.send_copy(value)",
        |_| drain(),
        |i| {
            publisher
                .send_copy(common::sample_measurement(i))
                .expect("send");
        },
    ));
    let mut got = 0u64;
    rows.push(measure(
        "subscriber.receive() -> Some (+ read, drop)",
        |i| {
            publisher
                .send_copy(common::sample_measurement(i))
                .expect("send");
        },
        |_| {
            if let Some(s) = subscriber.receive().expect("receive") {
                got = got.wrapping_add(s.seq);
            }
        },
    ));
    assert!(got > 0);
    rows.push(measure(
        "subscriber.receive() -> None",
        |_| drain(),
        |_| {
            assert!(subscriber.receive().expect("receive").is_none());
        },
    ));

    // A new subscriber joining (and the previous one leaving) makes the publisher's next send
    // update its connections: how much does that cost the writer?
    let joiner = std::cell::RefCell::new(None);
    rows.push(measure(
        "send_copy right after a subscriber joined/left",
        |_| {
            joiner.borrow_mut().take();
            *joiner.borrow_mut() = Some(pubsub.subscriber_builder().create().expect("sub"));
        },
        |i| {
            publisher
                .send_copy(common::sample_measurement(i))
                .expect("send");
        },
    ));
    joiner.borrow_mut().take();
    drain();

    // ... and the reader side: the (single) publisher was replaced, e.g. emulator restart.
    let restart_svc =
        open_pubsub::<PlantMeasurement>(&node, "shield/alloc/restart", &QOS_LATEST).expect("svc");
    let restart_sub = restart_svc.subscriber_builder().create().expect("sub");
    let restart_pub = std::cell::RefCell::new(None);
    rows.push(measure(
        "subscriber.receive() right after its publisher was replaced",
        |i| {
            restart_pub.borrow_mut().take();
            let p = restart_svc.publisher_builder().create().expect("pub");
            p.send_copy(common::sample_measurement(i)).expect("send");
            *restart_pub.borrow_mut() = Some(p);
        },
        |_| {
            assert!(restart_sub.receive().expect("receive").is_some());
        },
    ));
    restart_pub.borrow_mut().take();

    // --- event ----------------------------------------------------------------------
    let event = open_event(&node, EVENT_MEASUREMENT_READY).expect("event");
    let notifier = event.notifier_builder().create().expect("notifier");
    let listener = event.listener_builder().create().expect("listener");
    let drain_events = || {
        listener.try_wait(|_| {}).expect("try_wait");
    };
    rows.push(measure(
        "notifier.notify()",
        |_| drain_events(),
        |_| {
            notifier.notify().expect("notify");
        },
    ));
    rows.push(measure(
        "listener.try_wait(cb) with 1 pending",
        |_| {
            notifier.notify().expect("notify");
        },
        |_| {
            assert!(listener.try_wait(|_| {}).expect("try_wait") >= 1);
        },
    ));
    rows.push(measure(
        "listener.try_wait(cb) with none pending",
        |_| drain_events(),
        |_| {
            assert_eq!(listener.try_wait(|_| {}).expect("try_wait"), 0);
        },
    ));
    rows.push(measure(
        "listener.timed_wait(cb, 1s) with 1 pending",
        |_| {
            notifier.notify().expect("notify");
        },
        |_| {
            assert!(
                listener
                    .timed_wait(|_| {}, Duration::from_secs(1))
                    .expect("timed_wait")
                    >= 1
            );
        },
    ));

    // --- blackboard: the allocation-free "latest value" alternative ------------------------
    let blackboard = node
        .service_builder(&ServiceName::new("shield/alloc/blackboard").expect("name"))
        .blackboard_creator::<u64>()
        .add::<PlantMeasurement>(0, PlantMeasurement::default())
        .create()
        .expect("blackboard");
    let writer = blackboard.writer_builder().create().expect("writer");
    let entry_mut = writer.entry::<PlantMeasurement>(&0).expect("entry mut");
    let reader = blackboard.reader_builder().create().expect("reader");
    let entry = reader.entry::<PlantMeasurement>(&0).expect("entry");
    rows.push(measure(
        "blackboard entry_mut.update_with_copy(value)",
        |_| {},
        |i| entry_mut.update_with_copy(common::sample_measurement(i)),
    ));
    let mut last = entry.get();
    rows.push(measure(
        "blackboard entry.get() + is_up_to_date()",
        |i| entry_mut.update_with_copy(common::sample_measurement(i)),
        |_| {
            let v = entry.get();
            assert!(!entry.is_up_to_date(&last) || v.seq == last.seq);
            last = v;
        },
    ));
    assert_eq!(last.seq, WARMUP + ITERS - 1);

    // --- request-response (operator path; not cyclic) -----------------------------------
    let rr = open_operator_service(&node).expect("rr");
    let server = rr.server_builder().create().expect("server");
    let client = rr.client_builder().create().expect("client");
    let req = OperatorRequest::default();
    rows.push(measure(
        "server.receive() -> None",
        |_| {},
        |_| {
            assert!(server.receive().expect("receive").is_none());
        },
    ));
    let pending = std::cell::RefCell::new(Vec::with_capacity(2));
    let active = std::cell::RefCell::new(Vec::with_capacity(2));
    rows.push(measure(
        "client.send_copy(request)",
        |_| {
            pending.borrow_mut().clear();
            while server.receive().expect("receive").is_some() {}
        },
        |_| {
            pending
                .borrow_mut()
                .push(client.send_copy(req).expect("send request"))
        },
    ));
    rows.push(measure(
        "server.receive() -> Some(active request)",
        |_| {
            pending.borrow_mut().clear();
            active.borrow_mut().clear();
            pending
                .borrow_mut()
                .push(client.send_copy(req).expect("send request"));
        },
        |_| {
            active
                .borrow_mut()
                .push(server.receive().expect("receive").expect("request"))
        },
    ));
    rows.push(measure(
        "active_request.send_copy(response)",
        |_| {
            pending.borrow_mut().clear();
            active.borrow_mut().clear();
            pending
                .borrow_mut()
                .push(client.send_copy(req).expect("send request"));
            active
                .borrow_mut()
                .push(server.receive().expect("receive").expect("request"));
        },
        |_| {
            active.borrow()[0]
                .send_copy(OperatorResponse::default())
                .expect("respond");
        },
    ));
    pending.borrow_mut().clear();
    active.borrow_mut().clear();

    // --- table -----------------------------------------------------------------------
    println!("\niceoryx2 0.10.0 heap allocations, {ITERS} iterations after {WARMUP} warm-up:");
    println!("| path | allocs total | allocs/call | bytes/call |");
    println!("|---|---:|---:|---:|");
    for r in &rows {
        println!(
            "| `{}` | {} | {:.2} | {:.0} |",
            r.path,
            r.allocs,
            r.per_call(),
            r.bytes as f64 / ITERS as f64
        );
    }

    let allocs = |path: &str| {
        rows.iter()
            .find(|r| r.path == path)
            .map(|r| r.allocs)
            .expect("row")
    };
    // Zero-allocation paths we rely on in the real-time loop.
    for path in [
        "subscriber.receive() -> Some (+ read, drop)",
        "subscriber.receive() -> None",
        "notifier.notify()",
        "listener.try_wait(cb) with 1 pending",
        "listener.try_wait(cb) with none pending",
        "listener.timed_wait(cb, 1s) with 1 pending",
        "blackboard entry_mut.update_with_copy(value)",
        "blackboard entry.get() + is_up_to_date()",
        "server.receive() -> None",
    ] {
        assert_eq!(allocs(path), 0, "{path} must not allocate");
    }
    // Every publisher loan allocates exactly once (an `Rc` for the sample's shared state,
    // `ChunkMutSharedState::new` in iceoryx2 0.10.0); `send_copy` and `loan` go through it.
    for path in [
        "publisher.loan_uninit() + write_payload + send()",
        "publisher.loan_uninit() alone (+ drop)",
        "publisher.loan() (Default) + send()",
        "publisher.send_copy(value)",
    ] {
        assert_eq!(allocs(path), ITERS, "{path}: one allocation per call");
    }
}
