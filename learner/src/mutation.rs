//! Mutation of offspring (SPEC section 5): each weight of a child is perturbed by
//! `N(0, sigma)` with probability `rate`, from the child's own stream (SPEC section 6), so a
//! child is the same numbers wherever and however it is drawn.
//!
//! [`mutate`] is the plain one, a child at a time: a draw per weight, and a normal draw after
//! each that mutates. It is the reference. [`mutate_all`] draws the children a batch part
//! writes together and gives the same bits: with AVX2, four children's xoshiro streams advance in
//! the four 64-bit lanes of a register, 128 draws each, with a bit mask of the draws
//! that mutate; each child then jumps from one mutated weight to the next, and its normal
//! draws read the same buffer (then the generator itself, past its end). One draw per weight
//! is most of the mutation's time: writing a standard generation's 30 teams took 330 ns per
//! child one child at a time, 230 ns with four together (AMD EPYC, Zen 3); on Zen 2, with
//! two vector shifts fewer per draw ahead, `mutate_all` takes 163 ns a child, the reference
//! 280 (`benches/README.md`, thirtieth session).

use rand_distr::{Distribution, Normal};
use stepstone_shared::rng::{Stream, stream_rng};

/// `rng.random::<f64>() < p`, the same answer from the same one `u64`, in integers. rand's
/// `f64` is `(x >> 11) * 2^-53`, exactly, so it is below `p` when the integer `x >> 11` is
/// below `p * 2^53` (exact too: a power of two), that is below its ceiling. The compare then
/// needs no conversion and multiplication, and the branch on it resolves sooner: at the
/// default rate it is taken for one weight in ten, at random, so it is often mispredicted.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Below {
    pub(crate) threshold: u64,
}

impl Below {
    pub(crate) fn new(p: f64) -> Below {
        // `as` saturates: 0 for a negative `p` (never below), 2^53 for `p = 1` (always); no
        // more than that (always either way), so the AVX2 lanes can compare it signed.
        Below { threshold: ((p * (1u64 << 53) as f64).ceil() as u64).min(1 << 53) }
    }

    #[inline(always)]
    fn draw<R: rand::Rng + ?Sized>(&self, rng: &mut R) -> bool {
        self.of(rng.next_u64())
    }

    /// The answer for the draw `x`.
    #[inline(always)]
    pub(crate) fn of(&self, x: u64) -> bool {
        (x >> 11) < self.threshold
    }
}

/// What a mutation draws: which weights, and by how much.
#[derive(Clone, Copy, Debug)]
pub struct Mutation {
    pub(crate) seed: u64,
    pub(crate) rate: Below,
    pub(crate) normal: Normal<f64>,
}

impl Mutation {
    /// `None` when `sigma` is not a valid standard deviation (the experiment checks it).
    pub fn new(seed: u64, rate: f64, sigma: f64) -> Option<Mutation> {
        Some(Mutation { seed, rate: Below::new(rate), normal: Normal::new(0.0, sigma).ok()? })
    }
}

/// Mutates `weights` (its parent's, on entry) from the stream `index` of
/// [`Stream::Mutation`]: the reference.
pub fn mutate(m: &Mutation, index: u64, weights: &mut [f32]) {
    let mut rng = stream_rng(m.seed, Stream::Mutation, index);
    walk_plain(m, &mut rng, weights);
}

fn walk_plain<R: rand::Rng>(m: &Mutation, rng: &mut R, weights: &mut [f32]) {
    for w in weights.iter_mut() {
        if m.rate.draw(rng) {
            *w += m.normal.sample(rng) as f32;
        }
    }
}

/// [`mutate`] of every child: each is its weights (its parent's, on entry) and its stream.
/// The same bits as [`mutate`] of each.
pub fn mutate_all(m: &Mutation, children: &mut [(&mut [f32], u64)]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 checked just above.
        unsafe { ahead::mutate_all(m, children) };
        return;
    }
    for (w, index) in children.iter_mut() {
        mutate(m, *index, w);
    }
}

/// The AVX2 path of [`mutate_all`].
#[cfg(target_arch = "x86_64")]
mod ahead {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    use stepstone_shared::rng::{Stream, StreamRng, stream_state};

    use super::{Below, Mutation, mutate, walk_plain};

    /// [`super::mutate_all`] with AVX2: four children at a time, the rest one by one.
    ///
    /// # Safety
    /// The CPU has AVX2.
    pub(super) unsafe fn mutate_all(m: &Mutation, children: &mut [(&mut [f32], u64)]) {
        let mut ahead = Ahead4 { draws: [[0; 4]; AHEAD], masks: [[0; 2]; 4], states: [[0; 4]; 4] };
        let mut quads = children.chunks_exact_mut(4);
        for quad in quads.by_ref() {
            for (state, (_, index)) in ahead.states.iter_mut().zip(quad.iter()) {
                *state = stream_state(m.seed, Stream::Mutation, *index);
            }
            // SAFETY: the caller's contract.
            unsafe { ahead.generate(m.rate) };
            for (lane, (w, _)) in quad.iter_mut().enumerate() {
                walk_ahead(m, &ahead, lane, w);
            }
        }
        for (w, index) in quads.into_remainder() {
            mutate(m, *index, w);
        }
    }

    /// Draws generated ahead per child: its weights (101 in the standard setting) and, at the
    /// presets' rate of 0.1, its normal draws fit; more come from the generator itself.
    pub(super) const AHEAD: usize = 128;

    /// Four children's draws: `draws[i][lane]` is draw `i` of lane `lane`'s stream, bit `i` of
    /// `masks[lane]` whether it mutates, and `states[lane]` the stream's state, before the draws
    /// ([`Ahead4::generate`] takes it) and after them (it leaves it).
    struct Ahead4 {
        draws: [[u64; 4]; AHEAD],
        masks: [[u64; 2]; 4],
        states: [[u64; 4]; 4],
    }

    impl Ahead4 {
        /// xoshiro256++ in four lanes (the reference's `next_u64`, word for word), [`AHEAD`]
        /// steps, with the masks of `rate`.
        ///
        /// # Safety
        /// The CPU has AVX2.
        #[target_feature(enable = "avx2")]
        unsafe fn generate(&mut self, rate: Below) {
            use std::arch::x86_64::*;
            let word = |w: usize| {
                let s = &self.states;
                _mm256_set_epi64x(s[3][w] as i64, s[2][w] as i64, s[1][w] as i64, s[0][w] as i64)
            };
            let (mut s0, mut s1, mut s2, mut s3) = (word(0), word(1), word(2), word(3));
            // `x >> 11 < threshold` is `x < threshold << 11`, unsigned: a signed compare with
            // both sides' sign bits flipped. It saves a shift per draw, and so does building the
            // masks by doubling and adding, last draw lowest: Zen 2 has one pipe for vector
            // shifts, and they set the pace (7 per draw ran at 7 cycles a draw). `threshold` is at
            // most 2^53; at 2^53 (every draw) the bound wraps and the masks are set below.
            let sign = _mm256_set1_epi64x(i64::MIN);
            let bound = _mm256_set1_epi64x(rate.threshold.wrapping_shl(11) as i64 ^ i64::MIN);
            let mut masks = [_mm256_setzero_si256(); 2];
            // Each half's mask in a register of its own (indexed by `i / 64` it lived in memory,
            // a store and a load per draw).
            for (draws, mask) in self.draws.chunks_exact_mut(64).zip(&mut masks) {
                let mut acc = _mm256_setzero_si256();
                for out in draws.iter_mut() {
                    let sum = _mm256_add_epi64(s0, s3);
                    let x = _mm256_add_epi64(
                        _mm256_or_si256(_mm256_slli_epi64::<23>(sum), _mm256_srli_epi64::<41>(sum)),
                        s0,
                    );
                    let t = _mm256_slli_epi64::<17>(s1);
                    s2 = _mm256_xor_si256(s2, s0);
                    s3 = _mm256_xor_si256(s3, s1);
                    s1 = _mm256_xor_si256(s1, s2);
                    s0 = _mm256_xor_si256(s0, s3);
                    s2 = _mm256_xor_si256(s2, t);
                    s3 = _mm256_or_si256(_mm256_slli_epi64::<45>(s3), _mm256_srli_epi64::<19>(s3));
                    // SAFETY: `out` is four `u64`s, 32 bytes (an unaligned store).
                    unsafe { _mm256_storeu_si256(out.as_mut_ptr().cast(), x) };
                    // All ones where the draw mutates: `2 acc - hit` is `2 acc + 1` there.
                    let hit = _mm256_cmpgt_epi64(bound, _mm256_xor_si256(x, sign));
                    acc = _mm256_sub_epi64(_mm256_add_epi64(acc, acc), hit);
                }
                *mask = acc;
            }
            let mut m = [[0u64; 4]; 2];
            for (h, mask) in masks.iter().enumerate() {
                // SAFETY: `m[h]` is four `u64`s.
                unsafe { _mm256_storeu_si256(m[h].as_mut_ptr().cast(), *mask) };
            }
            let every = rate.threshold >= 1 << 53;
            for (lane, mask) in self.masks.iter_mut().enumerate() {
                // Draw `i` of a half at bit `i`.
                *mask = if every { [u64::MAX; 2] } else { [m[0][lane].reverse_bits(), m[1][lane].reverse_bits()] };
            }
            let mut s = [[0u64; 4]; 4];
            for (w, v) in [s0, s1, s2, s3].into_iter().enumerate() {
                // SAFETY: `s[w]` is four `u64`s.
                unsafe { _mm256_storeu_si256(s[w].as_mut_ptr().cast(), v) };
            }
            for (lane, state) in self.states.iter_mut().enumerate() {
                *state = [s[0][lane], s[1][lane], s[2][lane], s[3][lane]];
            }
        }
    }

    const _: () = assert!(AHEAD == 128, "the masks are two 64-bit words");

    /// The first position from `at` whose bit is set in `mask`, [`AHEAD`] if none.
    #[inline(always)]
    fn next_set(mask: &[u64; 2], at: usize) -> usize {
        if at < 64 {
            let low = mask[0] >> at;
            if low != 0 {
                return at + low.trailing_zeros() as usize;
            }
            if mask[1] != 0 {
                return 64 + mask[1].trailing_zeros() as usize;
            }
            return AHEAD;
        }
        if at < AHEAD {
            let high = mask[1] >> (at - 64);
            if high != 0 {
                return at + high.trailing_zeros() as usize;
            }
        }
        AHEAD
    }

    /// A lane's stream: its draws generated ahead from `at`, then its generator.
    struct Lane<'a> {
        ahead: &'a Ahead4,
        lane: usize,
        at: usize,
        rest: Option<StreamRng>,
    }

    impl Lane<'_> {
        /// The generator past the draws generated ahead.
        fn rest(&mut self) -> &mut StreamRng {
            let state = self.ahead.states[self.lane];
            self.rest.get_or_insert_with(|| {
                let mut seed = [0u8; 32];
                for (bytes, word) in seed.chunks_exact_mut(8).zip(state) {
                    bytes.copy_from_slice(&word.to_le_bytes());
                }
                // A state of a running generator, never all zeros (`from_seed` would replace it).
                StreamRng::from_seed(seed)
            })
        }
    }

    impl rand::TryRng for Lane<'_> {
        type Error = std::convert::Infallible;

        fn try_next_u32(&mut self) -> Result<u32, Self::Error> {
            // As xoshiro256++ does: the upper half of a 64-bit draw.
            Ok((rand::Rng::next_u64(self) >> 32) as u32)
        }

        #[inline(always)]
        fn try_next_u64(&mut self) -> Result<u64, Self::Error> {
            if self.at < AHEAD {
                self.at += 1;
                return Ok(self.ahead.draws[self.at - 1][self.lane]);
            }
            Ok(rand::Rng::next_u64(self.rest()))
        }

        fn try_fill_bytes(&mut self, dst: &mut [u8]) -> Result<(), Self::Error> {
            // As xoshiro256++ does: little-endian words, the last one cut.
            for chunk in dst.chunks_mut(8) {
                let x = rand::Rng::next_u64(self).to_le_bytes();
                chunk.copy_from_slice(&x[..chunk.len()]);
            }
            Ok(())
        }
    }

    /// [`walk_plain`] of lane `lane`'s child from its draws generated ahead.
    fn walk_ahead(m: &Mutation, ahead: &Ahead4, lane: usize, weights: &mut [f32]) {
        let mut stream = Lane { ahead, lane, at: 0, rest: None };
        let mut w = 0;
        while w < weights.len() && stream.at < AHEAD {
            // Draw `at` decides weight `w`: skip to the next that mutates.
            let skip = (next_set(&ahead.masks[lane], stream.at) - stream.at).min(weights.len() - w);
            (w, stream.at) = (w + skip, stream.at + skip);
            if w == weights.len() || stream.at == AHEAD {
                break;
            }
            stream.at += 1;
            weights[w] += m.normal.sample(&mut stream) as f32;
            w += 1;
        }
        if w < weights.len() {
            // Past the draws generated ahead (the normal draws may have taken some already).
            walk_plain(m, &mut stream, &mut weights[w..]);
        }
    }

    #[cfg(test)]
    mod tests {
        use rand::Rng;
        use stepstone_shared::rng::stream_rng;

        use super::*;

        /// A lane is its child's generator: its masks are `Below`'s answers to its draws, and
        /// every kind of draw (`u64`, `u32`, bytes of every length), on both sides of the end of
        /// the draws generated ahead, is what the stream's own generator gives. (`mutate_all`
        /// takes only `u64`s today; a sampler that took the others would still give the
        /// reference's bits.)
        #[test]
        fn a_lane_draws_as_its_stream() {
            if !std::arch::is_x86_feature_detected!("avx2") {
                return;
            }
            let m = Mutation::new(3, 0.3, 1.0).unwrap();
            let mut ahead = Ahead4 { draws: [[0; 4]; AHEAD], masks: [[0; 2]; 4], states: [[0; 4]; 4] };
            let index = |lane: usize| (lane as u64 * 11) << 33 | 5;
            for (lane, state) in ahead.states.iter_mut().enumerate() {
                *state = stream_state(m.seed, Stream::Mutation, index(lane));
            }
            // SAFETY: AVX2 checked above.
            unsafe { ahead.generate(m.rate) };
            for lane in 0..4 {
                let mut own = stream_rng(m.seed, Stream::Mutation, index(lane));
                for i in 0..AHEAD {
                    let draw = own.next_u64();
                    assert_eq!(ahead.draws[i][lane], draw, "lane {lane}, draw {i}");
                    assert_eq!(
                        ahead.masks[lane][i / 64] >> (i % 64) & 1 == 1,
                        m.rate.of(draw),
                        "lane {lane}, draw {i}"
                    );
                }
                // From draw 100 on (as after a child of 100 weights), past the 128th.
                let mut own = stream_rng(m.seed, Stream::Mutation, index(lane));
                let mut lane_rng = Lane { ahead: &ahead, lane, at: 100, rest: None };
                for _ in 0..100 {
                    own.next_u64();
                }
                for k in 0..120 {
                    match k % 3 {
                        0 => assert_eq!(lane_rng.next_u64(), own.next_u64(), "lane {lane}, {k}"),
                        1 => assert_eq!(lane_rng.next_u32(), own.next_u32(), "lane {lane}, {k}"),
                        _ => {
                            let (mut a, mut b) = ([0u8; 17], [0u8; 17]);
                            let len = k % 18;
                            lane_rng.fill_bytes(&mut a[..len]);
                            own.fill_bytes(&mut b[..len]);
                            assert_eq!(a, b, "lane {lane}, {k}: {len} bytes");
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    /// rand's `f64` of a draw `x`, as `Below` takes it.
    fn unit(x: u64) -> f64 {
        (x >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// `Below` answers as `random::<f64>() < p` for the same draw: rand's `f64` is the one
    /// `Below` assumes (a later rand that made it otherwise fails here), and the integer
    /// compare agrees with the float one on both sides of every threshold, for thresholds on
    /// the `2^-53` grid (where a strict compare off by one would show) and off it.
    #[test]
    fn below_answers_as_the_float_compare() {
        let mut rng = stream_rng(7, Stream::Mutation, 1);
        for _ in 0..1000 {
            let (mut a, mut b) = (rng.clone(), rng.clone());
            assert_eq!(a.random::<f64>(), unit(b.random::<u64>()));
            rng.random::<u64>();
        }
        let grid = |k: u64| k as f64 / (1u64 << 53) as f64;
        let ps =
            [0.0, 0.1, 0.25, 0.5, 0.9, 1.0 - grid(1), 1.0, 1.5, 1e300, -0.1, f64::NAN, 1e-300, grid(1), grid(12_345)];
        for p in ps {
            let below = Below::new(p);
            let t = below.threshold;
            let near = [t.saturating_sub(1), t, t + 1].into_iter().filter(|&m| m < 1 << 53);
            let xs: Vec<u64> =
                near.flat_map(|m| [m << 11, m << 11 | 0x7FF]).chain((0..20_000).map(|_| rng.random::<u64>())).collect();
            for x in xs {
                assert_eq!(below.of(x), unit(x) < p, "p = {p:e}, x = {x:#x}");
            }
        }
    }

    fn bits(w: &[f32]) -> Vec<u32> {
        w.iter().map(|x| x.to_bits()).collect()
    }

    /// `mutate_all` gives every child the bits `mutate` gives it: whole quads and a partial
    /// one, children longer than the draws generated ahead, rates from never to always (at 1
    /// the normal draws run past the buffer mid-child), and several seeds.
    #[test]
    fn all_children_at_once_are_the_reference_children() {
        let mut parents = stream_rng(5, Stream::Init, 0);
        for (children, n_weights) in [(180, 101), (7, 300), (9, 1), (4, 128), (3, 24), (0, 5)] {
            for rate in [0.0, 1e-3, 0.1, 0.5, 1.0, 1e300] {
                for (seed, sigma) in [(1, 1.0), (u64::MAX, 0.01)] {
                    let m = Mutation::new(seed, rate, sigma).unwrap();
                    let indices: Vec<u64> = (0..children as u64).map(|c| (c * 7919) << 20 | c).collect();
                    let start: Vec<f32> = (0..children * n_weights).map(|_| parents.random::<f32>() - 0.5).collect();
                    let mut all = start.clone();
                    let mut list: Vec<(&mut [f32], u64)> =
                        all.chunks_exact_mut(n_weights).zip(indices.iter().copied()).collect();
                    mutate_all(&m, &mut list);
                    let mut each = start.clone();
                    for (w, &index) in each.chunks_exact_mut(n_weights).zip(&indices) {
                        mutate(&m, index, w);
                    }
                    assert_eq!(bits(&all), bits(&each), "{children} x {n_weights}, rate {rate}, seed {seed}");
                    let changed = all.iter().zip(&start).filter(|(a, b)| a != b).count();
                    if rate == 0.0 {
                        assert_eq!(changed, 0);
                    } else if rate >= 1.0 && sigma == 1.0 {
                        assert_eq!(changed, all.len());
                    }
                }
            }
        }
    }
}
