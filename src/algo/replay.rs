//! VDFP's replay store: whole episodes, not copies of windows (100k windows
//! of 256 x 24 floats would be 2.4 GB). A window is an index `(episode,
//! start)`; a batch is gathered from the episodes when it is sampled.
//!
//! Capacity is counted in windows; when a new episode pushes the total past
//! it, the oldest episodes are dropped whole (first in, first out at
//! episode granularity, so the store never holds more than the capacity).

use std::collections::VecDeque;

use rand::Rng;

/// One finished episode as VDFP stores it.
#[derive(Clone, Debug)]
pub struct StoredEpisode {
    /// `[T, s]` observations (the ones acted on).
    pub states: Vec<f32>,
    /// `[T, a]` actions taken.
    pub actions: Vec<f32>,
    /// `[n_windows]` truncated discounted return of each stored window.
    pub window_returns: Vec<f32>,
    pub len: usize,
}

/// The store and its window index.
pub struct EpisodeReplay {
    obs_dim: usize,
    act_dim: usize,
    window: usize,
    min_window: usize,
    gamma: f64,
    capacity: usize,
    episodes: VecDeque<StoredEpisode>,
    windows: usize,
}

/// A gathered batch, laid out for the model's input tensors.
#[derive(Clone, Debug, Default)]
pub struct WindowBatch {
    pub windows: Vec<f32>,
    pub conditions: Vec<f32>,
    pub states: Vec<f32>,
    pub returns: Vec<f32>,
}

impl EpisodeReplay {
    pub fn new(obs_dim: usize, act_dim: usize, window: usize, min_window: usize, gamma: f64, capacity: usize) -> Self {
        EpisodeReplay { obs_dim, act_dim, window, min_window, gamma, capacity, episodes: VecDeque::new(), windows: 0 }
    }

    /// Windows currently stored.
    pub fn windows(&self) -> usize {
        self.windows
    }

    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Stores a finished episode: `states[T, s]`, `actions[T, a]`, `rewards[T]`.
    /// Windows start at every step except the last `min_window`.
    pub fn push(&mut self, states: Vec<f32>, actions: Vec<f32>, rewards: &[f64]) {
        let len = rewards.len();
        assert_eq!(states.len(), len * self.obs_dim);
        assert_eq!(actions.len(), len * self.act_dim);
        let starts = len.saturating_sub(self.min_window);
        if starts == 0 {
            return;
        }
        let window_returns = (0..starts).map(|i| truncated_return(&rewards[i..(i + self.window).min(len)], self.gamma) as f32).collect();
        self.episodes.push_back(StoredEpisode { states, actions, window_returns, len });
        self.windows += starts;
        while self.windows > self.capacity && self.episodes.len() > 1 {
            let old = self.episodes.pop_front().expect("non-empty");
            self.windows -= old.window_returns.len();
        }
    }

    /// Samples `batch` windows uniformly and gathers them.
    pub fn sample(&self, rng: &mut impl Rng, batch: usize, out: &mut WindowBatch) {
        let (s, a, l) = (self.obs_dim, self.act_dim, self.window);
        let f = s + a;
        out.windows.clear();
        out.windows.resize(batch * l * f, 0.0);
        out.conditions.resize(batch * f, 0.0);
        out.states.resize(batch * s, 0.0);
        out.returns.resize(batch, 0.0);
        for b in 0..batch {
            let (episode, start) = self.locate(rng.random_range(0..self.windows));
            let steps = l.min(episode.len - start);
            let dst = &mut out.windows[b * l * f..(b + 1) * l * f];
            // Zero padding past the episode's end.
            dst[steps * f..].fill(0.0);
            for j in 0..steps {
                let t = start + j;
                dst[j * f..j * f + s].copy_from_slice(&episode.states[t * s..(t + 1) * s]);
                dst[j * f + s..(j + 1) * f].copy_from_slice(&episode.actions[t * a..(t + 1) * a]);
            }
            out.conditions[b * f..(b + 1) * f].copy_from_slice(&dst[..f]);
            out.states[b * s..(b + 1) * s].copy_from_slice(&dst[..s]);
            out.returns[b] = episode.window_returns[start];
        }
    }

    /// The episode and start step of global window `index`.
    fn locate(&self, mut index: usize) -> (&StoredEpisode, usize) {
        for e in &self.episodes {
            if index < e.window_returns.len() {
                return (e, index);
            }
            index -= e.window_returns.len();
        }
        unreachable!("window index within the store")
    }
}

/// `sum_j gamma^j r_j` over the given rewards.
pub fn truncated_return(rewards: &[f64], gamma: f64) -> f64 {
    rewards.iter().rev().fold(0.0, |acc, r| r + gamma * acc)
}

impl EpisodeReplay {
    /// Every stored episode as named tensors `NNNNNN.{states,actions,window_returns}`, oldest first (for checkpoints).
    pub fn export(&self) -> Vec<(String, Vec<f32>)> {
        self.episodes
            .iter()
            .enumerate()
            .flat_map(|(i, e)| [(format!("{i:06}.states"), e.states.clone()), (format!("{i:06}.actions"), e.actions.clone()), (format!("{i:06}.window_returns"), e.window_returns.clone())])
            .collect()
    }

    /// Replaces the contents with exported episodes.
    pub fn import(&mut self, tensors: Vec<(String, Vec<f32>)>) -> Result<(), String> {
        let mut map: std::collections::HashMap<String, Vec<f32>> = tensors.into_iter().collect();
        let mut episodes = Vec::new();
        for i in 0.. {
            let key = |what: &str| format!("{i:06}.{what}");
            match (map.remove(&key("states")), map.remove(&key("actions")), map.remove(&key("window_returns"))) {
                (Some(s), Some(a), Some(r)) => episodes.push([s, a, r]),
                _ => break,
            }
        }
        if !map.is_empty() {
            return Err(format!("the replay checkpoint has {} tensors that are not VDFP episodes", map.len()));
        }
        self.episodes.clear();
        self.windows = 0;
        for [states, actions, window_returns] in episodes {
            let len = states.len() / self.obs_dim;
            if states.len() != len * self.obs_dim || actions.len() != len * self.act_dim || window_returns.len() > len {
                return Err(format!("a stored episode has inconsistent sizes (states {}, actions {}, windows {})", states.len(), actions.len(), window_returns.len()));
            }
            self.windows += window_returns.len();
            self.episodes.push_back(StoredEpisode { states, actions, window_returns, len });
        }
        Ok(())
    }
}
