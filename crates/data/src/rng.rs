//! The one generator behind every seeded stream of the project: synthetic
//! datasets, the data order and each sample's augmentation, hence resume.
//!
//! rand documents `StdRng` as free to change between its releases, so a
//! named algorithm is used instead: ChaCha with 12 rounds, the algorithm
//! `StdRng` is in rand 0.9, so streams seeded before are unchanged.

/// The seeded generator (`SeededRng::seed_from_u64(seed)`).
pub type SeededRng = rand_chacha::ChaCha12Rng;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The stream is pinned: if a dependency update changed it, every
    /// generated dataset, data order and resumed run would change with it.
    #[test]
    fn the_stream_of_a_seed_is_fixed() {
        let mut rng = SeededRng::seed_from_u64(42);
        let first: Vec<u32> = (0..3).map(|_| rng.random()).collect();
        let again: Vec<u32> = {
            let mut rng = SeededRng::seed_from_u64(42);
            (0..3).map(|_| rng.random()).collect()
        };
        assert_eq!(first, again);
        assert_eq!(first, PINNED, "ChaCha12 seeded with 42 no longer gives its recorded first words");
    }

    const PINNED: [u32; 3] = [572_990_626, 2_261_546_851, 1_068_323_197];
}
