//! The baselines as the paper ran them (its Appendix B, and the VDFP
//! authors' code where the paper is silent): their initialisation, DDPG's
//! warm-up and time feature, and PPO's and A2C's update period per task.

use std::process::Command;

use vdfp_gpu::algo::trainer::Exploration;
use vdfp_gpu::config::RunConfig;
use vdfp_gpu::gpu::DeviceChoice;

const QUICK: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");

fn config(sets: &[&str]) -> RunConfig {
    let text = std::fs::read_to_string(QUICK).unwrap();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    RunConfig::load(Some(("quick.toml", &text)), &sets).unwrap()
}

/// The root-mean-square of a checkpoint tensor and its shape.
fn rms_and_shape(run: &std::path::Path, name: &str) -> (f64, Vec<usize>) {
    let bytes = std::fs::read(run.join("checkpoint/model.safetensors")).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let view = file.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let values: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    ((values.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / values.len() as f64).sqrt(), view.shape().to_vec())
}

/// DDPG, DDSR, PPO and A2C start from weights with std sqrt(1 / fan_in), as
/// the authors' code does (1 / fan_in would give an RMS of 0.2 on
/// InvertedPendulum's 5 inputs, where sqrt gives 0.45).
#[test]
fn baselines_start_from_the_authors_initialisation() {
    for algo in ["ddpg", "ddsr", "ppo", "a2c"] {
        let dir = std::env::temp_dir().join(format!("vdfp-baselines-{}-{algo}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
            .args([
                "train",
                "--device",
                "cpu",
                "--no-progress",
                "--config",
                QUICK,
                "--algo",
                algo,
                "--set",
                "total_steps=1",
                "--set",
                &format!("run.dir=\"{}\"", dir.display()),
            ])
            .output()
            .unwrap();
        assert!(out.status.success(), "{algo}: {}", String::from_utf8_lossy(&out.stderr));
        let run = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).unwrap();
        let (rms, shape) = rms_and_shape(&run, "actor.hidden0.weight");
        let want = (1.0 / shape[0] as f64).sqrt();
        assert!((rms / want - 1.0).abs() < 0.1, "{algo}: actor.hidden0.weight {shape:?} has RMS {rms}, want {want}");
        let (rms, shape) = rms_and_shape(&run, "actor.hidden1.weight");
        let want = (1.0 / shape[0] as f64).sqrt();
        assert!((rms / want - 1.0).abs() < 0.1, "{algo}: actor.hidden1.weight has RMS {rms}, want {want}");
    }
}

/// DDPG explores with its actor plus N(0, 0.1) from the first step and sees
/// the time feature, as the authors' script does; uniform collection stays a switch.
#[test]
fn ddpg_warms_up_with_its_policy_and_sees_the_time_feature() {
    let make = |sets: &[&str]| vdfp_gpu::agents::agent(&config(sets), DeviceChoice::Cpu).unwrap();
    let agent = make(&["algo=\"ddpg\""]);
    assert_eq!(agent.exploration(0), Exploration::Gaussian(0.1));
    assert_eq!(agent.phase(0), "collect", "no updates before ddpg.random_steps");
    let uniform = make(&["algo=\"ddpg\"", "ddpg.warmup=\"uniform\""]);
    assert_eq!(uniform.exploration(0), Exploration::Uniform);
    assert_eq!(uniform.exploration(20_000), Exploration::Gaussian(0.1));
    assert!(config(&["algo=\"ddpg\""]).task().unwrap().1.time_feature, "DDPG sees t / 1000");
    assert!(!config(&["algo=\"td3\""]).task().unwrap().1.time_feature, "TD3 sees the raw task");
}

/// PPO and A2C update every 2 episodes on HalfCheetah and every 5 on Walker2d,
/// in the configs and in every suite run.
#[test]
fn ppo_and_a2c_update_every_five_episodes_on_walker2d() {
    for suite in vdfp_gpu::sweep::SUITES {
        for quick in [false, true] {
            for spec in vdfp_gpu::sweep::suite(suite, quick).unwrap() {
                let c = spec.config().unwrap();
                let every = match c.algo.as_str() {
                    "ppo" => c.ppo.episodes_per_update,
                    "a2c" => c.a2c.episodes_per_update,
                    _ => continue,
                };
                let want = if c.env.task.starts_with("Walker2d") { 5 } else { 2 };
                assert_eq!(every, want, "{suite} {}: {} updates every {every} episodes", spec.name, c.env.task);
            }
        }
    }
}
