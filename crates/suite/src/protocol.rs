//! The evaluation protocol and seeding that every algorithm shares, so that TD-MPC and SAC
//! cells see the same episodes.

/// Defaults: evaluate every 20,000 env steps (and at step 0 and at the end), 10 episodes.
pub const EVAL_EVERY_ENV_STEPS: u64 = 20_000;
pub const EVAL_EPISODES: usize = 10;

/// The env seed of training episode `episode` of a run with seed `seed`.
pub fn train_episode_seed(seed: u64, episode: u64) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(episode)
}

/// The env seed of evaluation episode `k` at the `eval_index`-th evaluation. Disjoint from
/// the training seeds for any run shorter than 500,000 episodes.
pub fn eval_episode_seed(seed: u64, eval_index: u64, k: usize) -> u64 {
    train_episode_seed(seed, 500_000 + eval_index * 1_000 + k as u64)
}

/// The torch RNG seed after the `eval_index`-th evaluation: runs reseed at every checkpoint,
/// so a resumed run draws exactly what an uninterrupted one does.
pub fn rng_seed(seed: u64, eval_index: u64) -> i64 {
    (seed.wrapping_mul(0x9E37_79B9).wrapping_add(eval_index) & 0x7FFF_FFFF_FFFF) as i64
}
