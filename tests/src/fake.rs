//! A fake controller played by a test process: telemetry published on iceoryx2 every
//! millisecond and operator requests answered as the controller answers them, for tests of
//! the bridge's edges (web, OPC UA, MQTT) without a 1 kHz stack.

use std::net::TcpListener;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use shield_protocol::{
    CommandMode, ControllerTelemetry, LawKind, OperatorAction, OperatorRequest, OperatorResponse,
    QOS_LATEST, ResponseCode, SERVICE_TELEMETRY, SafeReason, rt_flags,
};

/// V_max of the embedded default profile [m/s].
pub const V_MAX_MPS: f64 = 0.005;

/// A free TCP port on loopback (bound and released).
pub fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").expect("bind port 0");
    l.local_addr().expect("local addr").port()
}

/// A telemetry sample of the fake controller: sequence `seq`, displacement `base_x1`.
pub fn telemetry(seq: u64, base_x1: f64) -> ControllerTelemetry {
    let mut t = ControllerTelemetry {
        seq,
        t_valid_ns: 1_000_000_000 + seq * 1_000_000,
        cycles: seq,
        overruns: 3,
        skipped_cycles: 2,
        wake_latency_ns: 30_000 + (seq % 10) * 1_000,
        compute_ns: 4_000,
        wake_latency_p99_ns: 45_000,
        wake_latency_max_ns: 800_000,
        measurement_age_ns: 1_000_000,
        rejected_measurements: 5,
        safe_state_entries: 1,
        t_s: seq as f64 * 1e-3,
        x1_m: base_x1,
        x2_mps: 0.002,
        x1d_m: base_x1 + 0.001,
        x2d_mps: 0.0021,
        f_u_n: 1.2e7,
        f_u_law_n: 1.25e7,
        p_max_n: 2.0e7,
        eta2: 0.005,
        kb2: 0.01,
        v_set_mps: 0.002,
        safe: 1,
        safe_reason: SafeReason::OperatorHold.as_u32(),
        law_kind: LawKind::Backstepping.as_u32(),
        mode: CommandMode::SafeHold.as_u32(),
        rt_flags: rt_flags::RT_FIFO | rt_flags::RT_MLOCK,
        ..Default::default()
    };
    // The controller's own count of every cycle: two of every ten cycles woke within
    // 20 us, all but one within 50 us, one above 20 ms.
    let mut le = [seq - 1; 11];
    le[0] = 0;
    le[1] = seq / 5;
    t.set_wake_latency_le(&le);
    t.wake_latency_sum_ns = seq * 35_000;
    t
}

/// CLOCK_MONOTONIC [ns], the clock of `t_valid_ns`.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &raw mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The controller side, on its own thread (iceoryx2 ports are not `Send`).
#[allow(missing_debug_implementations)] // holds a thread handle
pub struct FakeController {
    stop: Arc<AtomicBool>,
    /// Cleared: the controller stops publishing (a stalled controller).
    pub publish: Arc<AtomicBool>,
    /// Set: resume is refused as in a safe state.
    pub refuse_resume: Arc<AtomicBool>,
    /// Every operator request received, in order.
    pub received: Arc<Mutex<Vec<OperatorRequest>>>,
    /// Set: the published safe state follows the accepted commands as the
    /// controller's does (hold enters it and counts an entry, resume and acknowledge
    /// leave it); clear: every sample is in the operator hold.
    pub follow: Arc<AtomicBool>,
    /// Cleared: the telemetry says "not in a safe state" (no reason, no fault, automatic
    /// mode) instead of the operator hold of [`telemetry`].
    pub safe: Arc<AtomicBool>,
    /// Set: `t_valid_ns` is the real CLOCK_MONOTONIC time of publishing (for latency
    /// measurements) instead of the synthetic one of [`telemetry`].
    pub real_clock: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl FakeController {
    /// Publish telemetry (every 1 ms) on `config`'s domain and, if `serve`, answer
    /// operator requests as the controller would (set-velocity range checked against
    /// [`V_MAX_MPS`]).
    pub fn start(config: iceoryx2::config::Config, base_x1: f64, serve: bool) -> FakeController {
        let stop = Arc::new(AtomicBool::new(false));
        let publish = Arc::new(AtomicBool::new(true));
        let refuse_resume = Arc::new(AtomicBool::new(false));
        let received = Arc::new(Mutex::new(Vec::new()));
        let follow = Arc::new(AtomicBool::new(false));
        let safe = Arc::new(AtomicBool::new(true));
        let real_clock = Arc::new(AtomicBool::new(false));
        let (st, pb, rr, rc, fl) = (
            stop.clone(),
            publish.clone(),
            refuse_resume.clone(),
            received.clone(),
            follow.clone(),
        );
        let (sf, clk) = (safe.clone(), real_clock.clone());
        let thread = std::thread::spawn(move || {
            let node = shield_protocol::create_node(&config, "fake-controller").expect("node");
            let tel = shield_protocol::open_pubsub::<ControllerTelemetry>(
                &node,
                SERVICE_TELEMETRY,
                &QOS_LATEST,
            )
            .expect("telemetry service");
            let publisher = tel.publisher_builder().create().expect("publisher");
            let op = serve
                .then(|| shield_protocol::open_operator_service(&node).expect("operator service"));
            let server = op
                .as_ref()
                .map(|s| s.server_builder().create().expect("server"));
            let mut seq = 0u64;
            // (safe, entries) while following the commands.
            let mut followed = (true, 1u64);
            while !st.load(Ordering::Relaxed) {
                if pb.load(Ordering::Relaxed) {
                    seq += 1;
                    let mut t = telemetry(seq, base_x1);
                    if fl.load(Ordering::Relaxed) {
                        t.safe = u32::from(followed.0);
                        t.safe_state_entries = followed.1;
                        if !followed.0 {
                            t.safe_reason = SafeReason::None.as_u32();
                            t.mode = CommandMode::Normal.as_u32();
                        }
                    }
                    if !sf.load(Ordering::Relaxed) {
                        t.safe = 0;
                        t.safe_reason = SafeReason::None.as_u32();
                        t.active_faults = 0;
                        t.mode = CommandMode::Normal.as_u32();
                    }
                    if clk.load(Ordering::Relaxed) {
                        t.t_valid_ns = monotonic_ns();
                    }
                    publisher.send_copy(t).expect("publish");
                }
                if let Some(server) = &server {
                    while let Some(active) = server.receive().expect("server receive") {
                        let req: OperatorRequest = *active.payload();
                        rc.lock().expect("lock").push(req);
                        let (accepted, code, applied) = match OperatorAction::try_from(req.action) {
                            Ok(OperatorAction::SetVelocity)
                                if (0.0..=V_MAX_MPS).contains(&req.value_mps) =>
                            {
                                (1, ResponseCode::Ok, req.value_mps)
                            }
                            Ok(OperatorAction::SetVelocity) => (0, ResponseCode::OutOfRange, 0.002),
                            Ok(OperatorAction::Resume) if rr.load(Ordering::Relaxed) => {
                                (0, ResponseCode::RejectedInSafeState, 0.002)
                            }
                            Ok(_) => (1, ResponseCode::Ok, 0.002),
                            Err(_) => (0, ResponseCode::UnknownAction, 0.002),
                        };
                        if accepted == 1 {
                            match OperatorAction::try_from(req.action) {
                                Ok(OperatorAction::Hold) if !followed.0 => {
                                    followed = (true, followed.1 + 1);
                                }
                                Ok(OperatorAction::Resume | OperatorAction::Acknowledge) => {
                                    followed.0 = false;
                                }
                                _ => {}
                            }
                        }
                        active
                            .send_copy(OperatorResponse {
                                request_id: req.request_id,
                                t_valid_ns: req.t_valid_ns,
                                applied_value_mps: applied,
                                accepted,
                                code: code.as_u32(),
                                ..Default::default()
                            })
                            .expect("respond");
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        FakeController {
            stop,
            publish,
            refuse_resume,
            received,
            follow,
            safe,
            real_clock,
            thread: Some(thread),
        }
    }
}

impl Drop for FakeController {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
