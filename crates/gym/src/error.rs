use std::path::PathBuf;

/// Everything that can go wrong between a task id and a finished episode.
#[derive(Debug, thiserror::Error)]
pub enum GymError {
    #[error(
        "task id {id:?} is malformed: {why}. Task ids look like gym:Pendulum-v1, dmc:cartpole-swingup or mw:reach-v3"
    )]
    MalformedTaskId { id: String, why: String },

    #[error("unknown task id {id:?}{}{}", near_matches(.near), own_module_hint(.id))]
    UnknownTask { id: String, near: Vec<String> },

    #[error(
        "no Python environment found: {why}. Run `make setup` in the repository, or point --venv / TDMPC_BENCH_VENV at a venv built from python/requirements.txt"
    )]
    NoVenv { why: String },

    #[error("the Python interpreter failed to start with venv {}: {why}", venv.display())]
    PythonInit { venv: PathBuf, why: String },

    /// The interpreter did not start (the message of why: once per process, kept for later calls).
    #[error("{0}")]
    NotStarted(String),

    /// What the user asked for, refused by our Python with the reason (no traceback).
    #[error("{0}")]
    Refused(String),

    #[error("{context}: Python raised {message}\n{traceback}")]
    Python { context: String, message: String, traceback: String },

    #[error("{task} returned a non-finite {what} at step {step} of the episode")]
    NonFinite { task: String, step: u64, what: &'static str },

    #[error(
        "{task} returned an observation of {got} values at step {step} of the episode (0: its reset), but its observation space {space} has {expected}"
    )]
    ObservationShape { task: String, step: u64, space: String, expected: usize, got: usize },

    #[error("{task}: action has {got} dimensions, the action space has {expected}")]
    ActionShape { task: String, expected: usize, got: usize },

    #[error("{task}: step called before reset, or after the episode ended (terminated or truncated)")]
    NeedsReset { task: String },

    #[error("{task}: unsupported space: {why}")]
    UnsupportedSpace { task: String, why: String },

    #[error("{task} cannot render: {why}")]
    CannotRender { task: String, why: String },

    #[error("{what}: {e}")]
    Io { what: String, e: std::io::Error },

    #[error("{0}")]
    InvalidArgument(String),
}

fn near_matches(near: &[String]) -> String {
    match near {
        [] => ". Run `tdmpc-bench envs` to list the task ids".to_string(),
        _ => format!("; did you mean {}?", near.join(", ")),
    }
}

/// A Gymnasium id that no module has registered yet may be the user's own.
fn own_module_hint(id: &str) -> String {
    match id.strip_prefix("gym:") {
        Some(name) if !name.contains(':') => {
            format!(" (an environment that a module of yours registers is named with the module: gym:<module>:{name})")
        }
        _ => String::new(),
    }
}

pub type Result<T, E = GymError> = std::result::Result<T, E>;
