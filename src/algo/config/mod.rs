//! Each algorithm's config section: its settings, their defaults (the
//! paper's values) and their range checks. These are leaves: nothing here
//! imports an algorithm or the run config, so the run config (`RunConfig`)
//! can hold every section while the algorithms read the run config.

pub mod ddpg;
pub mod ddsr;
pub mod policy_gradient;
pub mod sac;
pub mod td3;
pub mod vdfp;

pub use ddpg::DdpgConfig;
pub use ddsr::DdsrConfig;
pub use policy_gradient::PolicyGradientConfig;
pub use sac::SacConfig;
pub use td3::Td3Config;
pub use vdfp::VdfpConfig;

/// How an off-policy agent acts during its first `random_steps` steps,
/// before it learns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Warmup {
    /// Uniformly random actions (TD3's and SAC's reference code).
    Uniform,
    /// The untrained policy plus its exploration noise (the VDFP authors' DDPG).
    Policy,
}

/// Range checks shared by every section's `validate`; each message names `section.key`.
pub mod check {
    /// Every value finite and above 0.
    pub fn positive(section: &str, pairs: &[(&str, f64)]) -> Result<(), String> {
        match pairs.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            Some((key, v)) => Err(format!("{section}.{key} must be a positive number, got {v}")),
            None => Ok(()),
        }
    }

    /// Every value at least 0 (infinity allowed).
    pub fn non_negative(section: &str, pairs: &[(&str, f64)]) -> Result<(), String> {
        match pairs.iter().find(|(_, v)| !(*v >= 0.0)) {
            Some((key, v)) => Err(format!("{section}.{key} must not be negative, got {v}")),
            None => Ok(()),
        }
    }

    /// Every value in (0, 1] (rates, discounts).
    pub fn unit_interval(section: &str, pairs: &[(&str, f64)]) -> Result<(), String> {
        match pairs.iter().find(|(_, v)| !(*v > 0.0 && *v <= 1.0)) {
            Some((key, v)) => Err(format!("{section}.{key} must be in (0, 1], got {v}")),
            None => Ok(()),
        }
    }

    /// The largest count, layer width, batch or window (2^18). A tensor's
    /// length is a product of at most four sizes (batch x window x 4 x width
    /// in the LSTM), so with this bound every length and their sum fit in
    /// 64 bits and the memory check sees true sizes, never wrapped ones.
    pub const MAX_COUNT: usize = 1 << 18;
    /// The largest replay buffer or rollout, in steps or windows (2^32).
    pub const MAX_BUFFER: usize = 1 << 32;

    /// Every count in 1..=[`MAX_COUNT`].
    pub fn counts(section: &str, pairs: &[(&str, usize)]) -> Result<(), String> {
        within(section, pairs, MAX_COUNT)
    }

    /// Every buffer size in 1..=[`MAX_BUFFER`].
    pub fn buffers(section: &str, pairs: &[(&str, usize)]) -> Result<(), String> {
        within(section, pairs, MAX_BUFFER)
    }

    fn within(section: &str, pairs: &[(&str, usize)], max: usize) -> Result<(), String> {
        match pairs.iter().find(|(_, v)| *v == 0 || *v > max) {
            Some((key, 0)) => Err(format!("{section}.{key} must be at least 1")),
            Some((key, v)) => Err(format!("{section}.{key} = {v} is more than the largest supported, {max}")),
            None => Ok(()),
        }
    }

    /// Every list of layer widths non-empty, every width in 1..=[`MAX_COUNT`].
    pub fn widths(section: &str, pairs: &[(&str, &[usize])]) -> Result<(), String> {
        match pairs.iter().find(|(_, w)| w.is_empty() || w.iter().any(|&n| n == 0 || n > MAX_COUNT)) {
            Some((key, w)) => {
                Err(format!("{section}.{key} must list at least one layer width, each 1 to {MAX_COUNT}, got {w:?}"))
            }
            None => Ok(()),
        }
    }
}
