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
use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

use rt_controller::config::Config;
use rt_controller::run::cycle::{Probe, Shared, run_loop};
use rt_controller::run::ipc::IceoryxLink;
use rt_controller::setup::program_config;
use shield_plant::{ExponentialStep, Integrator};
use shield_plant_link::{
    GateSettings, Pacing, PlantEndSettings, PlantIo, RunOptions, Sample, serve,
};
use shield_program::ControllerProgram;
use shield_protocol::{IsolatedDomain, OperatorAction, OperatorRequest, Role, create_node};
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

/// A lockstep plant in a thread, built on shield-plant-link like the emulator: waits for
/// each command, integrates the commanded interval (`ExponentialStep`), publishes the
/// measurement. The missing-command timeout is long (1 s): this test is about the
/// controller's allocations, a stalled VM must not send the plant into its safe behaviour.
fn plant_thread(ipc: iceoryx2::config::Config, cfg: Config, stop: Arc<AtomicU64>) {
    struct Shield {
        params: shield_plant::PlantParams,
        state: shield_plant::PlantState,
        t_s: f64,
        f_u_n: f64,
        max_substep_s: f64,
    }
    impl PlantIo for Shield {
        type Error = Infallible;
        fn write_thrust(&mut self, f_u_n: f64) -> Result<(), Infallible> {
            self.f_u_n = f_u_n;
            Ok(())
        }
        fn advance(&mut self, dt_ns: u64) -> Result<(), Infallible> {
            let dt = dt_ns as f64 * 1e-9;
            let substeps = (dt / self.max_substep_s).ceil().max(1.0) as u32;
            ExponentialStep { substeps }.advance(
                &self.params,
                self.t_s,
                &mut self.state,
                self.f_u_n,
                dt,
            );
            self.t_s += dt;
            Ok(())
        }
        fn read_sensors(&mut self) -> Result<Sample, Infallible> {
            Ok(Sample {
                truth_z_m: Some(self.state.z),
                ..Sample::new(self.state.x1, self.state.x2, self.f_u_n)
            })
        }
    }
    let settings = PlantEndSettings {
        node_name: "fake-plant".into(),
        role: Role::Emulator,
        gate: GateSettings::new(
            cfg.controller.interlock.p_max_n,
            1.0,
            cfg.emulator.safe_thrust_n,
        )
        .unwrap(),
        pacing: Pacing::Lockstep,
        emulated: true,
        link: None,
    };
    let mut shield = Shield {
        params: cfg.plant.params,
        state: cfg.plant.initial,
        t_s: 0.0,
        f_u_n: cfg.emulator.safe_thrust_n,
        max_substep_s: cfg.simulate.plant_max_substep_s,
    };
    let opts = RunOptions {
        period_ns: (cfg.cycle.period_s * 1e9).round() as u64,
        duration_ns: None,
    };
    // The driver stops on a flag of its own; the test's stop word is bridged to it.
    let done = Arc::new(AtomicBool::new(false));
    let bridge = {
        let done = Arc::clone(&done);
        std::thread::spawn(move || {
            while stop.load(Ordering::Relaxed) == 0 {
                std::thread::sleep(Duration::from_millis(5));
            }
            done.store(true, Ordering::Relaxed);
        })
    };
    serve(&ipc, settings, &mut shield, &opts, &done).unwrap();
    bridge.join().unwrap();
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
            // The black box's snapshots are taken on the cycle: every 50
            // cycles here, so the steady state copies the program ~40 times.
            shared.enable_snapshots(&program, 50);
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
    let mut snapshots = 0u64;
    let mut exchanges = 0u64;
    let end = std::time::Instant::now() + Duration::from_millis(2500);
    let mut request_id = 0;
    while std::time::Instant::now() < end {
        while let Some(r) = shared.records.pop() {
            law_cycles += u64::from(r.record.out.is_some_and(|o| o.law_active));
        }
        while let Some(s) = shared.snapshots.pop() {
            snapshots += u64::from(s.after_executed > 200);
            let _ = shared.snapshot_slots.push(s);
        }
        while shared.operator_log.pop().is_some() {
            exchanges += 1;
        }
        // Operator requests now and then: their answers go to the black
        // box's log on the cycle too.
        request_id += 1;
        if request_id % 20 == 0 {
            let _ = shared.requests.push(OperatorRequest {
                request_id,
                value_mps: 1e-4,
                action: OperatorAction::SetVelocity.as_u32(),
                ..OperatorRequest::default()
            });
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    shared.stop.store(true, Ordering::Release);
    let probe = cycle_thread.join().unwrap();
    stop_plant.store(1, Ordering::Relaxed);
    plant.join().unwrap();
    while let Some(r) = shared.records.pop() {
        law_cycles += u64::from(r.record.out.is_some_and(|o| o.law_active));
    }
    assert!(
        snapshots > 20,
        "only {snapshots} steady snapshots were taken"
    );
    assert!(
        exchanges > 5,
        "only {exchanges} operator exchanges were logged"
    );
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
