//! VDFP's replay store: whole episodes, not copies of windows (100k windows
//! of 256 x 24 floats would be 2.4 GB). A window is an index `(episode,
//! start)`; a batch is sampled as indices and gathered on the executor
//! (`replay/gather_windows`) from a ring of steps that mirrors the stored
//! episodes, so on a GPU the store lives on the device and a step uploads
//! two indices and a return per window.
//!
//! Capacity is counted in windows; when a new episode pushes the total past
//! it, the oldest episodes are dropped whole (first in, first out at
//! episode granularity, so the store never holds more than the capacity).
//! Each episode occupies a contiguous span of the ring (an episode that
//! would run past the ring's end starts at 0 instead); the ring is sized
//! with room to spare (see [`ring_steps`]), and an old episode whose span a
//! new one would overwrite is dropped too.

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
    /// Where its steps start in the ring.
    pub ring_offset: usize,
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
    ring: usize,
    next_offset: usize,
}

/// A sampled batch as the gather takes it: per window its first step's ring
/// position, its valid steps (zero padding after) and its truncated return.
#[derive(Clone, Debug, Default)]
pub struct WindowIndices {
    pub starts: Vec<u32>,
    pub lengths: Vec<u32>,
    pub returns: Vec<f32>,
}

/// Ring size (in steps) for a store of `capacity` windows of episodes up to
/// `max_episode` steps: the capacity, a quarter more for the steps whose
/// windows are not stored (an episode's last `min_window`), and one episode.
pub fn ring_steps(capacity: usize, max_episode: usize) -> usize {
    capacity + capacity / 4 + max_episode
}

impl EpisodeReplay {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        window: usize,
        min_window: usize,
        gamma: f64,
        capacity: usize,
        ring: usize,
    ) -> Self {
        EpisodeReplay {
            obs_dim,
            act_dim,
            window,
            min_window,
            gamma,
            capacity,
            episodes: VecDeque::new(),
            windows: 0,
            ring,
            next_offset: 0,
        }
    }

    /// Windows currently stored.
    pub fn windows(&self) -> usize {
        self.windows
    }

    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Stores a finished episode: `states[T, s]`, `actions[T, a]`, `rewards[T]`.
    /// Windows start at every step except the last `min_window`. Returns the
    /// stored episode (its ring span is where the executor's copy goes), or
    /// None when it has no window or is longer than the ring.
    pub fn push(&mut self, states: Vec<f32>, actions: Vec<f32>, rewards: &[f64]) -> Option<&StoredEpisode> {
        let len = rewards.len();
        assert_eq!(states.len(), len * self.obs_dim);
        assert_eq!(actions.len(), len * self.act_dim);
        let starts = len.saturating_sub(self.min_window);
        if starts == 0 || len > self.ring {
            return None;
        }
        let offset = if self.next_offset + len > self.ring { 0 } else { self.next_offset };
        let overlaps = |e: &StoredEpisode| e.ring_offset < offset + len && offset < e.ring_offset + e.len;
        while self.episodes.iter().any(overlaps) {
            let old = self.episodes.pop_front().expect("an overlapping episode is stored");
            self.windows -= old.window_returns.len();
        }
        let window_returns =
            (0..starts).map(|i| truncated_return(&rewards[i..(i + self.window).min(len)], self.gamma) as f32).collect();
        self.episodes.push_back(StoredEpisode { states, actions, window_returns, len, ring_offset: offset });
        self.next_offset = offset + len;
        self.windows += starts;
        while self.windows > self.capacity && self.episodes.len() > 1 {
            let old = self.episodes.pop_front().expect("non-empty");
            self.windows -= old.window_returns.len();
        }
        self.episodes.back()
    }

    /// Samples `batch` windows uniformly, as indices for the gather.
    pub fn sample(&self, rng: &mut impl Rng, batch: usize, out: &mut WindowIndices) {
        assert!(self.windows > 0, "no window to sample yet: callers wait until an episode outlasts vdfp.min_window");
        out.starts.clear();
        out.lengths.clear();
        out.returns.clear();
        for _ in 0..batch {
            let (episode, start) = self.locate(rng.random_range(0..self.windows));
            out.starts.push((episode.ring_offset + start) as u32);
            out.lengths.push(self.window.min(episode.len - start) as u32);
            out.returns.push(episode.window_returns[start]);
        }
    }

    /// Steps in the ring.
    pub fn ring(&self) -> usize {
        self.ring
    }

    /// The stored episodes, oldest first.
    pub fn stored(&self) -> impl Iterator<Item = &StoredEpisode> {
        self.episodes.iter()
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
            .flat_map(|(i, e)| {
                [
                    (format!("{i:06}.states"), e.states.clone()),
                    (format!("{i:06}.actions"), e.actions.clone()),
                    (format!("{i:06}.window_returns"), e.window_returns.clone()),
                ]
            })
            .collect()
    }

    /// Each stored episode's ring offset, and where the next one goes (for checkpoints).
    pub fn layout(&self) -> (Vec<usize>, usize) {
        (self.episodes.iter().map(|e| e.ring_offset).collect(), self.next_offset)
    }

    /// Replaces the contents with exported episodes laid out as [`layout`](Self::layout) said.
    pub fn import(&mut self, tensors: Vec<(String, Vec<f32>)>, layout: (Vec<usize>, usize)) -> Result<(), String> {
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
        let (offsets, next_offset) = layout;
        if offsets.len() != episodes.len() || next_offset > self.ring {
            return Err(format!(
                "the replay checkpoint's layout lists {} episodes for {} stored",
                offsets.len(),
                episodes.len()
            ));
        }
        self.episodes.clear();
        self.windows = 0;
        for ([states, actions, window_returns], ring_offset) in episodes.into_iter().zip(offsets) {
            let len = states.len() / self.obs_dim;
            if states.len() != len * self.obs_dim
                || actions.len() != len * self.act_dim
                || window_returns.len() > len
                || ring_offset + len > self.ring
            {
                return Err(format!(
                    "a stored episode has inconsistent sizes (states {}, actions {}, windows {}, ring offset {ring_offset} of {})",
                    states.len(),
                    actions.len(),
                    window_returns.len(),
                    self.ring
                ));
            }
            self.windows += window_returns.len();
            self.episodes.push_back(StoredEpisode { states, actions, window_returns, len, ring_offset });
        }
        self.next_offset = next_offset;
        Ok(())
    }
}

impl StoredEpisode {
    /// Its steps as the ring holds them: `[len, s + a]`, each step's state then action.
    pub fn interleaved(&self, obs: usize, act: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len * (obs + act));
        for t in 0..self.len {
            out.extend_from_slice(&self.states[t * obs..(t + 1) * obs]);
            out.extend_from_slice(&self.actions[t * act..(t + 1) * act]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn episode(len: usize, first: f32) -> (Vec<f32>, Vec<f32>, Vec<f64>) {
        (
            (0..len * 2).map(|i| first + i as f32).collect(),
            (0..len).map(|i| -(first + i as f32)).collect(),
            vec![1.0; len],
        )
    }

    #[test]
    fn episodes_take_contiguous_ring_spans_and_evict_what_they_overwrite() {
        // obs 2, act 1, window 4, no min_window, capacity 100 windows, a ring of 20 steps.
        let mut r = EpisodeReplay::new(2, 1, 4, 0, 0.5, 100, 20);
        for (len, want_offset) in [(8, 0), (8, 8), (8, 0), (3, 8)] {
            let (s, a, rw) = episode(len, 0.0);
            assert_eq!(r.push(s, a, &rw).unwrap().ring_offset, want_offset);
        }
        // The third episode wrapped to 0 and overwrote the first; the fourth, at 8, the second.
        assert_eq!(r.layout(), (vec![0, 8], 11));
        assert_eq!(r.windows(), 8 + 3);
        // Longer than the ring: not stored.
        let (s, a, rw) = episode(21, 0.0);
        assert!(r.push(s, a, &rw).is_none());
    }

    #[test]
    fn sampled_indices_point_at_the_windows_and_their_returns() {
        let mut r = EpisodeReplay::new(2, 1, 4, 1, 0.5, 100, ring_steps(100, 10));
        let (s, a, _) = episode(6, 10.0);
        r.push(s, a, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mut out = WindowIndices::default();
        r.sample(&mut rng, 50, &mut out);
        for b in 0..50 {
            let start = out.starts[b] as usize;
            assert!(start < 5, "min_window 1 leaves the last step out");
            assert_eq!(out.lengths[b] as usize, 4.min(6 - start));
            let rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
            let want = truncated_return(&rewards[start..(start + 4).min(6)], 0.5) as f32;
            assert_eq!(out.returns[b], want);
        }
        let e = r.stored().next().unwrap();
        assert_eq!(&e.interleaved(2, 1)[..6], &[10.0, 11.0, -10.0, 12.0, 13.0, -11.0]);
    }
}
