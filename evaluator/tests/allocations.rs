//! Steady-state evaluation allocates nothing per team, and `Evaluator::working_bytes` is a
//! lower bound of what an evaluator allocates (a counting global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use stepstone_evaluator::kernel::Kernel;
use stepstone_evaluator::{Batch, Evaluator};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

struct Counting;

thread_local! {
    /// Allocations made by this thread while counting is on.
    static COUNT: Cell<Option<u64>> = const { Cell::new(None) };
    /// Bytes this thread has allocated and not freed, and the most of them since the mark.
    static LIVE: Cell<(i64, i64)> = const { Cell::new((0, 0)) };
}

fn track(delta: i64) {
    let _ = LIVE.try_with(|l| {
        let (live, peak) = l.get();
        l.set((live + delta, peak.max(live + delta)));
    });
}

// SAFETY: forwards to the system allocator; the counter is a thread-local `Cell`.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get().map(|n| n + 1)));
        track(layout.size() as i64);
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        track(-(layout.size() as i64));
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get().map(|n| n + 1)));
        track(new_size as i64 - layout.size() as i64);
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn allocations_of(f: impl FnOnce()) -> u64 {
    COUNT.with(|c| c.set(Some(0)));
    f();
    COUNT.with(|c| c.replace(None)).unwrap_or(0)
}

#[test]
fn steady_state_evaluation_allocates_nothing() {
    for text in ["coupling = 3", "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]"] {
        let domain = Domain::from_toml(text).unwrap();
        for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
            let mut evaluator = Evaluator::for_seed(&domain, 1).with_kernel(kernel).unwrap();
            let teams = 30;
            let weights: Vec<f32> =
                (0..teams * evaluator.team_len()).map(|k| ((k * 31 % 97) as f32 / 40.0) - 1.2).collect();
            let failed = vec![false; domain.n_rovers()];
            let mut out = vec![AgentOutcome::default(); teams * domain.n_rovers()];
            for kind in RewardKind::ALL {
                let batch = Batch { weights: &weights, failed: &failed, kind };
                // Warm-up sizes every buffer.
                evaluator.evaluate(&batch, &mut out).unwrap();
                evaluator.evaluate(&batch, &mut out).unwrap();
                let n = allocations_of(|| {
                    for _ in 0..5 {
                        evaluator.evaluate(&batch, &mut out).unwrap();
                    }
                });
                assert_eq!(n, 0, "{text}, kernel {}, {}: {n} allocations in steady state", kernel.name(), kind.name());
            }
        }
    }
    // The counter works: a Vec allocates.
    assert!(allocations_of(|| drop(std::hint::black_box(vec![1u8; 64]))) > 0);
}

/// The most bytes live at once while `f` runs, above what was live before.
fn peak_bytes_of(f: impl FnOnce()) -> u64 {
    let base = LIVE.with(|l| {
        let (live, _) = l.get();
        l.set((live, live));
        live
    });
    f();
    (LIVE.with(|l| l.get().1) - base).max(0) as u64
}

#[test]
fn working_bytes_is_a_lower_bound_that_follows_the_largest_buffers() {
    let domains = [
        "coupling = 3",
        "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]",
        "coupling = 3\nrovers = [192]\npois = 160",
        "coupling = 3\nrovers = [24]\npois = 200\nsteps = 400",
    ];
    for text in domains {
        let domain = Domain::from_toml(text).unwrap();
        for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
            let teams = 16;
            let failed = vec![false; domain.n_rovers()];
            let mut out = vec![AgentOutcome::default(); teams * domain.n_rovers()];
            let weights = vec![0.1f32; teams * domain.n_rovers() * domain.n_weights()];
            let peak = peak_bytes_of(|| {
                let mut evaluator = Evaluator::for_seed(&domain, 1).with_kernel(kernel).unwrap();
                for kind in RewardKind::ALL {
                    evaluator.evaluate(&Batch { weights: &weights, failed: &failed, kind }, &mut out).unwrap();
                }
            });
            let bound = Evaluator::working_bytes(&domain, kernel);
            let name = kernel.name();
            assert!(bound <= peak, "{text}, {name}: working_bytes {bound} above the {peak} bytes allocated");
            // On the lane kernels, where the team or the states are large, it is most of it.
            if kernel != Kernel::Scalar && domain.n_rovers() >= 24 {
                assert!(bound * 2 >= peak, "{text}, {name}: working_bytes {bound}, allocated {peak}");
            }
        }
    }
}
