//! Small pure-Rust environments for fast tests: no Python, deterministic, with the edge cases
//! (true terminations and time-limit truncations) that learning code must handle.

use crate::env::{check_action, check_finite};
use crate::{Env, GymError, Info, Result, Space, Step};

/// A point on a line that the action pushes: obs = [position, steps taken / limit],
/// reward = -|position - goal|. Leaving [-bound, bound] terminates; `limit` steps truncate.
#[derive(Debug, Clone)]
pub struct LineWalk {
    pub goal: f32,
    pub bound: f32,
    pub limit: u64,
    position: f32,
    steps: Option<u64>,
    observation_space: Space,
    action_space: Space,
}

impl LineWalk {
    pub fn new(goal: f32, bound: f32, limit: u64) -> Self {
        LineWalk {
            goal,
            bound,
            limit,
            position: 0.0,
            steps: None,
            observation_space: Space::Box {
                shape: vec![2],
                low: vec![f32::NEG_INFINITY; 2],
                high: vec![f32::INFINITY; 2],
            },
            action_space: Space::Box { shape: vec![1], low: vec![-1.0], high: vec![1.0] },
        }
    }

    fn obs(&self, steps: u64) -> Vec<f32> {
        vec![self.position, steps as f32 / self.limit as f32]
    }
}

/// SplitMix64: a seed to a uniform number in [0, 1), so resets need no RNG crate.
fn unit_from_seed(seed: u64) -> f32 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
}

impl Env for LineWalk {
    fn id(&self) -> &str {
        "toy:line-walk"
    }

    fn observation_space(&self) -> &Space {
        &self.observation_space
    }

    fn action_space(&self) -> &Space {
        &self.action_space
    }

    fn reset(&mut self, seed: u64) -> Result<(Vec<f32>, Info)> {
        self.position = (unit_from_seed(seed) - 0.5) * self.bound;
        self.steps = Some(0);
        Ok((self.obs(0), Info::default()))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        check_action(self, action)?;
        let steps = self.steps.ok_or_else(|| GymError::NeedsReset { task: self.id().to_string() })? + 1;
        self.position += 0.1 * action[0].clamp(-1.0, 1.0);
        let reward = -f64::from((self.position - self.goal).abs());
        let terminated = self.position.abs() > self.bound;
        let truncated = !terminated && steps >= self.limit;
        let obs = self.obs(steps);
        check_finite(self.id(), steps, &obs, reward)?;
        self.steps = (!(terminated || truncated)).then_some(steps);
        Ok(Step { obs, reward, terminated, truncated, info: Info::default() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_walk_terminates_outside_the_bound_and_truncates_at_the_limit() {
        let mut env = LineWalk::new(0.0, 0.25, 100);
        env.reset(0).unwrap();
        let ends: Vec<Step> = (0..10).map_while(|_| env.step(&[1.0]).ok()).collect();
        let last = ends.last().unwrap();
        assert!(last.terminated && !last.truncated);
        assert!(env.step(&[1.0]).is_err(), "stepping a finished episode needs a reset");

        let mut env = LineWalk::new(0.0, 10.0, 3);
        env.reset(0).unwrap();
        let steps: Vec<Step> = (0..3).map(|_| env.step(&[0.0]).unwrap()).collect();
        assert!(steps[2].truncated && !steps[2].terminated && !steps[1].done());
        assert_ne!(env.reset(1).unwrap().0, env.reset(2).unwrap().0);
    }
}
