//! The TD-MPC agent (Hansen, Wang, Su 2022), as the reference implementation runs it:
//! TOLD ([`model`]), the MPPI planner ([`planner`]), prioritised sequence replay
//! ([`replay`]), the update ([`agent`]) and the hyperparameters ([`config`]).
//! tch only: no Python, so every piece is testable in milliseconds.

pub mod adam;
pub mod agent;
pub mod config;
pub mod flops;
pub mod kernels;
pub mod model;
pub mod parallel;
pub mod planner;
pub mod replay;

pub use agent::{TdMpc, UpdateStats};
pub use config::{Config, Linear, Precision};
pub use planner::{Plan, PlanParams, PlanState, WorldModel};
pub use replay::{Batch, Episode, Replay};

/// libtorch allocates every intermediate tensor afresh from malloc. Planning and updates free
/// and reallocate the same few megabytes hundreds of times per agent step; with glibc's
/// defaults those blocks are mmap-ed and returned to the kernel each time, and zeroing the
/// fresh pages took a measured 6% of an agent step. Call this once at start-up to keep them
/// in the heap instead.
pub fn keep_freed_memory() {
    // 32 MiB is the largest mmap threshold glibc accepts on 64-bit; a [537, 512] f32 tensor is 1 MiB.
    const MMAP_THRESHOLD: libc::c_int = 32 << 20;
    const TRIM_THRESHOLD: libc::c_int = 1 << 30;
    // SAFETY: mallopt only changes allocator thresholds, and glibc's is thread-safe.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TdmpcError {
    #[error("config: {0}")]
    Config(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("model: {0}")]
    Model(String),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}
