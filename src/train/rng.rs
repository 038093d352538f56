//! The training loop's random numbers: xoshiro256** (Blackman & Vigna) seeded
//! through splitmix64. The whole state is four `u64`, so a checkpoint can save it
//! and a resumed run continues the very same sequence. Only integer arithmetic and
//! exact integer-to-float conversions are used: the same seed gives the same
//! numbers on every platform and build.

use crate::error::{Error, Result};

/// A seeded pseudo-random number generator (xoshiro256**), cheap to copy and save.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

/// One step of splitmix64: advances `x` and returns the next output.
fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator whose state is four consecutive splitmix64 outputs of `seed`
    /// (never all zero, for any seed).
    pub fn new(seed: u64) -> Rng {
        let mut x = seed;
        let s = [splitmix64(&mut x), splitmix64(&mut x), splitmix64(&mut x), splitmix64(&mut x)];
        Rng { s }
    }

    /// Restore a generator from [`Rng::state`]. The all-zero state is refused: it is
    /// the one state xoshiro can never leave (and never reaches from a seed).
    pub fn from_state(state: [u64; 4]) -> Result<Rng> {
        if state == [0; 4] {
            return Err(Error::Invalid(
                "random generator state is all zero, which xoshiro256** cannot use".into(),
            ));
        }
        Ok(Rng { s: state })
    }

    /// The whole state: saving it and calling [`Rng::from_state`] later continues
    /// the sequence exactly where it was.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1): the top 24 bits as a multiple of 2^-24 (exact in f32).
    pub fn uniform_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u32 << 24) as f32)
    }

    /// Uniform in [lo, hi) (`lo` itself when `lo == hi`). Panics unless
    /// `lo <= hi` and both are finite.
    pub fn range_f32(&mut self, lo: f32, hi: f32) -> f32 {
        assert!(
            lo.is_finite() && hi.is_finite() && lo <= hi,
            "range_f32 needs finite lo <= hi, got [{lo}, {hi})"
        );
        let v = lo + (hi - lo) * self.uniform_f32();
        // Rounding of the product can land exactly on `hi`; keep the interval half-open.
        if v >= hi && hi > lo { hi.next_down() } else { v }
    }

    /// Uniform integer in [0, n), without modulo bias (Lemire's multiply-and-reject).
    /// Panics when `n == 0`.
    pub fn below(&mut self, n: usize) -> usize {
        assert!(n > 0, "Rng::below(0): the range [0, 0) is empty");
        let n = n as u64;
        let threshold = n.wrapping_neg() % n; // 2^64 mod n
        loop {
            let m = (self.next_u64() as u128) * (n as u128);
            if (m as u64) >= threshold {
                return (m >> 64) as usize;
            }
        }
    }

    /// Shuffle a slice in place (Fisher–Yates, drawing with [`Rng::below`]).
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = self.below(i + 1);
            items.swap(i, j);
        }
    }
}
