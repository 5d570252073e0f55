//! Seed streams (SPEC section 6).
//!
//! Every random number of a trial comes from a xoshiro generator derived from the trial seed
//! and a stream id, never from thread or process identity, so a trial's results do not depend
//! on how its work is split.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

/// The generator every stream uses.
pub type StreamRng = Xoshiro256PlusPlus;

/// The independent random streams of a trial.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// POI positions and values, rover start positions and headings.
    World = 1,
    /// Initial policy weights.
    Init = 2,
    /// Offspring mutation.
    Mutation = 3,
    /// Team formation (pool shuffles).
    Shuffle = 4,
    /// Epsilon-greedy selection.
    Selection = 5,
    /// Which rovers fail in robustness runs.
    Failures = 6,
    /// Action choice of the stateless domain's Monte Carlo learners.
    Exploration = 7,
}

/// SplitMix64's finaliser: a bijective mix with full avalanche, used to turn (seed, stream,
/// index) into independent 64-bit seeds.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator of `stream` for the trial seeded `seed`; `index` separates sub-streams (for
/// example one per generation) without any of them depending on how many were drawn before.
pub fn stream_rng(seed: u64, stream: Stream, index: u64) -> StreamRng {
    StreamRng::seed_from_u64(stream_key(seed, stream, index))
}

fn stream_key(seed: u64, stream: Stream, index: u64) -> u64 {
    mix64(mix64(mix64(seed) ^ stream as u64) ^ index)
}

/// The state words of [`stream_rng`]'s generator, for code that runs xoshiro256++ itself
/// (several streams in SIMD lanes): `seed_from_u64` fills the state with SplitMix64's first
/// four outputs from the key. A test checks that a generator from these words gives the same
/// draws.
pub fn stream_state(seed: u64, stream: Stream, index: u64) -> [u64; 4] {
    let mut split = rand_xoshiro::SplitMix64::seed_from_u64(stream_key(seed, stream, index));
    let mut state = [0; 4];
    for word in &mut state {
        *word = rand::Rng::next_u64(&mut split);
    }
    state
}

/// The seed of trial `trial` of an experiment seeded `experiment_seed`.
pub fn trial_seed(experiment_seed: u64, trial: u64) -> u64 {
    mix64(experiment_seed ^ mix64(trial.wrapping_add(0x5EED)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_distinct_and_repeatable() {
        let a: Vec<u64> = (0..4).map(|_| 0).scan(stream_rng(7, Stream::World, 0), |r, _| Some(r.next_u64())).collect();
        let b: Vec<u64> = (0..4).map(|_| 0).scan(stream_rng(7, Stream::World, 0), |r, _| Some(r.next_u64())).collect();
        let c: Vec<u64> =
            (0..4).map(|_| 0).scan(stream_rng(7, Stream::Mutation, 0), |r, _| Some(r.next_u64())).collect();
        let d: Vec<u64> = (0..4).map(|_| 0).scan(stream_rng(8, Stream::World, 0), |r, _| Some(r.next_u64())).collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
        assert_ne!(trial_seed(1, 0), trial_seed(1, 1));
    }

    /// `mix64` is SplitMix64's output function: `mix64(s)` is the first output of SplitMix64
    /// seeded `s` (rand_xoshiro's), and from 0 the published first outputs. The seed streams,
    /// and so every committed result, rest on it.
    #[test]
    fn mix64_is_splitmix64() {
        for s in [0, 1, 7, 0x9E37_79B9_7F4A_7C15, u64::MAX, 1 << 63] {
            assert_eq!(mix64(s), rand_xoshiro::SplitMix64::seed_from_u64(s).next_u64(), "{s}");
        }
        let mut state = 0u64;
        let mut outputs = [0; 4];
        for out in &mut outputs {
            *out = mix64(state);
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        }
        assert_eq!(
            outputs,
            [0xE220_A839_7B1D_CDAF, 0x6E78_9E6A_A1B9_65F4, 0x06C4_5D18_8009_454F, 0xF88B_B8A8_724C_81EC]
        );
    }

    #[test]
    fn stream_state_is_the_generators_state() {
        for (seed, stream, index) in
            [(7, Stream::Mutation, 0), (0, Stream::World, 1 << 40), (u64::MAX, Stream::Init, 3)]
        {
            let mut bytes = [0u8; 32];
            for (b, w) in bytes.chunks_exact_mut(8).zip(stream_state(seed, stream, index)) {
                b.copy_from_slice(&w.to_le_bytes());
            }
            let (mut a, mut b) = (stream_rng(seed, stream, index), StreamRng::from_seed(bytes));
            for _ in 0..100 {
                assert_eq!(a.next_u64(), b.next_u64());
            }
        }
    }
}
