//! No allocation on the cycle: the real cycle code (controller program,
//! link supervision, iceoryx2 receive, blackboard write, event notify,
//! record queue) runs against a lockstep plant over shared memory, and a
//! counting allocator counts every allocation made inside a cycle body.
//!
//! Known exception, measured and reported here: when a peer connects,
//! iceoryx2 0.10 sets up the connection inside the next receive (a burst of
//! allocations in that one cycle). The steady state must be zero.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

use rt_controller::config::Config;
use rt_controller::run::cycle::{Probe, Shared, run_loop};
use rt_controller::run::ipc::IceoryxLink;
use rt_controller::setup::program_config;
use shield_plant::{ExponentialStep, Integrator};
use shield_program::ControllerProgram;
use shield_protocol::{
    EVENT_COMMAND_READY, IsolatedDomain, PlantMeasurement, QOS_LATEST, SCHEMA_VERSION,
    SERVICE_COMMAND, SERVICE_MEASUREMENT, ThrustCommand, create_node, open_board, open_event,
    open_pubsub,
};
use shield_rt::{Clock, MonotonicClock, Schedule};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Counts allocations per cycle body; the first `warmup` cycles (peer
/// connection set-up) are counted separately.
struct AllocProbe {
    cycle: u64,
    warmup: u64,
    before: usize,
    warmup_allocs: usize,
    steady_allocs: usize,
    steady_cycles: u64,
    worst_cycle: usize,
}

impl Probe for AllocProbe {
    fn begin(&mut self) {
        self.before = ALLOCS.load(Ordering::Relaxed);
        COUNTING.with(|c| c.set(true));
    }
    fn end(&mut self) {
        COUNTING.with(|c| c.set(false));
        let n = ALLOCS.load(Ordering::Relaxed) - self.before;
        if self.cycle < self.warmup {
            self.warmup_allocs += n;
        } else {
            self.steady_allocs += n;
            self.steady_cycles += 1;
            self.worst_cycle = self.worst_cycle.max(n);
        }
        self.cycle += 1;
    }
}

/// A lockstep plant in a thread: waits for each command, integrates the
/// commanded interval, publishes the measurement.
fn plant_thread(ipc: iceoryx2::config::Config, cfg: Config, stop: Arc<AtomicU64>) {
    let node = create_node(&ipc, "fake-plant").unwrap();
    let publisher = open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let board = loop {
        match open_board(&node, SERVICE_COMMAND) {
            Ok(b) => break b,
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    };
    let reader = board.reader_builder().create().unwrap();
    let entry = reader.entry::<ThrustCommand>(&0).unwrap();
    let listener = open_event(&node, EVENT_COMMAND_READY)
        .unwrap()
        .listener_builder()
        .create()
        .unwrap();
    let mut state = cfg.plant.initial;
    let integ = ExponentialStep { substeps: 4 };
    let (mut last_seq, mut last_t, mut seq, mut t_s) = (0u64, 0u64, 0u64, 0.0f64);
    let period_ns = (cfg.cycle.period_s * 1e9) as u64;
    while stop.load(Ordering::Relaxed) == 0 {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(10));
        let cmd: ThrustCommand = *entry.get();
        if cmd.seq == 0 || cmd.seq == last_seq {
            continue;
        }
        let dt_ns = if last_t == 0 {
            period_ns
        } else {
            cmd.t_valid_ns - last_t
        };
        last_seq = cmd.seq;
        last_t = cmd.t_valid_ns;
        let dt = dt_ns as f64 * 1e-9;
        integ.advance(&cfg.plant.params, t_s, &mut state, cmd.f_u_n, dt);
        t_s += dt;
        seq += 1;
        publisher
            .send_copy(PlantMeasurement {
                seq,
                t_valid_ns: cmd.t_valid_ns + dt_ns,
                schema_version: SCHEMA_VERSION,
                x1_m: state.x1,
                x2_mps: state.x2,
                truth_z_m: state.z,
                truth_valid: 1,
                cmd_seq_applied: cmd.seq,
                f_u_applied_n: cmd.f_u_n,
                ..PlantMeasurement::default()
            })
            .unwrap();
    }
}

#[test]
fn the_cycle_does_not_allocate() {
    let domain = IsolatedDomain::new("cyclealloc").unwrap();
    let ipc = domain.config().clone();
    let cfg = Config::embedded_default();
    let shared = Shared::new(1 << 14);
    let stop_plant = Arc::new(AtomicU64::new(0));
    let plant = {
        let (ipc, cfg, stop) = (ipc.clone(), cfg.clone(), Arc::clone(&stop_plant));
        std::thread::spawn(move || plant_thread(ipc, cfg, stop))
    };
    let cycle_thread = {
        let (ipc, cfg, shared) = (ipc.clone(), cfg.clone(), Arc::clone(&shared));
        std::thread::spawn(move || {
            let node = create_node(&ipc, "rt-controller").unwrap();
            let mut link = IceoryxLink::open(&node, Duration::from_secs(2)).unwrap();
            let period_ns = cfg.cycle.period_ns();
            let clock = MonotonicClock;
            let now = clock.now_ns();
            // Loose link limits: this test is about allocation, not about a
            // shared VM's scheduling of the plant thread.
            let mut pc = program_config(&cfg, cfg.cycle.period_s);
            pc.limits.stale_periods = 50;
            pc.limits.stale_ns = 50 * period_ns;
            pc.limits.lost_ns = 1_000_000_000;
            pc.limits.gap_storm_gaps = 1000;
            pc.overrun_budget = 1000;
            let start = (now / period_ns + 1) * period_ns;
            let mut program = ControllerProgram::new(pc, start);
            let schedule = Schedule::new(start, period_ns).unwrap();
            let mut probe = AllocProbe {
                cycle: 0,
                warmup: 200,
                before: 0,
                warmup_allocs: 0,
                steady_allocs: 0,
                steady_cycles: 0,
                worst_cycle: 0,
            };
            run_loop(
                &mut program,
                &mut link,
                &clock,
                schedule,
                &shared,
                &mut probe,
                50,
            );
            probe
        })
    };
    // Drain the records as the recorder would; count cycles where the law ran.
    let mut law_cycles = 0u64;
    let end = std::time::Instant::now() + Duration::from_millis(2500);
    while std::time::Instant::now() < end {
        while let Some(r) = shared.records.pop() {
            law_cycles += u64::from(r.out.is_some_and(|o| o.law_active));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    shared.stop.store(true, Ordering::Release);
    let probe = cycle_thread.join().unwrap();
    stop_plant.store(1, Ordering::Relaxed);
    plant.join().unwrap();
    while let Some(r) = shared.records.pop() {
        law_cycles += u64::from(r.out.is_some_and(|o| o.law_active));
    }
    eprintln!(
        "allocations: {} in the first {} cycles (peer connection set-up inside iceoryx2), {} in {} steady cycles (worst cycle {}); law active in {law_cycles} cycles",
        probe.warmup_allocs,
        probe.warmup,
        probe.steady_allocs,
        probe.steady_cycles,
        probe.worst_cycle
    );
    assert!(
        probe.steady_cycles > 1500,
        "only {} cycles ran",
        probe.steady_cycles
    );
    assert!(
        law_cycles > 1500,
        "the law ran in only {law_cycles} cycles: the test would prove nothing"
    );
    assert_eq!(probe.steady_allocs, 0, "the cycle allocated");
}
