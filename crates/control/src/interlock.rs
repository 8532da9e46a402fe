//! Safety interlock between the law and the actuator: measurement
//! plausibility, the defined safe output, and when the law may take over
//! again. Always on, independent of which law runs.

/// Why the output is (or went) into the safe state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Fault {
    /// A measured value is NaN or infinite.
    NonFiniteMeasurement,
    /// A measured value lies outside its configured plausible range.
    OutOfRangeMeasurement,
    /// Displacement jumped further than physics allows in one period.
    MeasurementJump,
    /// The newest measurement is older than allowed (reported by the runtime).
    StaleMeasurement,
    /// Too many measurement sequence gaps (reported by the runtime).
    SequenceGapStorm,
    /// The plant / adapter process is gone (reported by the runtime).
    PlantLost,
    /// |eta2| >= kb2: the sampled law left its barrier and would turn into
    /// positive feedback.
    BarrierEscape,
    /// The law produced NaN or infinity.
    NonFiniteLawOutput,
    /// Too many missed deadlines (reported by the runtime).
    OverrunBudget,
    /// An operator asked to hold.
    OperatorHold,
    /// The service is stopping (SIGTERM / SIGINT).
    Shutdown,
    /// Displacement and velocity disagree over time (a frozen or drifting
    /// sensor): the integral of x2 no longer matches the change of x1.
    InconsistentMeasurement,
    /// A sample older than the last one, or stamped in the future
    /// (reported by the runtime).
    OutOfOrderSample,
    /// The plant side speaks another schema version (reported by the runtime).
    SchemaMismatch,
}

impl Fault {
    /// Every fault, for tables and exhaustive tests.
    pub const ALL: [Fault; 14] = [
        Fault::NonFiniteMeasurement,
        Fault::OutOfRangeMeasurement,
        Fault::MeasurementJump,
        Fault::StaleMeasurement,
        Fault::SequenceGapStorm,
        Fault::PlantLost,
        Fault::BarrierEscape,
        Fault::NonFiniteLawOutput,
        Fault::OverrunBudget,
        Fault::OperatorHold,
        Fault::Shutdown,
        Fault::InconsistentMeasurement,
        Fault::OutOfOrderSample,
        Fault::SchemaMismatch,
    ];

    /// Number of faults (the width of a [`FaultSet`]).
    pub const COUNT: usize = Self::ALL.len();

    /// Stable index in 0..COUNT: the bit of this fault in [`FaultSet::bits`].
    /// Written out so that telemetry keeps its meaning when variants move;
    /// a new fault takes the next free index.
    pub const fn index(self) -> usize {
        match self {
            Fault::NonFiniteMeasurement => 0,
            Fault::OutOfRangeMeasurement => 1,
            Fault::MeasurementJump => 2,
            Fault::StaleMeasurement => 3,
            Fault::SequenceGapStorm => 4,
            Fault::PlantLost => 5,
            Fault::BarrierEscape => 6,
            Fault::NonFiniteLawOutput => 7,
            Fault::OverrunBudget => 8,
            Fault::OperatorHold => 9,
            Fault::Shutdown => 10,
            Fault::InconsistentMeasurement => 11,
            Fault::OutOfOrderSample => 12,
            Fault::SchemaMismatch => 13,
        }
    }

    /// The fault with stable index `i`, if any.
    pub const fn from_index(i: usize) -> Option<Fault> {
        if i < Self::COUNT {
            Some(Self::ALL[i])
        } else {
            None
        }
    }

    /// True for faults an operator acknowledge may unlatch: every latching
    /// fault except the operator's own hold and the shutdown.
    pub const fn is_acknowledgeable(self) -> bool {
        !matches!(self, Fault::OperatorHold | Fault::Shutdown)
    }

    /// Short human-readable reason.
    pub fn describe(self) -> &'static str {
        match self {
            Fault::NonFiniteMeasurement => "non-finite measurement",
            Fault::OutOfRangeMeasurement => "measurement out of range",
            Fault::MeasurementJump => "implausible displacement jump",
            Fault::StaleMeasurement => "stale measurement",
            Fault::SequenceGapStorm => "measurement sequence gap storm",
            Fault::PlantLost => "plant link lost",
            Fault::BarrierEscape => "barrier escape |eta2| >= kb2",
            Fault::NonFiniteLawOutput => "non-finite law output",
            Fault::OverrunBudget => "deadline overrun budget exceeded",
            Fault::OperatorHold => "operator hold",
            Fault::Shutdown => "service stopping",
            Fault::InconsistentMeasurement => {
                "inconsistent measurement (frozen or drifting sensor)"
            }
            Fault::OutOfOrderSample => "sample out of order or from the future",
            Fault::SchemaMismatch => "schema version mismatch with the plant side",
        }
    }

    /// Faults of the law or an operator stay latched until acknowledged
    /// (or resumed); data faults clear when good data returns.
    pub fn is_latching(self, latch_law_faults: bool) -> bool {
        match self {
            // A sensor that lies needs a person to look at it.
            Fault::OperatorHold | Fault::Shutdown | Fault::InconsistentMeasurement => true,
            Fault::BarrierEscape | Fault::NonFiniteLawOutput | Fault::OverrunBudget => {
                latch_law_faults
            }
            _ => false,
        }
    }
}

/// A set of faults (the PLC alarm list): a bitmask over [`Fault::index`].
/// Copy, allocation-free; iterates in index order.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FaultSet(u32);

impl FaultSet {
    /// No fault.
    pub const EMPTY: FaultSet = FaultSet(0);
    /// Every fault.
    pub const ALL: FaultSet = FaultSet((1 << Fault::COUNT) - 1);

    /// The set holding only `f`.
    pub const fn only(f: Fault) -> Self {
        FaultSet(1 << f.index())
    }

    /// True when `f` is in the set.
    pub const fn contains(self, f: Fault) -> bool {
        self.0 & (1 << f.index()) != 0
    }

    /// Add `f`; true when it was not in the set before.
    pub fn insert(&mut self, f: Fault) -> bool {
        let new = !self.contains(f);
        self.0 |= 1 << f.index();
        new
    }

    /// Remove `f`; true when it was in the set.
    pub fn remove(&mut self, f: Fault) -> bool {
        let had = self.contains(f);
        self.0 &= !(1 << f.index());
        had
    }

    /// True when no fault is in the set.
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// Number of faults in the set.
    pub const fn len(self) -> usize {
        self.0.count_ones() as usize
    }

    /// Faults in both sets.
    pub const fn intersection(self, other: FaultSet) -> FaultSet {
        FaultSet(self.0 & other.0)
    }

    /// Faults in either set.
    pub const fn union(self, other: FaultSet) -> FaultSet {
        FaultSet(self.0 | other.0)
    }

    /// Faults of `self` not in `other`.
    pub const fn difference(self, other: FaultSet) -> FaultSet {
        FaultSet(self.0 & !other.0)
    }

    /// True when every fault of `self` is in `other`.
    pub const fn is_subset(self, other: FaultSet) -> bool {
        self.0 & !other.0 == 0
    }

    /// The faults in index order.
    pub fn iter(self) -> FaultSetIter {
        FaultSetIter(self.0)
    }

    /// Bit i set for the fault with index i (for telemetry).
    pub const fn bits(self) -> u32 {
        self.0
    }

    /// The set from telemetry bits; bits of no known fault are dropped.
    pub const fn from_bits(bits: u32) -> Self {
        FaultSet(bits & Self::ALL.0)
    }
}

impl FromIterator<Fault> for FaultSet {
    fn from_iter<I: IntoIterator<Item = Fault>>(iter: I) -> Self {
        let mut s = FaultSet::EMPTY;
        for f in iter {
            s.insert(f);
        }
        s
    }
}

impl IntoIterator for FaultSet {
    type Item = Fault;
    type IntoIter = FaultSetIter;
    fn into_iter(self) -> FaultSetIter {
        self.iter()
    }
}

impl std::fmt::Debug for FaultSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_set().entries(self.iter()).finish()
    }
}

impl std::fmt::Display for FaultSet {
    /// The faults' descriptions, comma separated ("none" when empty).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_empty() {
            return f.write_str("none");
        }
        for (i, fault) in self.iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            f.write_str(fault.describe())?;
        }
        Ok(())
    }
}

/// Iterator over a [`FaultSet`] in index order.
#[derive(Debug, Clone, Copy)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FaultSetIter(u32);

impl Iterator for FaultSetIter {
    type Item = Fault;
    fn next(&mut self) -> Option<Fault> {
        if self.0 == 0 {
            return None;
        }
        let i = self.0.trailing_zeros() as usize;
        self.0 &= self.0 - 1;
        Fault::from_index(i)
    }
    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = self.0.count_ones() as usize;
        (n, Some(n))
    }
}

impl ExactSizeIterator for FaultSetIter {}

/// What the output does in the safe state.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum SafeAction {
    /// Hold the thrust the machine was advancing with: the actuated thrust
    /// averaged over the last second of normal operation (not the last
    /// value, which after a runaway of the law may be anything), approached
    /// at `rate_n_per_s`. Keeps the shield against the face; dropping
    /// thrust would let the earth pressure push it back.
    Hold {
        /// Rate at which the output moves to the held thrust [N/s].
        rate_n_per_s: f64,
    },
    /// Ramp to `target_n` [N] at `rate_n_per_s` [N/s].
    Ramp {
        /// Thrust to settle at [N].
        target_n: f64,
        /// Ramp rate [N/s].
        rate_n_per_s: f64,
    },
}

/// Averaging time of the trusted thrust that `SafeAction::Hold` holds [s].
pub const TRUSTED_THRUST_TAU_S: f64 = 1.0;

/// Half-width of the band in which the standstill trim of an operator hold
/// may move the standstill thrust, as a fraction of P_max: it corrects a
/// load estimate that is off by up to 3.2 MN at P_max = 12.8 MN, and a
/// velocity sensor that lies cannot walk the thrust further.
pub const STOP_TRIM_BAND_OF_P_MAX: f64 = 0.25;

/// The output of an operator hold has reached the standstill thrust when
/// it is this close to it [N]; the standstill trim starts then.
pub const STOP_REACHED_N: f64 = 1.0;

/// Plausibility limits on the measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ValidationLimits {
    /// Smallest plausible displacement [m].
    pub x1_min_m: f64,
    /// Largest plausible displacement [m].
    pub x1_max_m: f64,
    /// Largest plausible |velocity| [m/s].
    pub x2_max_abs_mps: f64,
    /// Largest deviation of x1 from x1_prev + x2_prev dt in one sample [m].
    pub max_jump_m: f64,
    /// Largest accumulated disagreement between the change of x1 and the
    /// integral of x2 [m] (catches frozen or drifting sensors).
    pub consistency_limit_m: f64,
    /// Forgetting time of that disagreement [s].
    pub consistency_tau_s: f64,
}

/// Kinematic consistency of the measurement stream: the residual
/// r <- r exp(-dt/tau) + (x1 - x1_prev) - (x2 + x2_prev)/2 dt stays near zero
/// for a real machine and grows when x1 is frozen while x2 says the machine
/// moves (or the other way round).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct KinematicCheck {
    residual_m: f64,
    last_bits: Option<(u64, u64)>,
    repeats: u32,
    /// Travel the velocity estimate predicted over bit-identical x1
    /// samples (derived velocity only) [m].
    frozen_travel_m: f64,
}

/// A sample repeated bit for bit this many times while the velocity says
/// the machine moves is a frozen sensor (real sensors always differ in
/// their last bits; a standing machine reads x2 near zero).
pub const FROZEN_REPEATS: u32 = 5;
/// Velocity above which a repeated sample cannot be a standing machine [m/s].
pub const FROZEN_MIN_SPEED_MPS: f64 = 1e-5;

impl KinematicCheck {
    /// Current residual [m].
    pub fn residual_m(&self) -> f64 {
        self.residual_m
    }

    /// Forget the history (after a gap or a restart).
    pub fn reset(&mut self) {
        self.residual_m = 0.0;
        self.last_bits = None;
        self.repeats = 0;
        self.frozen_travel_m = 0.0;
    }

    /// Travel predicted over the current run of bit-identical x1 samples
    /// (derived velocity) [m].
    pub fn frozen_travel_m(&self) -> f64 {
        self.frozen_travel_m
    }

    /// The same checks for a machine without a velocity sensor: `x2` is the
    /// estimator's a-priori velocity (the thrust in effect and the load
    /// estimate, before this sample corrects it), `prev` holds the last
    /// accepted x1 and velocity estimate. The residual then sums the
    /// model's prediction errors. A frozen stroke sensor is x1 repeated bit
    /// for bit while the estimate predicts a travel of more than
    /// `frozen_distance_m` over the repeats (a real sensor changes within
    /// its resolution; a machine that really stopped shows a bounded
    /// predicted travel while the estimate settles, about 2 v / omega).
    pub fn check_derived(
        &mut self,
        limits: &ValidationLimits,
        frozen_distance_m: f64,
        x1: f64,
        x2: f64,
        prev: Option<(f64, f64, f64)>,
    ) -> Option<Fault> {
        let bits = (x1.to_bits(), 0);
        match prev {
            Some((_, _, dt)) if self.last_bits == Some(bits) => {
                if x2.abs() > FROZEN_MIN_SPEED_MPS {
                    self.frozen_travel_m += x2 * dt;
                }
            }
            _ => self.frozen_travel_m = 0.0,
        }
        self.last_bits = Some(bits);
        if self.frozen_travel_m.abs() > frozen_distance_m {
            self.reset();
            return Some(Fault::InconsistentMeasurement);
        }
        self.residual(limits, x1, x2, prev)
    }

    /// Check the new sample against the last accepted one.
    pub fn check(
        &mut self,
        limits: &ValidationLimits,
        x1: f64,
        x2: f64,
        prev: Option<(f64, f64, f64)>,
    ) -> Option<Fault> {
        let bits = (x1.to_bits(), x2.to_bits());
        if self.last_bits == Some(bits) && x2.abs() > FROZEN_MIN_SPEED_MPS {
            self.repeats += 1;
        } else {
            self.repeats = 0;
        }
        self.last_bits = Some(bits);
        if self.repeats >= FROZEN_REPEATS {
            self.reset();
            return Some(Fault::InconsistentMeasurement);
        }
        self.residual(limits, x1, x2, prev)
    }

    /// The x1-against-integral-of-x2 residual, leaky with
    /// `consistency_tau_s`, shared by both checks.
    fn residual(
        &mut self,
        limits: &ValidationLimits,
        x1: f64,
        x2: f64,
        prev: Option<(f64, f64, f64)>,
    ) -> Option<Fault> {
        let Some((x1p, x2p, dt)) = prev else {
            self.residual_m = 0.0;
            return None;
        };
        let decay = (-dt.max(0.0) / limits.consistency_tau_s).exp();
        let r = self.residual_m * decay + (x1 - x1p) - 0.5 * (x2 + x2p) * dt;
        if r.abs() > limits.consistency_limit_m {
            self.reset();
            return Some(Fault::InconsistentMeasurement);
        }
        self.residual_m = r;
        None
    }
}

/// Interlock settings.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct InterlockConfig {
    /// Smallest thrust ever sent [N] (> 0: the range is (0, P_max]).
    pub f_min_n: f64,
    /// Largest thrust ever sent, P_max [N].
    pub p_max_n: f64,
    /// Safe-state behaviour of every fault but the operator hold.
    pub action: SafeAction,
    /// Operator hold: the rate at which the thrust ramps to the standstill
    /// thrust [N/s] ([`Interlock::begin_stop`]).
    pub stop_rate_n_per_s: f64,
    /// Consecutive good samples before the law takes over again.
    pub recovery_samples: u32,
    /// Latch law faults (barrier escape, non-finite output, overruns) until
    /// an operator acknowledges.
    pub latch_law_faults: bool,
}

/// The interlock's state machine: the set of active faults, each with its
/// own latch, and when the law may take over again.
///
/// Rules (PLC alarm list): a data fault stays active until
/// `recovery_samples` consecutive good samples; a latching fault stays
/// until its latch is cleared (acknowledge for law and sensor faults,
/// resume for the operator hold, never for the shutdown) and then also
/// needs the recovery count; the law returns only when the set is empty.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Interlock {
    cfg: InterlockConfig,
    active: FaultSet,
    latched: FaultSet,
    // Engagement stamp per fault index: the earliest still-active one is
    // the primary reason, whatever was engaged later.
    engaged_at: [u64; Fault::COUNT],
    stamp: u64,
    good_run: u32,
    last_out: f64,
    trusted: f64,
    entries: u64,
    // The standstill thrust an operator hold ramps to [N], and the band the
    // standstill trim keeps it in.
    stop_target: f64,
    stop_band: (f64, f64),
}

impl Interlock {
    /// Interlock in normal state, last output `f_u0_n` (clamped).
    pub fn new(cfg: InterlockConfig, f_u0_n: f64) -> Self {
        let mut s = Self {
            cfg,
            active: FaultSet::EMPTY,
            latched: FaultSet::EMPTY,
            engaged_at: [0; Fault::COUNT],
            stamp: 0,
            good_run: 0,
            last_out: 0.0,
            trusted: 0.0,
            entries: 0,
            stop_target: 0.0,
            stop_band: (0.0, 0.0),
        };
        s.last_out = s.clamp(f_u0_n);
        s.trusted = s.last_out;
        s.stop_target = s.last_out;
        s.stop_band = (s.last_out, s.last_out);
        s
    }

    /// Settings in use.
    pub fn config(&self) -> &InterlockConfig {
        &self.cfg
    }

    /// Clamp into [f_min, P_max]; a non-finite value maps to the last output.
    #[inline]
    pub fn clamp(&self, f: f64) -> f64 {
        if f.is_finite() {
            f.clamp(self.cfg.f_min_n, self.cfg.p_max_n)
        } else {
            self.last_out
        }
    }

    /// Check a measurement; `prev` is the last accepted (x1, x2) and the
    /// time since it.
    pub fn validate(
        limits: &ValidationLimits,
        x1: f64,
        x2: f64,
        prev: Option<(f64, f64, f64)>,
    ) -> Option<Fault> {
        if !x1.is_finite() || !x2.is_finite() {
            return Some(Fault::NonFiniteMeasurement);
        }
        if x1 < limits.x1_min_m || x1 > limits.x1_max_m || x2.abs() > limits.x2_max_abs_mps {
            return Some(Fault::OutOfRangeMeasurement);
        }
        if let Some((x1p, x2p, dt)) = prev
            && (x1 - (x1p + x2p * dt)).abs() > limits.max_jump_m
        {
            return Some(Fault::MeasurementJump);
        }
        None
    }

    /// Add `fault` to the active set (latched if it latches) and restart
    /// the recovery count; an already active fault keeps its place in the
    /// engagement order.
    pub fn engage(&mut self, fault: Fault) {
        if self.active.is_empty() {
            self.entries += 1;
        }
        if fault == Fault::OperatorHold && !self.active.contains(fault) {
            // Until [`Self::begin_stop`] names the standstill thrust, a
            // hold keeps the thrust being actuated.
            self.stop_target = self.last_out;
            self.stop_band = (self.last_out, self.last_out);
        }
        if self.active.insert(fault) {
            self.stamp += 1;
            self.engaged_at[fault.index()] = self.stamp;
        }
        if fault.is_latching(self.cfg.latch_law_faults) {
            self.latched.insert(fault);
        }
        self.good_run = 0;
    }

    /// Count one good sample; once `recovery_samples` are met in a row,
    /// every unlatched fault clears. True when the set is then empty: the
    /// law may take over now (the caller re-initialises it and calls
    /// [`Self::release`]).
    pub fn good_sample(&mut self) -> bool {
        if self.active.is_empty() {
            return false;
        }
        self.good_run = self.good_run.saturating_add(1);
        if self.good_run >= self.cfg.recovery_samples {
            self.active = self.active.intersection(self.latched);
        }
        self.active.is_empty()
    }

    /// Leave the safe state after [`Self::good_sample`] said so. Drops only
    /// unlatched faults: a latched one is never cleared here.
    pub fn release(&mut self) {
        self.active = self.latched;
        self.good_run = 0;
    }

    /// Operator acknowledge: unlatch every latched law and sensor fault
    /// (never the operator hold or the shutdown). True when it unlatched
    /// something; those faults then clear after the recovery count.
    pub fn acknowledge(&mut self) -> bool {
        let ack = self
            .latched
            .iter()
            .filter(|f| f.is_acknowledgeable())
            .collect::<FaultSet>();
        if ack.is_empty() {
            return false;
        }
        self.latched = self.latched.difference(ack);
        self.good_run = 0;
        true
    }

    /// Operator resume: unlatch the operator hold, and nothing else. True
    /// when a hold was active; it then clears after the recovery count.
    pub fn resume(&mut self) -> bool {
        if self.latched.remove(Fault::OperatorHold) {
            self.good_run = 0;
        }
        self.active.contains(Fault::OperatorHold)
    }

    /// True in the safe state (the fault set is not empty).
    pub fn is_safe(&self) -> bool {
        !self.active.is_empty()
    }

    /// Every active fault.
    pub fn faults(&self) -> FaultSet {
        self.active
    }

    /// The active faults that wait for an operator (a subset of `faults`).
    pub fn latched(&self) -> FaultSet {
        self.latched
    }

    /// The earliest-engaged fault still active: the reason telemetry shows.
    pub fn primary(&self) -> Option<Fault> {
        self.active
            .iter()
            .min_by_key(|f| self.engaged_at[f.index()])
    }

    /// Alias of [`Self::primary`].
    pub fn reason(&self) -> Option<Fault> {
        self.primary()
    }

    /// True while a latched fault waits for an operator.
    pub fn is_latched(&self) -> bool {
        !self.latched.is_empty()
    }

    /// Consecutive good samples counted towards recovery.
    pub fn good_run(&self) -> u32 {
        self.good_run
    }

    /// How often the safe state was entered (transitions from an empty set).
    pub fn entries(&self) -> u64 {
        self.entries
    }

    /// Last actuated thrust [N].
    pub fn last_output(&self) -> f64 {
        self.last_out
    }

    /// Take over from a thrust that is already being actuated [N].
    pub fn set_last_output(&mut self, f_u_n: f64) {
        self.last_out = self.clamp(f_u_n);
        self.trusted = self.last_out;
    }

    /// The thrust `SafeAction::Hold` holds [N].
    pub fn trusted_output(&self) -> f64 {
        self.trusted
    }

    /// An operator hold stops the advance: from now on, while the hold is
    /// active, the output ramps at `stop_rate_n_per_s` to `standstill_n`,
    /// the thrust that keeps the stopped shield against the face. The
    /// target is clamped to [f_min, the thrust being actuated] (a stop never
    /// pushes harder than the advance did), and the standstill trim may
    /// move it within [`STOP_TRIM_BAND_OF_P_MAX`] of P_max around that, never
    /// above the thrust being actuated. Called when the hold is engaged,
    /// before the first output of the hold.
    pub fn begin_stop(&mut self, standstill_n: f64) {
        let hi = self.last_out;
        let f = if standstill_n.is_finite() {
            standstill_n.clamp(self.cfg.f_min_n, hi)
        } else {
            hi
        };
        let band = STOP_TRIM_BAND_OF_P_MAX * self.cfg.p_max_n;
        self.stop_target = f;
        self.stop_band = ((f - band).max(self.cfg.f_min_n), (f + band).min(hi));
    }

    /// Standstill trim during an operator hold, once the output has reached
    /// the standstill thrust: move the target by `df_n` [N] (the controller
    /// passes minus a gain times the measured velocity, so a shield that
    /// still creeps forward gets less thrust and one pushed back more),
    /// kept inside the band [`Self::begin_stop`] set. Does nothing while
    /// the output is still ramping, or without an active hold. True when
    /// it trimmed.
    pub fn trim_stop(&mut self, df_n: f64) -> bool {
        let ramping = (self.last_out - self.stop_target).abs() > STOP_REACHED_N;
        if !self.active.contains(Fault::OperatorHold) || ramping || !df_n.is_finite() {
            return false;
        }
        let (lo, hi) = self.stop_band;
        self.stop_target = (self.stop_target + df_n).clamp(lo, hi);
        true
    }

    /// The shield has stopped during an operator hold while the output still
    /// ramps: the standstill thrust becomes the thrust being actuated. A
    /// stopped shield sits in its stiction, and every later change of its
    /// thrust moves it elastically by the change over the bristle stiffness
    /// (2 um per kN with the paper's friction): it is held with the thrust it
    /// stopped at. Does nothing once the ramp has ended or without an active
    /// hold; true when it took the thrust.
    pub fn settle_stop(&mut self) -> bool {
        let ramping = (self.last_out - self.stop_target).abs() > STOP_REACHED_N;
        if !self.active.contains(Fault::OperatorHold) || !ramping {
            return false;
        }
        self.stop_target = self.last_out.clamp(self.stop_band.0, self.stop_band.1);
        true
    }

    /// The standstill thrust an operator hold ramps to or holds [N].
    pub fn stop_target(&self) -> f64 {
        self.stop_target
    }

    /// The thrust to actuate: the clamped demand in normal state, the safe
    /// action otherwise. Always finite and in [f_min, P_max].
    pub fn output(&mut self, demand: f64, dt: f64) -> f64 {
        let dt = dt.max(0.0);
        let out = if self.active.is_empty() {
            let out = self.clamp(demand);
            self.trusted += (out - self.trusted) * (dt / TRUSTED_THRUST_TAU_S).min(1.0);
            out
        } else {
            let (target, rate) = if self.active.contains(Fault::OperatorHold) {
                // The operator's stop wins over any fault's action: the
                // standstill thrust is safe whatever else is wrong.
                (self.stop_target, self.cfg.stop_rate_n_per_s)
            } else {
                match self.cfg.action {
                    SafeAction::Hold { rate_n_per_s } => (self.trusted, rate_n_per_s),
                    SafeAction::Ramp {
                        target_n,
                        rate_n_per_s,
                    } => (target_n, rate_n_per_s),
                }
            };
            let step = (rate * dt).abs();
            let d = (target - self.last_out).clamp(-step, step);
            self.clamp(self.last_out + d)
        };
        self.last_out = out;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CFG: InterlockConfig = InterlockConfig {
        f_min_n: 1e5,
        p_max_n: 1.28e7,
        action: SafeAction::Hold { rate_n_per_s: 1e6 },
        stop_rate_n_per_s: 2e6,
        recovery_samples: 3,
        latch_law_faults: true,
    };

    #[test]
    fn clamps_and_rejects_non_finite() {
        let mut i = Interlock::new(CFG, 7.77e6);
        assert_eq!(i.output(2e7, 1e-3), 1.28e7);
        assert_eq!(i.output(-5.0, 1e-3), 1e5);
        assert_eq!(i.output(f64::NAN, 1e-3), 1e5);
        assert_eq!(i.output(f64::INFINITY, 1e-3), 1e5);
    }

    #[test]
    fn data_fault_recovers_after_good_samples() {
        let mut i = Interlock::new(CFG, 7.77e6);
        for _ in 0..5000 {
            i.output(9e6, 1e-3);
        }
        i.engage(Fault::StaleMeasurement);
        // Held at the thrust of the last second, approached at 1e6 N/s.
        assert!((i.output(1e7, 1e-3) - 9e6).abs() <= 1e3 + 1.0, "hold");
        assert!(!i.good_sample());
        assert!(!i.good_sample());
        assert!(i.good_sample());
        i.release();
        assert!(!i.is_safe());
        assert_eq!(i.entries(), 1);
    }

    #[test]
    fn law_fault_latches_until_acknowledged() {
        let mut i = Interlock::new(CFG, 7.77e6);
        i.engage(Fault::BarrierEscape);
        for _ in 0..10 {
            assert!(!i.good_sample());
        }
        assert!(i.acknowledge());
        for _ in 0..2 {
            assert!(!i.good_sample());
        }
        assert!(i.good_sample());
    }

    #[test]
    fn fault_indices_are_stable_and_dense() {
        for (i, f) in Fault::ALL.iter().enumerate() {
            assert_eq!(f.index(), i, "{f:?}");
            assert_eq!(Fault::from_index(i), Some(*f));
        }
        assert_eq!(Fault::from_index(Fault::COUNT), None);
        // Telemetry decodes these bits: they must never move.
        assert_eq!(FaultSet::only(Fault::OperatorHold).bits(), 1 << 9);
        assert_eq!(FaultSet::only(Fault::SchemaMismatch).bits(), 1 << 13);
    }

    #[test]
    fn fault_set_operations() {
        let mut s = FaultSet::EMPTY;
        assert!(s.is_empty() && s.iter().len() == 0 && s.iter().next().is_none());
        assert!(s.insert(Fault::Shutdown));
        assert!(!s.insert(Fault::Shutdown), "already in");
        assert!(s.insert(Fault::NonFiniteMeasurement));
        assert_eq!(s.len(), 2);
        assert!(s.contains(Fault::Shutdown) && !s.contains(Fault::PlantLost));
        let v: Vec<Fault> = s.iter().collect();
        assert_eq!(v, [Fault::NonFiniteMeasurement, Fault::Shutdown]);
        assert_eq!(FaultSet::from_bits(s.bits()), s);
        assert_eq!(FaultSet::from_bits(u32::MAX), FaultSet::ALL);
        assert_eq!(FaultSet::ALL.len(), Fault::COUNT);
        assert!(s.remove(Fault::Shutdown) && !s.remove(Fault::Shutdown));
        assert_eq!(s, FaultSet::only(Fault::NonFiniteMeasurement));
        assert_eq!(format!("{s}"), "non-finite measurement");
        assert_eq!(format!("{}", FaultSet::EMPTY), "none");
    }

    #[test]
    fn set_algebra_on_overlapping_sets() {
        // The oracles of the property tests (`is_subset`, `union`,
        // `difference`) are checked here on sets that overlap, so that a
        // wrong operator cannot make those tests pass vacuously.
        let a: FaultSet = [Fault::StaleMeasurement, Fault::OperatorHold]
            .into_iter()
            .collect();
        let b: FaultSet = [Fault::OperatorHold, Fault::Shutdown].into_iter().collect();
        let both = FaultSet::only(Fault::OperatorHold);
        let all3: FaultSet = [
            Fault::StaleMeasurement,
            Fault::OperatorHold,
            Fault::Shutdown,
        ]
        .into_iter()
        .collect();
        assert_eq!(a.union(b), all3, "the common fault stays in the union");
        assert_eq!(a.intersection(b), both);
        assert_eq!(a.difference(b), FaultSet::only(Fault::StaleMeasurement));
        assert!(both.is_subset(a) && both.is_subset(b) && a.is_subset(all3));
        assert!(!a.is_subset(b) && !all3.is_subset(a), "not a subset");
        assert!(FaultSet::EMPTY.is_subset(FaultSet::EMPTY) && !a.is_subset(FaultSet::EMPTY));
        assert_eq!(
            format!("{a}"),
            "stale measurement, operator hold",
            "descriptions in index order, comma separated"
        );
        assert_eq!(format!("{a:?}"), "{StaleMeasurement, OperatorHold}");
        assert_eq!(format!("{:?}", FaultSet::EMPTY), "{}");
        let mut it = all3.iter();
        assert_eq!((it.len(), it.size_hint()), (3, (3, Some(3))));
        it.next();
        assert_eq!(it.size_hint(), (2, Some(2)), "counts down as it goes");
    }

    #[test]
    fn every_fault_is_kept_and_the_earliest_is_primary() {
        let mut i = Interlock::new(CFG, 7.77e6);
        i.engage(Fault::StaleMeasurement);
        i.engage(Fault::BarrierEscape);
        i.engage(Fault::OperatorHold);
        i.engage(Fault::StaleMeasurement); // again: keeps its place
        assert_eq!(i.faults().len(), 3);
        assert_eq!(i.primary(), Some(Fault::StaleMeasurement));
        assert_eq!(
            i.latched(),
            [Fault::BarrierEscape, Fault::OperatorHold]
                .into_iter()
                .collect()
        );
        assert_eq!(i.entries(), 1, "one entry into the safe state");
        // The data fault clears after the recovery count; the latched ones stay.
        for _ in 0..3 {
            assert!(!i.good_sample());
        }
        assert_eq!(i.primary(), Some(Fault::BarrierEscape));
        assert!(!i.faults().contains(Fault::StaleMeasurement));
    }

    #[test]
    fn the_primary_reason_is_the_earliest_engaged_not_the_lowest_index() {
        let mut i = Interlock::new(CFG, 7.77e6);
        i.engage(Fault::Shutdown); // index 10
        i.engage(Fault::NonFiniteMeasurement); // index 0, later
        assert_eq!(i.primary(), Some(Fault::Shutdown));
        assert_eq!(i.reason(), Some(Fault::Shutdown));
        i.engage(Fault::StaleMeasurement);
        assert_eq!(i.primary(), Some(Fault::Shutdown), "still the first");
        assert_eq!(i.entries(), 1);
        assert!(i.is_latched(), "the shutdown latches");
        assert!(!Interlock::new(CFG, 7.77e6).is_latched());
    }

    #[test]
    fn the_held_thrust_follows_the_output_over_a_second_and_a_take_over_sets_it() {
        let mut i = Interlock::new(CFG, 7.77e6);
        assert_eq!((i.last_output(), i.trusted_output()), (7.77e6, 7.77e6));
        assert_eq!(i.output(9e6, 0.25), 9e6);
        assert_eq!(i.trusted_output(), 7.77e6 + (9e6 - 7.77e6) * 0.25);
        // An interval longer than the time constant goes all the way, no further.
        i.output(9e6, 2.5);
        assert_eq!(i.trusted_output(), 9e6);
        i.set_last_output(5e6);
        assert_eq!((i.last_output(), i.trusted_output()), (5e6, 5e6));
        i.set_last_output(2e7);
        assert_eq!(
            (i.last_output(), i.trusted_output()),
            (CFG.p_max_n, CFG.p_max_n)
        );
        i.set_last_output(f64::NAN);
        assert_eq!(
            i.last_output(),
            CFG.p_max_n,
            "a non-finite take-over keeps the last"
        );
    }

    #[test]
    fn release_restarts_the_recovery_count() {
        let mut i = Interlock::new(CFG, 7.77e6);
        i.engage(Fault::StaleMeasurement);
        let n = CFG.recovery_samples;
        for k in 1..n {
            assert!(!i.good_sample());
            assert_eq!(i.good_run(), k);
        }
        assert!(i.good_sample(), "the set is empty after the recovery count");
        assert_eq!(i.good_run(), n);
        i.release();
        assert!(!i.is_safe() && i.good_run() == 0 && !i.is_latched());
        // A second entry counts again.
        i.engage(Fault::PlantLost);
        assert_eq!(i.entries(), 2);
        assert!(i.is_safe());
    }

    #[test]
    fn acknowledge_and_resume_clear_only_their_own_latches() {
        let mut i = Interlock::new(CFG, 7.77e6);
        i.engage(Fault::OperatorHold);
        i.engage(Fault::InconsistentMeasurement);
        i.engage(Fault::Shutdown);
        assert!(i.acknowledge(), "the sensor fault");
        assert!(!i.acknowledge(), "nothing acknowledgeable left");
        assert!(i.latched().contains(Fault::OperatorHold));
        assert!(i.resume());
        for _ in 0..100 {
            assert!(!i.good_sample());
        }
        // The shutdown is never cleared.
        assert_eq!(i.faults(), FaultSet::only(Fault::Shutdown));
        assert!(!i.resume() && !i.acknowledge());
        i.release();
        assert!(i.is_safe(), "release never drops a latched fault");
    }

    #[test]
    fn a_cleared_latch_still_needs_the_recovery_count() {
        let mut i = Interlock::new(CFG, 7.77e6);
        i.engage(Fault::OperatorHold);
        for _ in 0..10 {
            assert!(!i.good_sample());
        }
        assert!(i.resume());
        assert!(i.faults().contains(Fault::OperatorHold), "until recovered");
        assert!(!i.good_sample());
        assert!(!i.good_sample());
        assert!(i.good_sample());
        i.release();
        assert!(!i.is_safe());
        i.engage(Fault::PlantLost);
        assert_eq!(i.entries(), 2);
    }

    #[test]
    fn a_law_fault_need_not_latch() {
        let cfg = InterlockConfig {
            latch_law_faults: false,
            ..CFG
        };
        let mut i = Interlock::new(cfg, 7.77e6);
        i.engage(Fault::BarrierEscape);
        assert!(!i.is_latched());
        assert!(!i.good_sample() && !i.good_sample() && i.good_sample());
    }

    #[test]
    fn a_frozen_displacement_is_caught_within_a_second() {
        let l = ValidationLimits {
            x1_min_m: -1.0,
            x1_max_m: 10.0,
            x2_max_abs_mps: 0.1,
            max_jump_m: 0.01,
            consistency_limit_m: 5e-4,
            consistency_tau_s: 2.0,
        };
        let mut k = KinematicCheck::default();
        // A real machine at 1 mm/s with noise stays consistent for minutes.
        let mut x1 = 0.0;
        let mut seed = 1u64;
        for _ in 0..300_000 {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            let noise = (seed % 2001) as f64 * 1e-9 - 1e-6;
            let prev = (x1, 1e-3, 1e-3);
            x1 += 1e-6;
            assert_eq!(
                k.check(&l, x1 + noise, 1e-3 + noise * 10.0, Some(prev)),
                None
            );
        }
        // Then x1 freezes while x2 still reads 1 mm/s.
        let frozen = x1;
        let caught = (1..2000).find(|_| {
            k.check(&l, frozen, 1e-3, Some((frozen, 1e-3, 1e-3)))
                .is_some()
        });
        let ms = caught.expect("frozen sensor detected");
        assert!(ms < 1000, "detected after {ms} ms");
    }

    #[test]
    fn hold_returns_to_the_thrust_of_the_last_second_not_a_runaway() {
        let mut i = Interlock::new(CFG, 7.77e6);
        for _ in 0..5000 {
            i.output(1.2e7, 1e-3);
        }
        // The law runs away for 50 ms before the fault is detected.
        for _ in 0..50 {
            i.output(1e5, 1e-3);
        }
        i.engage(Fault::BarrierEscape);
        let held = i.trusted_output();
        assert!(held > 1.1e7, "trusted thrust {held}");
        let mut f = 0.0;
        // From 0.1 MN back to the held thrust at 1e6 N/s: about 11.3 s.
        for _ in 0..12_000 {
            f = i.output(0.0, 1e-3);
        }
        assert!((f - held).abs() < 1.0, "held {f}, expected {held}");
    }

    #[test]
    fn an_operator_hold_ramps_to_the_standstill_thrust_at_the_stop_rate() {
        let mut i = Interlock::new(CFG, 1.2e7);
        i.engage(Fault::OperatorHold);
        assert_eq!(i.stop_target(), 1.2e7, "until named, the thrust in effect");
        i.begin_stop(8.5e6);
        assert_eq!(i.stop_target(), 8.5e6);
        // 2e6 N/s, not the fault action's 1e6 N/s, and not to the trusted thrust.
        assert_eq!(i.output(1.28e7, 0.5), 1.1e7);
        assert_eq!(i.output(1.28e7, 0.5), 1.0e7);
        for _ in 0..10 {
            i.output(1.28e7, 0.5);
        }
        assert_eq!(i.last_output(), 8.5e6);
        // Another fault engaged during the hold does not change the target.
        i.engage(Fault::StaleMeasurement);
        assert_eq!(i.output(1.28e7, 0.5), 8.5e6);
        // A second hold keeps the standstill thrust it already ramps to.
        i.engage(Fault::OperatorHold);
        assert_eq!(i.stop_target(), 8.5e6);
        // Once the hold is resumed and gone, the fault's own action applies:
        // the trusted thrust (1.2e7 from the start) at 1e6 N/s.
        i.resume();
        for _ in 0..CFG.recovery_samples {
            i.good_sample();
        }
        assert!(!i.faults().contains(Fault::OperatorHold));
        assert!(i.faults().contains(Fault::StaleMeasurement) || !i.is_safe());
        let mut j = Interlock::new(CFG, 1.2e7);
        j.engage(Fault::StaleMeasurement);
        j.begin_stop(5e6);
        assert_eq!(
            j.output(0.0, 0.5),
            1.2e7,
            "without a hold the stop target is not used"
        );
    }

    #[test]
    fn faults_and_a_second_hold_during_the_stop_ramp_keep_its_target() {
        let mut i = Interlock::new(CFG, 1.2e7);
        i.engage(Fault::OperatorHold);
        i.begin_stop(8.5e6);
        assert_eq!(i.output(1.28e7, 0.5), 1.1e7);
        i.engage(Fault::StaleMeasurement);
        assert_eq!(i.stop_target(), 8.5e6, "another fault mid-ramp");
        assert_eq!(i.output(1.28e7, 0.5), 1.0e7);
        i.engage(Fault::OperatorHold);
        assert_eq!(i.stop_target(), 8.5e6, "a second hold mid-ramp");
        assert_eq!(i.output(1.28e7, 0.5), 9.0e6);
        // Once resumed and cleared, a new hold starts from the thrust in
        // effect, not from the old hold's target.
        let mut k = Interlock::new(CFG, 9.0e6);
        k.engage(Fault::OperatorHold);
        k.begin_stop(8.5e6);
        k.output(0.0, 1.0);
        assert_eq!(k.last_output(), 8.5e6);
        k.resume();
        for _ in 0..CFG.recovery_samples {
            k.good_sample();
        }
        assert!(!k.is_safe());
        k.release();
        assert_eq!(k.output(1.0e7, 1e-3), 1.0e7);
        k.engage(Fault::OperatorHold);
        assert_eq!(
            k.stop_target(),
            1.0e7,
            "a new hold keeps the thrust in effect"
        );
        assert_eq!(k.output(0.0, 1.0), 1.0e7);
    }

    #[test]
    fn a_shield_that_stops_during_the_ramp_keeps_the_thrust_it_stopped_at() {
        let mut i = Interlock::new(CFG, 1.2e7);
        assert!(!i.settle_stop(), "no hold: nothing to settle");
        i.engage(Fault::OperatorHold);
        i.begin_stop(8e6);
        assert_eq!(i.output(0.0, 0.5), 1.1e7);
        assert!(i.settle_stop());
        assert_eq!(i.stop_target(), 1.1e7);
        assert_eq!(i.output(0.0, 0.5), 1.1e7, "held where it stopped");
        assert!(!i.settle_stop(), "the ramp has ended: nothing to settle");
        assert_eq!(i.stop_target(), 1.1e7);
        // Exactly STOP_REACHED_N away counts as reached; further is ramping.
        let mut j = Interlock::new(CFG, 5e6 + STOP_REACHED_N);
        j.engage(Fault::OperatorHold);
        j.begin_stop(5e6);
        assert!(!j.settle_stop());
        assert_eq!(j.stop_target(), 5e6);
        let mut k = Interlock::new(CFG, 5e6 + 2.0 * STOP_REACHED_N);
        k.engage(Fault::OperatorHold);
        k.begin_stop(5e6);
        assert!(k.settle_stop());
        assert_eq!(k.stop_target(), 5e6 + 2.0 * STOP_REACHED_N);
        // After RESUME (the hold still active until the recovery count) a
        // ramp still in progress settles; once the hold is gone, nothing.
        let mut r = Interlock::new(CFG, 1.2e7);
        r.engage(Fault::OperatorHold);
        r.engage(Fault::BarrierEscape);
        r.begin_stop(8e6);
        r.output(0.0, 0.5);
        r.resume();
        for _ in 0..CFG.recovery_samples {
            r.good_sample();
        }
        assert!(!r.faults().contains(Fault::OperatorHold) && r.is_safe());
        assert!(!r.settle_stop(), "no hold any more");
    }

    #[test]
    fn the_standstill_thrust_is_clamped_to_f_min_and_the_thrust_in_effect() {
        let mut i = Interlock::new(CFG, 9e6);
        i.engage(Fault::OperatorHold);
        i.begin_stop(1.1e7);
        assert_eq!(i.stop_target(), 9e6, "a stop never pushes harder");
        i.begin_stop(-3e6);
        assert_eq!(i.stop_target(), CFG.f_min_n);
        i.begin_stop(f64::NAN);
        assert_eq!(i.stop_target(), 9e6, "unknown: hold the thrust in effect");
        i.begin_stop(f64::NEG_INFINITY);
        assert_eq!(i.stop_target(), 9e6);
    }

    #[test]
    fn the_standstill_trim_moves_the_target_inside_its_band_once_reached() {
        let band = STOP_TRIM_BAND_OF_P_MAX * CFG.p_max_n;
        let mut i = Interlock::new(CFG, 1.2e7);
        assert!(!i.trim_stop(-1e3), "no hold: no trim");
        i.engage(Fault::OperatorHold);
        i.begin_stop(6e6);
        assert!(!i.trim_stop(-1e3), "still ramping: no trim");
        assert_eq!(i.stop_target(), 6e6);
        for _ in 0..4 {
            i.output(0.0, 1.0);
        }
        assert_eq!(i.last_output(), 6e6);
        assert!(i.trim_stop(-1e3));
        assert_eq!(i.stop_target(), 6e6 - 1e3);
        assert!(!i.trim_stop(-1e3), "the output has not followed yet");
        i.output(0.0, 1.0);
        assert!(i.trim_stop(2.5e3));
        assert_eq!(i.stop_target(), 6e6 + 1.5e3);
        assert!(!i.trim_stop(1.0), "below the raised target: ramping");
        i.output(0.0, 1.0);
        assert_eq!(i.last_output(), 6e6 + 1.5e3);
        assert!(!i.trim_stop(f64::NAN), "a non-finite correction is ignored");
        assert_eq!(i.stop_target(), 6e6 + 1.5e3);
        assert!(i.trim_stop(-1e9));
        assert_eq!(i.stop_target(), 6e6 - band, "the band's floor");
        i.output(0.0, 10.0);
        assert!(i.trim_stop(1e9));
        assert_eq!(i.stop_target(), 6e6 + band, "the band's ceiling");
        // The ceiling is the thrust in effect at the stop, when that is lower.
        let mut j = Interlock::new(CFG, 7e6);
        j.engage(Fault::OperatorHold);
        j.begin_stop(6.5e6);
        j.output(0.0, 1.0);
        assert!(j.trim_stop(1e9));
        assert_eq!(j.stop_target(), 7e6);
        // The floor is f_min when the band reaches below it.
        let mut k = Interlock::new(CFG, 2e6);
        k.engage(Fault::OperatorHold);
        k.begin_stop(1e6);
        k.output(0.0, 1.0);
        assert!(k.trim_stop(-1e9));
        assert_eq!(k.stop_target(), CFG.f_min_n);
    }

    #[test]
    fn the_trim_waits_until_the_output_is_within_one_newton_of_the_target() {
        let mut i = Interlock::new(CFG, 5e6 + STOP_REACHED_N);
        i.engage(Fault::OperatorHold);
        i.begin_stop(5e6);
        assert!(i.trim_stop(-10.0), "exactly STOP_REACHED_N away: reached");
        let mut j = Interlock::new(CFG, 5e6 + 2.0 * STOP_REACHED_N);
        j.engage(Fault::OperatorHold);
        j.begin_stop(5e6);
        assert!(!j.trim_stop(-10.0), "further: still ramping");
        let mut k = Interlock::new(CFG, 5e6 - 2.0 * STOP_REACHED_N);
        k.engage(Fault::OperatorHold);
        k.begin_stop(5e6 - 4.0 * STOP_REACHED_N);
        k.output(0.0, 1e-9);
        assert!(!k.trim_stop(-10.0), "below the target by more: ramping");
    }

    #[test]
    fn ramp_moves_at_the_configured_rate() {
        let cfg = InterlockConfig {
            action: SafeAction::Ramp {
                target_n: 5e6,
                rate_n_per_s: 1e6,
            },
            ..CFG
        };
        let mut i = Interlock::new(cfg, 7e6);
        i.engage(Fault::PlantLost);
        assert!((i.output(0.0, 0.5) - 6.5e6).abs() < 1e-6);
        for _ in 0..10 {
            i.output(0.0, 0.5);
        }
        assert_eq!(i.last_output(), 5e6);
    }

    #[test]
    fn validation_catches_each_fault() {
        let l = ValidationLimits {
            x1_min_m: -1.0,
            x1_max_m: 10.0,
            x2_max_abs_mps: 0.1,
            max_jump_m: 0.01,
            consistency_limit_m: 5e-4,
            consistency_tau_s: 2.0,
        };
        assert_eq!(
            Interlock::validate(&l, f64::NAN, 0.0, None),
            Some(Fault::NonFiniteMeasurement)
        );
        assert_eq!(
            Interlock::validate(&l, 0.0, f64::INFINITY, None),
            Some(Fault::NonFiniteMeasurement)
        );
        assert_eq!(
            Interlock::validate(&l, 11.0, 0.0, None),
            Some(Fault::OutOfRangeMeasurement)
        );
        assert_eq!(
            Interlock::validate(&l, 0.0, 0.2, None),
            Some(Fault::OutOfRangeMeasurement)
        );
        assert_eq!(
            Interlock::validate(&l, 1.0, 0.0, Some((0.0, 0.0, 1e-3))),
            Some(Fault::MeasurementJump)
        );
        assert_eq!(
            Interlock::validate(&l, 1e-6, 1e-3, Some((0.0, 1e-3, 1e-3))),
            None
        );
    }

    /// Each limit is inclusive: a reading on it is good, the next f64
    /// beyond it is not (binary fractions, so the arithmetic is exact).
    #[test]
    fn validation_limits_are_inclusive_to_the_last_bit() {
        let l = ValidationLimits {
            x1_min_m: -1.0,
            x1_max_m: 8.0,
            x2_max_abs_mps: 0.125,
            max_jump_m: 0.25,
            consistency_limit_m: 0.5,
            consistency_tau_s: 1e300,
        };
        let v = |x1: f64, x2: f64, prev| Interlock::validate(&l, x1, x2, prev);
        let out = Some(Fault::OutOfRangeMeasurement);
        for (x1, x2) in [(-1.0, 0.0), (8.0, 0.0), (0.0, 0.125), (0.0, -0.125)] {
            assert_eq!(v(x1, x2, None), None, "({x1}, {x2}) is on a limit");
        }
        for (x1, x2) in [
            (f64::next_down(-1.0), 0.0),
            (f64::next_up(8.0), 0.0),
            (0.0, f64::next_up(0.125)),
            (0.0, f64::next_down(-0.125)),
        ] {
            assert_eq!(v(x1, x2, None), out, "({x1}, {x2}) is beyond a limit");
        }
        // The jump: x1 against x1p + x2p dt = 1 + 0.5 * 0.5 = 1.25.
        let prev = Some((1.0, 0.5, 0.5));
        assert_eq!(v(1.5, 0.0, prev), None, "0.25 off: on the limit");
        assert_eq!(v(1.0, 0.0, prev), None, "-0.25 off: on the limit");
        assert_eq!(v(1.5 + 1e-12, 0.0, prev), Some(Fault::MeasurementJump));
        assert_eq!(v(1.0 - 1e-12, 0.0, prev), Some(Fault::MeasurementJump));
        // The same prediction with x2p 0: 1.25 is then 0.25 off, still on.
        assert_eq!(v(1.25, 0.0, Some((1.0, 0.0, 0.5))), None);
        assert_eq!(
            v(1.375, 0.0, Some((1.0, 0.0, 0.5))),
            Some(Fault::MeasurementJump)
        );
        // The consistency residual: a disagreement equal to the limit is
        // consistent, one beyond it is not (no decay at tau = 1e300).
        let mut k = KinematicCheck::default();
        assert_eq!(k.check(&l, 0.5, 0.0, Some((0.0, 0.0, 0.5))), None);
        assert_eq!(k.residual_m(), 0.5);
        let mut k = KinematicCheck::default();
        assert_eq!(
            k.check(&l, f64::next_up(0.5), 0.0, Some((0.0, 0.0, 0.5))),
            Some(Fault::InconsistentMeasurement)
        );
        let mut k = KinematicCheck::default();
        assert_eq!(k.check(&l, -0.5, 0.0, Some((0.0, 0.0, 0.5))), None);
        assert_eq!(k.residual_m(), -0.5);
    }

    /// The limits of the shared test fixture.
    fn derived_limits() -> ValidationLimits {
        crate::ControllerConfig::example(crate::LawKind::Backstepping).limits
    }

    /// Derived velocity: a 1 um stroke sensor on a machine crawling at
    /// 0.1 mm/s repeats each reading for 10 samples; the estimate predicts
    /// 1 um over them, far below the frozen distance: never a fault. A
    /// standing machine whose estimate is noise below 10 um/s neither.
    #[test]
    fn derived_slow_motion_and_standstill_are_not_a_frozen_sensor() {
        let l = derived_limits();
        for v in [1e-4, 0.0] {
            let mut k = KinematicCheck::default();
            let mut prev = None;
            for i in 0..60_000u32 {
                let t = f64::from(i) * 1e-3;
                let x1 = (v * t / 1e-6).floor() * 1e-6;
                // The estimate: the speed, or noise below the threshold.
                let x2 = v + 5e-6 * (f64::from(i) * 0.7).sin();
                assert_eq!(k.check_derived(&l, 2e-5, x1, x2, prev), None, "{v} {t}");
                prev = Some((x1, x2, 1e-3));
            }
        }
    }

    /// Derived velocity: x1 frozen while the estimate says 1 mm/s is caught
    /// once 20 um of travel are predicted (about 20 samples).
    #[test]
    fn derived_frozen_x1_is_caught_by_the_predicted_travel() {
        let l = derived_limits();
        let mut k = KinematicCheck::default();
        let x1 = 0.01;
        let caught = (0..100).find(|_| {
            k.check_derived(&l, 2e-5, x1, 1e-3, Some((x1, 1e-3, 1e-3)))
                .is_some()
        });
        // 20 or 21 repeats of 1 um, as the sum rounds.
        assert!(matches!(caught, Some(20 | 21)), "{caught:?}");
    }

    /// Limits that only the frozen-sensor rules can trip.
    fn only_frozen() -> ValidationLimits {
        ValidationLimits {
            consistency_limit_m: 1e9,
            consistency_tau_s: 1e9,
            ..derived_limits()
        }
    }

    /// The predicted travel over repeated x1 is the sum of x2 dt, with its
    /// sign; a speed at the threshold exactly does not count, and a travel
    /// equal to the frozen distance is not yet a fault. Values in binary
    /// fractions, so every sum is exact.
    #[test]
    fn derived_frozen_travel_sums_and_its_boundaries() {
        let l = only_frozen();
        let mut k = KinematicCheck::default();
        let prev = Some((1.0, 0.0, 0.25));
        assert_eq!(k.check_derived(&l, 0.5, 1.0, 0.5, prev), None);
        assert_eq!(k.frozen_travel_m(), 0.0, "the first reading is no repeat");
        for n in 1..=4 {
            assert_eq!(k.check_derived(&l, 0.5, 1.0, 0.5, prev), None, "{n}");
            assert_eq!(k.frozen_travel_m(), 0.125 * f64::from(n));
        }
        // 0.5 m predicted: equal to the distance, still no fault; one more
        // repeat passes it.
        assert_eq!(
            k.check_derived(&l, 0.5, 1.0, 0.5, prev),
            Some(Fault::InconsistentMeasurement)
        );
        assert_eq!(k.frozen_travel_m(), 0.0, "the trip starts afresh");
        // Backwards: the travel keeps its sign.
        let mut k = KinematicCheck::default();
        for _ in 0..3 {
            k.check_derived(&l, 10.0, 1.0, -0.5, prev);
        }
        assert_eq!(k.frozen_travel_m(), -0.25);
        // At the standing-machine threshold exactly: nothing is predicted.
        let mut k = KinematicCheck::default();
        for _ in 0..10 {
            k.check_derived(&l, 10.0, 1.0, FROZEN_MIN_SPEED_MPS, prev);
        }
        assert_eq!(k.frozen_travel_m(), 0.0);
        // A new reading ends the run.
        let mut k = KinematicCheck::default();
        for _ in 0..3 {
            k.check_derived(&l, 10.0, 1.0, 0.5, prev);
        }
        assert!(k.frozen_travel_m() > 0.0);
        k.check_derived(&l, 10.0, 1.5, 0.5, prev);
        assert_eq!(k.frozen_travel_m(), 0.0);
    }

    /// The residual against an independent sum, and what `reset` forgets.
    #[test]
    fn the_kinematic_residual_is_the_leaky_sum_and_reset_forgets_it() {
        let l = ValidationLimits {
            consistency_limit_m: 1.0,
            consistency_tau_s: 2.0,
            ..derived_limits()
        };
        let mut k = KinematicCheck::default();
        // x1 advances 0.25 a sample while x2 says 0 (dt 0.5): each sample
        // adds 0.25 to the residual, which decays by exp(-0.25) per sample.
        let decay = (-0.25f64).exp();
        let mut r = 0.0;
        let mut x1 = 0.0;
        assert_eq!(k.check(&l, x1, 0.0, None), None);
        assert_eq!(k.residual_m(), 0.0);
        for n in 1..=3 {
            let x1p = x1;
            x1 += 0.25;
            r = r * decay + 0.25;
            assert_eq!(k.check(&l, x1, 0.0, Some((x1p, 0.0, 0.5))), None, "{n}");
            assert!(
                (k.residual_m() - r).abs() < 1e-15,
                "{} vs {r}",
                k.residual_m()
            );
        }
        assert!(r > 0.59 && r * decay + 0.6 > 1.0 && r < 1.0);
        // Without reset the next 0.6 of disagreement passes the 1 m limit;
        // after it, the residual starts from zero and the same sample passes.
        let mut tripped = k;
        assert_eq!(
            tripped.check(&l, x1 + 0.6, 0.0, Some((x1, 0.0, 0.5))),
            Some(Fault::InconsistentMeasurement)
        );
        assert_eq!(tripped.residual_m(), 0.0, "a trip resets");
        k.reset();
        assert_eq!(k.residual_m(), 0.0);
        assert_eq!(k.check(&l, x1 + 0.6, 0.0, Some((x1, 0.0, 0.5))), None);
        // reset also forgets the repeated readings of the frozen rule.
        let mut k = KinematicCheck::default();
        let p = Some((1.0, 1e-3, 1e-3));
        for _ in 0..FROZEN_REPEATS {
            assert_eq!(k.check(&only_frozen(), 1.0, 1e-3, p), None);
        }
        let mut unreset = k;
        assert_eq!(
            unreset.check(&only_frozen(), 1.0, 1e-3, p),
            Some(Fault::InconsistentMeasurement),
            "the reading repeated FROZEN_REPEATS times after the first is frozen"
        );
        k.reset();
        assert_eq!(k.check(&only_frozen(), 1.0, 1e-3, p), None, "counts from 0");
        // A standing machine repeats its readings: at the threshold speed
        // exactly, or below it, no count.
        for x2 in [FROZEN_MIN_SPEED_MPS, -FROZEN_MIN_SPEED_MPS, 0.0] {
            let mut k = KinematicCheck::default();
            for n in 0..3 * FROZEN_REPEATS {
                assert_eq!(k.check(&only_frozen(), 1.0, x2, p), None, "{x2} {n}");
            }
        }
        let mut k = KinematicCheck::default();
        for _ in 0..3 {
            k.check_derived(&only_frozen(), 10.0, 1.0, 0.5, Some((1.0, 0.0, 0.25)));
        }
        k.reset();
        assert_eq!(k.frozen_travel_m(), 0.0);
    }
}
