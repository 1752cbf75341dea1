//! The deterministic values the tests draw from: a 64-bit linear congruential generator
//! (Knuth's MMIX constants), so that tests need no RNG state and no RNG crate (candle's CPU RNG
//! cannot be seeded). Test targets in other folders include this file by path, so it depends on
//! nothing.

/// `n` values uniform in [-1, 1), the same for the same `seed` on every machine.
pub fn uniform_values(n: usize, seed: u64) -> Vec<f64> {
    const A: u64 = 6364136223846793005;
    const C: u64 = 1442695040888963407;
    let mut state = seed.wrapping_mul(A).wrapping_add(C);
    (0..n)
        .map(|_| {
            state = state.wrapping_mul(A).wrapping_add(C);
            ((state >> 11) as f64 / (1u64 << 53) as f64) * 2. - 1.
        })
        .collect()
}
