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

/// Every allocation of the process goes to mimalloc, libtorch's included (the `override`
/// build replaces C's malloc and free). libtorch allocates every intermediate tensor afresh:
/// planning and updates free and reallocate the same few megabytes hundreds of times per
/// agent step, and glibc's per-thread arenas made that about 10% slower at 2 threads than
/// mimalloc (criterion A/B in results/perf/README.md).
/// The executable exports the whole malloc family (malloc, calloc, realloc, free,
/// posix_memalign, aligned_alloc, memalign, valloc, pvalloc, malloc_usable_size, reallocarray;
/// `nm -D --defined-only`), so extensions Python loads at run time allocate from it too.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
