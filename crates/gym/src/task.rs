use std::fmt;
use std::str::FromStr;

use crate::{GymError, Observation, Result, python};

/// Where a task comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Family {
    /// Any registered Gymnasium id: `gym:Pendulum-v1`.
    Gym,
    /// A dm_control suite task: `dmc:cartpole-swingup` ("cup" is ball_in_cup).
    Dmc,
    /// A Meta-World v3 goal-observable task: `mw:reach-v3`.
    MetaWorld,
}

impl Family {
    pub const ALL: [Family; 3] = [Family::Gym, Family::Dmc, Family::MetaWorld];

    pub fn prefix(self) -> &'static str {
        match self {
            Family::Gym => "gym",
            Family::Dmc => "dmc",
            Family::MetaWorld => "mw",
        }
    }
}

/// A task id, `<family>:<name>[@<observation>]`, checked for its shape; [`TaskId::validate`]
/// checks that the environment factory knows it.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TaskId {
    family: Family,
    name: String,
    observation: Observation,
}

impl TaskId {
    pub fn family(&self) -> Family {
        self.family
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn observation(&self) -> &Observation {
        &self.observation
    }

    /// The environment's id without the observation: `<family>:<name>`.
    pub fn env_id(&self) -> String {
        format!("{}:{}", self.family.prefix(), self.name)
    }

    /// The action repeat of the published runs: on DMControl the TD-MPC reference's
    /// (cartpole 8; finger, walker, humanoid and dog 2; every other domain 4); on Meta-World 2,
    /// as the published Meta-World results ran it (TD-MPC2 repository,
    /// tdmpc2/envs/metaworld.py); Gymnasium tasks 1.
    pub fn default_action_repeat(&self) -> usize {
        match self.family {
            Family::Dmc => match self.name.split('-').next().unwrap_or_default() {
                "cartpole" => 8,
                "finger" | "walker" | "humanoid" | "dog" => 2,
                _ => 4,
            },
            Family::MetaWorld => 2,
            Family::Gym => 1,
        }
    }

    /// Fail unless the environment factory can make this task, naming the near matches. A
    /// user's `gym:<module>:<id>` imports the module first, which registers `<id>`.
    pub fn validate(&self) -> Result<()> {
        let module = match (self.family, self.name.rsplit_once(':')) {
            (Family::Gym, Some((module, _))) => Some(module),
            _ => None,
        };
        let registered = match module {
            Some(module) => {
                python::import_env_module(module)?;
                format!("gym:{}", &self.name[module.len() + 1..])
            }
            None => self.env_id(),
        };
        let known = python::task_ids(self.family)?;
        if known.contains(&registered) {
            return Ok(());
        }
        // Suggested as they would be used: with the module that registers them imported.
        let near = near_matches(&registered, &known)
            .into_iter()
            .map(|id| match module {
                Some(module) => id.replacen("gym:", &format!("gym:{module}:"), 1),
                None => id,
            })
            .collect();
        Err(GymError::UnknownTask { id: self.env_id(), near })
    }
}

/// Up to three known ids closest to `id`, closest first.
pub fn near_matches(id: &str, known: &[String]) -> Vec<String> {
    let needle = id.to_lowercase();
    let mut scored: Vec<(f64, &String)> = known
        .iter()
        .map(|k| (strsim::normalized_damerau_levenshtein(&needle, &k.to_lowercase()), k))
        .filter(|(score, _)| *score > 0.6)
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    scored.into_iter().take(3).map(|(_, k)| k.clone()).collect()
}

impl FromStr for TaskId {
    type Err = GymError;

    fn from_str(id: &str) -> Result<Self> {
        let malformed = |why: &str| GymError::MalformedTaskId { id: id.to_string(), why: why.to_string() };
        let (env_id, observation) = Observation::split(id)?;
        let (prefix, name) = env_id.split_once(':').ok_or_else(|| malformed("it has no family prefix"))?;
        let family = Family::ALL
            .into_iter()
            .find(|f| f.prefix() == prefix)
            .ok_or_else(|| malformed(&format!("the family {prefix:?} is not one of gym, dmc, mw")))?;
        if name.is_empty() || name.chars().any(char::is_whitespace) {
            return Err(malformed("the name after the prefix is empty or has whitespace"));
        }
        Ok(TaskId { family, name: name.to_string(), observation })
    }
}

impl fmt::Display for TaskId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.family.prefix(), self.name)?;
        match &self.observation {
            Observation::State => Ok(()),
            Observation::Pixels(pixels) => write!(f, "@{pixels}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_ids() {
        let id: TaskId = "dmc:cartpole-swingup".parse().unwrap();
        assert_eq!(id.family(), Family::Dmc);
        assert_eq!(id.to_string(), "dmc:cartpole-swingup");
        assert!("cartpole-swingup".parse::<TaskId>().is_err());
        assert!("atari:Pong".parse::<TaskId>().is_err());
        assert!("dmc:".parse::<TaskId>().is_err());
        let pixels: TaskId = "dmc:cartpole-swingup@pixels,gray".parse().unwrap();
        assert_eq!((pixels.name(), pixels.env_id()), ("cartpole-swingup", "dmc:cartpole-swingup".into()));
        assert_eq!(pixels.to_string(), "dmc:cartpole-swingup@pixels,gray");
        assert_eq!(pixels.default_action_repeat(), 8, "pixels keep the task's repeat");
    }

    #[test]
    fn action_repeat_follows_the_published_runs() {
        let repeat = |id: &str| id.parse::<TaskId>().unwrap().default_action_repeat();
        assert_eq!(repeat("dmc:cartpole-swingup"), 8);
        assert_eq!(repeat("dmc:walker-walk"), 2);
        assert_eq!(repeat("dmc:finger-spin"), 2);
        assert_eq!(repeat("dmc:dog-run"), 2);
        assert_eq!(repeat("dmc:cheetah-run"), 4);
        assert_eq!(repeat("dmc:cup-catch"), 4);
        assert_eq!(repeat("gym:Pendulum-v1"), 1);
        assert_eq!(repeat("mw:reach-v3"), 2, "the published Meta-World runs' repeat");
    }

    #[test]
    fn near_matches_rank_the_closest_first() {
        let known: Vec<String> =
            ["dmc:cartpole-swingup", "dmc:cartpole-balance", "dmc:cheetah-run"].map(String::from).to_vec();
        let near = near_matches("dmc:cartpole-swingp", &known);
        assert_eq!(near.first().map(String::as_str), Some("dmc:cartpole-swingup"));
        assert!(!near.contains(&"dmc:cheetah-run".to_string()));
    }
}
