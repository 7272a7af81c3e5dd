//! What the workspace's tests share. Property tests run the same cases every run (a fixed
//! ChaCha seed, no persistence file): a failure reproduces, and CI's time is known.

use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

/// A runner of `cases` cases drawn from the ChaCha generator seeded with `[seed; 32]`.
pub fn seeded_runner(cases: u32, seed: u8) -> TestRunner {
    let config = Config {
        cases,
        failure_persistence: None,
        rng_algorithm: RngAlgorithm::ChaCha,
        ..Config::default()
    };
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::strategy::{Strategy, ValueTree};

    #[test]
    fn the_same_seed_draws_the_same_cases_and_another_seed_others() {
        let draw = |seed| {
            let mut runner = seeded_runner(1, seed);
            (0..8)
                .map(|_| (0u64..u64::MAX).new_tree(&mut runner).map(|t| t.current()).ok())
                .collect::<Vec<_>>()
        };
        assert_eq!(draw(34), draw(34));
        assert_ne!(draw(34), draw(35));
    }
}
