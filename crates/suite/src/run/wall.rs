//! Where a run's wall-clock time goes, phase by phase, so that the next bottleneck is visible:
//! kept in each checkpoint's progress (a resumed run's totals cover all the processes that ran
//! it) and written into the manifest (`wall_breakdown_s`) when the run finishes.

use std::time::Instant;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// Seconds spent in each phase. The algorithm times training's three phases, the driver the
/// evaluations and checkpoints; the rest of the run's wall time (train.csv rows, replay
/// bookkeeping, SB3's loop around its calls) is `other` in [`WallBreakdown::to_json`].
/// Checkpoints written before the breakdown existed resume with zeros.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct WallBreakdown {
    /// Training's environment resets and steps: Python, the simulator, rendering.
    pub env_s: f64,
    /// Choosing training actions: TD-MPC's planning (random actions while seeding), SAC's
    /// policy sampling with SB3's loop around it.
    pub act_s: f64,
    /// Gradient updates.
    pub update_s: f64,
    /// Every evaluation, its env steps and actions included.
    pub evaluation_s: f64,
    /// Writing checkpoints.
    pub checkpoint_s: f64,
}

/// Seconds since `start`.
pub fn seconds_since(start: Instant) -> f64 {
    start.elapsed().as_secs_f64()
}

impl WallBreakdown {
    fn phases(&self) -> [(&'static str, f64); 5] {
        [
            ("env_s", self.env_s),
            ("act_s", self.act_s),
            ("update_s", self.update_s),
            ("evaluation_s", self.evaluation_s),
            ("checkpoint_s", self.checkpoint_s),
        ]
    }

    /// The phases and `other_s`, what of `total_s` (the run's wall time) they leave.
    pub fn to_json(&self, total_s: f64) -> Value {
        let mut map: serde_json::Map<String, Value> =
            self.phases().iter().map(|(k, v)| ((*k).into(), json!(v))).collect();
        let timed: f64 = self.phases().iter().map(|(_, v)| v).sum();
        map.insert("other_s".into(), json!((total_s - timed).max(0.0)));
        Value::Object(map)
    }

    /// One line for the terminal: each phase's seconds and share of `total_s`.
    pub fn summary(&self, total_s: f64) -> String {
        let share = |s: f64| if total_s > 0.0 { 100.0 * s / total_s } else { 0.0 };
        let phases = self.to_json(total_s);
        let parts: Vec<String> = ["env_s", "act_s", "update_s", "evaluation_s", "checkpoint_s", "other_s"]
            .iter()
            .map(|k| {
                let s = phases[*k].as_f64().unwrap_or(0.0);
                format!("{} {s:.1} s ({:.0}%)", k.trim_end_matches("_s"), share(s))
            })
            .collect();
        format!("wall {total_s:.1} s: {}", parts.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn other_is_what_the_phases_leave_of_the_total() {
        let wall = WallBreakdown { env_s: 1.0, act_s: 2.0, update_s: 3.0, evaluation_s: 0.5, checkpoint_s: 0.25 };
        let json = wall.to_json(10.0);
        assert_eq!(json["other_s"], 3.25);
        assert_eq!(json["update_s"], 3.0);
        assert_eq!(
            wall.summary(10.0),
            "wall 10.0 s: env 1.0 s (10%), act 2.0 s (20%), update 3.0 s (30%), evaluation 0.5 s (5%), checkpoint 0.2 s (2%), other 3.2 s (32%)"
        );
    }
}
