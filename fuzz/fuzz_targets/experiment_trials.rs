//! Any small valid experiment, run: no panic, and every trial's curve well formed (steps rising
//! to the last one, calls to G never falling, performance finite and at least 0, at most 1 in
//! the stateless domain, a mean `c_i` exactly for D++), with the same records when each batch
//! is split over threads as when it is not. The input is one byte (the generations or
//! episodes, 1 to 6, and which trials run), then the experiment's TOML; its trial count and
//! length are overridden, and large domains and populations are skipped, so an input runs in
//! milliseconds.
#![no_main]

use std::sync::atomic::AtomicBool;

use libfuzzer_sys::fuzz_target;
use stepstone::eval::InProcess;
use stepstone::experiment::{Experiment, Overrides, Setting};
use stepstone::runner::{TrialRecord, run_unit, units};
use stepstone_evaluator::Kernel;
use stepstone_shared::RewardKind;

/// Units run per input, spread over the experiment's (every reward and sweep value has some).
const MAX_UNITS: usize = 6;

fuzz_target!(|data: &[u8]| {
    let Some((&head, rest)) = data.split_first() else { return };
    let Ok(text) = std::str::from_utf8(rest) else { return };
    let length = 1 + u32::from(head % 6);
    let overrides = Overrides { trials: Some(2), generations: Some(length), seed: None };
    let Ok(experiment) = Experiment::parse(text, &overrides) else { return };
    for variant in &experiment.variants {
        let small = match &variant.setting {
            Setting::Rover { domain, learner, .. } => {
                let teams = 2 * learner.pool_size;
                domain.n_rovers() <= 16
                    && domain.n_pois <= 16
                    && domain.steps <= 30
                    && domain.hidden <= 16
                    && teams <= 128
            }
            Setting::Stateless(p) => u64::from(p.agents) * u64::from(p.pois) <= 4000 && p.optimum_steps() <= 1_000_000,
        };
        if !small {
            return;
        }
    }
    let all = units(&experiment);
    let stride = all.len().div_ceil(MAX_UNITS).max(1);
    let offset = usize::from(head / 6) % stride;
    let stop = AtomicBool::new(false);
    let run = |unit, backend: &InProcess| -> TrialRecord {
        run_unit(&experiment, unit, backend, &stop).expect("a valid experiment's trial runs").expect("not stopped")
    };
    for &unit in all.iter().skip(offset).step_by(stride) {
        let exact = InProcess { parallel_teams: false, kernel: Kernel::Portable };
        let record = run(unit, &exact);
        let split = run(unit, &InProcess { parallel_teams: true, ..exact });
        assert_eq!(record, split, "{unit:?}: a batch split over threads changed the trial");
        let stateless = matches!(experiment.variants[unit.variant].setting, Setting::Stateless(_));
        check_curve(&record, length, stateless);
        let best = Kernel::best();
        if !best.exact() {
            check_curve(&run(unit, &InProcess { parallel_teams: false, kernel: best }), length, stateless);
        }
    }
});

fn check_curve(record: &TrialRecord, length: u32, stateless: bool) {
    let points = &record.points;
    assert!(!points.is_empty(), "{:?}: no point recorded", record.unit);
    assert_eq!(points.last().map(|p| p.step), Some(length - 1), "{:?}: the last step is recorded", record.unit);
    for pair in points.windows(2) {
        assert!(pair[0].step < pair[1].step, "{:?}: steps {pair:?}", record.unit);
        assert!(pair[0].calls_to_g <= pair[1].calls_to_g, "{:?}: calls to G fell: {pair:?}", record.unit);
    }
    for p in points {
        assert!(p.performance.is_finite() && p.performance >= 0.0, "{:?}: {p:?}", record.unit);
        if stateless {
            assert!(p.performance <= 1.0 + 1e-12, "{:?}: above the optimum: {p:?}", record.unit);
        }
        let dpp = record.unit.reward == RewardKind::Dpp;
        assert_eq!(p.mean_c.is_some(), dpp, "{:?}: mean c_i {p:?}", record.unit);
        if let Some(c) = p.mean_c {
            assert!(c.is_finite() && c >= 0.0, "{:?}: {p:?}", record.unit);
        }
    }
}
