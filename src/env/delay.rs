//! The paper's two delayed-reward settings, as a filter on a task's reward
//! stream:
//! 1. [`RewardDelay::Sum`]: the sum of every block of `d` rewards, paid on the
//!    block's last step (0 on the others);
//! 2. [`RewardDelay::Lag`]: each reward paid `d` steps late.
//!
//! In both, whatever has not been paid when the episode ends (terminated or
//! truncated) is paid on its last step, so an episode's delivered rewards
//! always sum to its true rewards. (The authors' code skipped that final
//! payment on 1000-step time-outs.) `d = 0` is the plain task.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Which delay, and how long.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum RewardDelay {
    /// Rewards as the task pays them.
    #[default]
    None,
    /// Setting 1: block sums every `d` steps.
    Sum(u32),
    /// Setting 2: each reward `d` steps late.
    Lag(u32),
}

impl RewardDelay {
    /// Parses `none`, `sum:D` or `lag:D`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let bad = || format!("reward delay {text:?}: expected none, sum:D or lag:D with D a whole number of steps");
        if text.eq_ignore_ascii_case("none") {
            return Ok(RewardDelay::None);
        }
        let (mode, d) = text.split_once(':').ok_or_else(bad)?;
        let d: u32 = d.trim().parse().map_err(|_| bad())?;
        match mode.trim().to_ascii_lowercase().as_str() {
            "sum" => Ok(RewardDelay::Sum(d)),
            "lag" => Ok(RewardDelay::Lag(d)),
            _ => Err(bad()),
        }
    }
}

impl TryFrom<String> for RewardDelay {
    type Error = String;
    fn try_from(text: String) -> Result<Self, String> {
        RewardDelay::parse(&text)
    }
}

impl From<RewardDelay> for String {
    fn from(d: RewardDelay) -> String {
        d.to_string()
    }
}

impl std::fmt::Display for RewardDelay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RewardDelay::None => f.write_str("none"),
            RewardDelay::Sum(d) => write!(f, "sum:{d}"),
            RewardDelay::Lag(d) => write!(f, "lag:{d}"),
        }
    }
}

/// The running state of a delay over one episode.
#[derive(Clone, Debug, Default)]
pub struct DelayedRewards {
    delay: RewardDelay,
    /// Setting 1: the current block's sum and its length so far.
    block_sum: f64,
    block_len: u32,
    /// Setting 2: rewards earned but not yet paid, oldest first.
    owed: VecDeque<f64>,
}

impl DelayedRewards {
    pub fn new(delay: RewardDelay) -> Self {
        DelayedRewards { delay, ..Default::default() }
    }

    pub fn delay(&self) -> RewardDelay {
        self.delay
    }

    /// Forgets anything owed (a new episode starts).
    pub fn reset(&mut self) {
        self.block_sum = 0.0;
        self.block_len = 0;
        self.owed.clear();
    }

    /// Takes this step's true reward and returns the reward to deliver.
    /// `episode_over` is true on the episode's last step, which pays the rest.
    pub fn deliver(&mut self, reward: f64, episode_over: bool) -> f64 {
        let paid = match self.delay {
            RewardDelay::None | RewardDelay::Sum(0) | RewardDelay::Lag(0) => reward,
            RewardDelay::Sum(d) => {
                self.block_sum += reward;
                self.block_len += 1;
                if self.block_len == d || episode_over {
                    let paid = self.block_sum;
                    self.block_sum = 0.0;
                    self.block_len = 0;
                    paid
                } else {
                    0.0
                }
            }
            RewardDelay::Lag(d) => {
                self.owed.push_back(reward);
                if episode_over {
                    self.owed.drain(..).sum()
                } else if self.owed.len() > d as usize {
                    self.owed.pop_front().unwrap_or(0.0)
                } else {
                    0.0
                }
            }
        };
        if episode_over {
            self.reset();
        }
        paid
    }
}
