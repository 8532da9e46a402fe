//! The telemetry sample of a cycle: what the HMI shows and the black box
//! records as the cycle's output, built in one place for the service and
//! the simulator.

use shield_control::LawKind;
use shield_control::controller::Output;
use shield_program::CycleRecord;
use shield_program::codes::{fault_bits, law_code, safe_reason};
use shield_protocol::{ControllerTelemetry, SCHEMA_VERSION, WAKE_LATENCY_BOUNDS_NS};
use shield_rt::BucketCounts;

/// The wake-latency counts of every executed cycle, in the telemetry's buckets.
pub type WakeCounts = BucketCounts<{ WAKE_LATENCY_BOUNDS_NS.len() }>;

/// No cycle counted yet.
#[must_use]
pub const fn wake_counts() -> WakeCounts {
    BucketCounts::new(WAKE_LATENCY_BOUNDS_NS)
}

/// What a telemetry sample adds to a cycle record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TelemetryContext {
    /// Law in use.
    pub law: LawKind,
    /// Barrier kb2 [m/s].
    pub kb2: f64,
    /// P_max [N].
    pub p_max_n: f64,
    /// RT flags obtained.
    pub rt_flags: u32,
    /// Safe-state entries so far.
    pub safe_state_entries: u64,
    /// Running wake-latency p99 [ns].
    pub wake_latency_p99_ns: u64,
    /// Wake-latency maximum [ns].
    pub wake_latency_max_ns: u64,
    /// Every executed cycle's wake latency so far, bucketed (counted by the cycle).
    pub wake: WakeCounts,
}

/// The telemetry sample of a cycle record (`out`: its output, or the
/// placeholder of a cycle the law did not run).
pub fn telemetry_of(r: &CycleRecord, out: &Output, c: &TelemetryContext) -> ControllerTelemetry {
    let st = &out.state;
    let g = &out.signals;
    let m = &r.measurement;
    let mut t = ControllerTelemetry {
        seq: r.index + 1,
        t_valid_ns: r.deadline_ns,
        cycles: r.timing.executed,
        overruns: r.timing.overruns,
        skipped_cycles: r.timing.skipped,
        wake_latency_ns: r.timing.wake_latency_ns,
        compute_ns: r.timing.compute_ns,
        wake_latency_p99_ns: c.wake_latency_p99_ns,
        wake_latency_max_ns: c.wake_latency_max_ns,
        measurement_age_ns: r.age_ns,
        rejected_measurements: r.rejected,
        safe_state_entries: c.safe_state_entries,
        measurement_seq: m.seq,
        measurement_t_valid_ns: m.t_valid_ns,
        t_s: r.t,
        x1_m: m.x1_m,
        x2_mps: m.x2_mps,
        z_hat_m: out.z_used,
        truth_z_m: m.truth_z_m,
        f_u_applied_n: m.f_u_applied_n,
        x1d_m: out.x1d,
        x2d_mps: out.x2d,
        f_u_n: out.f_u_n,
        f_u_law_n: out.f_u_law_n,
        u_n: g.u,
        eta1: g.eta1,
        eta2: g.eta2,
        eta3: g.eta3,
        theta1: st.theta1,
        theta2: st.theta2,
        theta3: st.theta3,
        d_hat: st.d_hat,
        sigma0_hat: st.sigma0_hat,
        sigma1_hat: st.sigma1_hat,
        j2_hat: st.j2_hat,
        kb2: c.kb2,
        p_max_n: c.p_max_n,
        v_set_mps: r.v_set_mps,
        schema_version: SCHEMA_VERSION,
        safe: u32::from(out.fault.is_some()),
        safe_reason: safe_reason(out.fault).as_u32(),
        law_kind: law_code(c.law).as_u32(),
        mode: r.mode.as_u32(),
        rt_flags: c.rt_flags,
        f_hat_n: out.load.f_hat_n,
        v_limit_mps: out.load.v_limit_mps,
        active_faults: fault_bits(out.faults),
        thrust_limited: u32::from(out.load.thrust_limited),
        wake_latency_sum_ns: c.wake.sum(),
        ..ControllerTelemetry::default()
    };
    t.set_wake_latency_le(c.wake.le());
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use shield_protocol::PlantMeasurement;

    fn context() -> TelemetryContext {
        TelemetryContext {
            law: LawKind::Backstepping,
            kb2: 0.1,
            p_max_n: 1e7,
            rt_flags: 0,
            safe_state_entries: 0,
            wake_latency_p99_ns: 0,
            wake_latency_max_ns: 0,
            wake: wake_counts(),
        }
    }

    /// Before the first measurement the machine's position, speed and applied
    /// thrust are unknown, and the sample says so (NaN, which the HMI shows as
    /// a dash and /metrics leaves out), not 0 m, 0 m/s and 0 N.
    #[test]
    fn the_machine_is_unknown_until_the_first_measurement() {
        use shield_program::{ControllerProgram, Tick};
        let cfg = crate::config::Config::embedded_default();
        let pc = crate::setup::program_config(&cfg, cfg.cycle.period_s);
        let period = pc.period_ns;
        let t0 = crate::setup::SIM_T0_NS;
        let mut program = ControllerProgram::new(pc, t0);
        let tick = |k: u64| Tick {
            index: k,
            deadline_ns: t0 + k * period,
            now_ns: t0 + k * period,
            elapsed_ns: period,
        };
        let first = program.step(&tick(0), None, &[], false);
        let out = first.record.out.unwrap_or_else(|| {
            crate::sim::placeholder_output(first.record.f_u_sent_n, first.record.link_fault)
        });
        let t = telemetry_of(&first.record, &out, &context());
        assert_eq!(t.measurement_seq, 0);
        for (name, v) in [
            ("x1_m", t.x1_m),
            ("x2_mps", t.x2_mps),
            ("f_u_applied_n", t.f_u_applied_n),
            ("truth_z_m", t.truth_z_m),
        ] {
            assert!(v.is_nan(), "{name} = {v} before any measurement");
        }
        // The command itself is known: the program's start thrust.
        assert!(t.f_u_n.is_finite() && t.f_u_n > 0.0, "{}", t.f_u_n);

        // A measurement arrives: its values, and they are held after it.
        let m = PlantMeasurement {
            seq: 1,
            t_valid_ns: t0 + period,
            x1_m: 0.25,
            x2_mps: 1e-3,
            f_u_applied_n: 7.77e6,
            ..PlantMeasurement::default()
        };
        for (k, received) in [(1, Some(m)), (2, None)] {
            let s = program.step(&tick(k), received, &[], false);
            let out = s.record.out.unwrap_or_else(|| {
                crate::sim::placeholder_output(s.record.f_u_sent_n, s.record.link_fault)
            });
            let t = telemetry_of(&s.record, &out, &context());
            assert_eq!(
                (t.measurement_seq, t.x1_m, t.x2_mps, t.f_u_applied_n),
                (1, 0.25, 1e-3, 7.77e6),
                "cycle {k}"
            );
        }
    }

    /// The counts of the context become the telemetry's buckets, in order.
    #[test]
    fn wake_counts_reach_the_telemetry() {
        let mut wake = wake_counts();
        for ns in [5_000, 15_000, 30_000, 2_500_000, 50_000_000] {
            wake.record(ns);
        }
        let c = TelemetryContext { wake, ..context() };
        let r = CycleRecord {
            index: 0,
            deadline_ns: 0,
            t: 0.0,
            dt: 0.0,
            measurement: shield_protocol::PlantMeasurement::default(),
            fresh: false,
            age_ns: 0,
            link_fault: None,
            rejection: None,
            out: None,
            f_u_sent_n: 1e6,
            mode: shield_protocol::CommandMode::SafeHold,
            rejected: 0,
            sequence_gaps: 0,
            v_set_mps: 0.0,
            t_law: 0.0,
            timing: shield_program::CycleTiming::default(),
        };
        let out = crate::sim::placeholder_output(1e6, None);
        let t = telemetry_of(&r, &out, &c);
        assert_eq!(t.wake_latency_le(), [1, 2, 3, 3, 3, 3, 3, 3, 4, 4, 4]);
        assert_eq!(t.wake_le_10us_cycles, 1);
        assert_eq!(t.wake_le_5ms_cycles, 4);
        assert_eq!(t.wake_latency_sum_ns, 52_550_000);
    }
}
