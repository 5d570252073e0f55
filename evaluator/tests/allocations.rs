//! Steady-state evaluation allocates nothing per team (a counting global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use stepstone_evaluator::kernel::Kernel;
use stepstone_evaluator::{Batch, Evaluator};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

struct Counting;

thread_local! {
    /// Allocations made by this thread while counting is on.
    static COUNT: Cell<Option<u64>> = const { Cell::new(None) };
}

// SAFETY: forwards to the system allocator; the counter is a thread-local `Cell`.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get().map(|n| n + 1)));
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get().map(|n| n + 1)));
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
