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

/// A PPO or A2C agent on InvertedPendulum-v5 (4 observations, 1 action) with
/// `sets` (64-row batches, an update after every episode of at least 128 steps).
fn policy_gradient_agent(algo: &str, sets: &[&str]) -> Box<dyn vdfp_gpu::algo::trainer::Agent> {
    let mut all = vec![
        format!("algo=\"{algo}\""),
        format!("{algo}.batch_size=64"),
        format!("{algo}.min_steps_per_update=128"),
        format!("{algo}.episodes_per_update=1"),
        format!("{algo}.actor_epochs=3"),
        format!("{algo}.critic_epochs=2"),
    ];
    all.extend(sets.iter().map(|s| s.to_string()));
    let text = std::fs::read_to_string(QUICK).unwrap();
    let config = RunConfig::load(Some(("quick.toml", &text)), &all).unwrap();
    vdfp_gpu::agents::agent(&config, DeviceChoice::Cpu).unwrap()
}

/// Feeds one episode of `steps` made-up transitions (actions beyond the
/// control range, rewards that vary), ending it so the agent updates.
fn feed_episode(agent: &mut dyn vdfp_gpu::algo::trainer::Agent, steps: usize, salt: f32) {
    for t in 0..steps {
        let obs: Vec<f32> = (0..4).map(|i| ((t * 4 + i) as f32 * 0.37 + salt).sin()).collect();
        let next: Vec<f32> = obs.iter().map(|x| x * 0.9).collect();
        let action = [2.5 * ((t as f32 + salt) * 0.61).sin()];
        agent.observe(&obs, &action, 1.0 + (t as f64 * 0.3).cos(), &next, false).unwrap();
    }
    let episode = vdfp_gpu::algo::trainer::EpisodeData { states: &[], actions: &[], rewards: &[] };
    agent.episode_end(steps as u64, episode).unwrap();
}

fn tensor(agent: &mut dyn vdfp_gpu::algo::trainer::Agent, name: &str) -> Vec<f32> {
    let t = agent.graph().named().iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no {name}")).1;
    agent.executor().download(t).unwrap()
}

/// The Adam step counts of the policy and the value network (the graph's first two counters).
fn adam_steps(agent: &mut dyn vdfp_gpu::algo::trainer::Agent) -> (u32, u32) {
    let counters = agent.executor().counters().unwrap();
    (counters[0], counters[1])
}

/// Each of the VDFP authors' PPO and A2C settings, against the standard one.
#[test]
fn ppo_and_a2c_as_the_authors_code_ran_them() {
    // Minibatches: 3 epochs of 200 // 64 = 3 steps; full batch: one step per epoch.
    let mut standard = policy_gradient_agent("ppo", &[]);
    feed_episode(standard.as_mut(), 200, 0.0);
    assert_eq!(adam_steps(standard.as_mut()), (9, 6));
    let mut full = policy_gradient_agent("ppo", &["ppo.actor_update=\"full_batch\""]);
    feed_episode(full.as_mut(), 200, 0.0);
    assert_eq!(adam_steps(full.as_mut()), (3, 6));

    // The previous rollout joins the value network's data at the second update: 2 epochs of 400 // 64 = 6 steps.
    let mut previous = policy_gradient_agent("ppo", &["ppo.critic_previous_rollout=true"]);
    for salt in [0.0, 1.0] {
        feed_episode(previous.as_mut(), 200, salt);
        feed_episode(standard.as_mut(), 200, salt);
    }
    assert_eq!(adam_steps(previous.as_mut()).1, 6 + 12);
    assert_eq!(adam_steps(standard.as_mut()).1, 6 + 6 + 6);

    // The log std's first Adam step is lr_actor (1e-4) times its scale.
    let first_step = |scale: &str| {
        let mut agent = policy_gradient_agent("ppo", &["ppo.actor_update=\"full_batch\"", "ppo.actor_epochs=1", scale]);
        let before = tensor(agent.as_mut(), "actor.log_std")[0];
        feed_episode(agent.as_mut(), 200, 0.0);
        (tensor(agent.as_mut(), "actor.log_std")[0] - before).abs()
    };
    let (plain, fast) = (first_step("ppo.log_std_lr_scale=1"), first_step("ppo.log_std_lr_scale=6.5"));
    assert!((plain / 1e-4 - 1.0).abs() < 1e-2 && (fast / plain / 6.5 - 1.0).abs() < 1e-2, "{plain} {fast}");

    // Stored actions: the sample as drawn, or clipped to [-1, 1].
    for (clip, beyond) in [(false, true), (true, false)] {
        let mut agent = policy_gradient_agent("a2c", &[&format!("a2c.store_clipped_actions={clip}")]);
        feed_episode(agent.as_mut(), 100, 0.0); // below min_steps_per_update: stored, no update
        let replay = agent.save().unwrap().replay;
        let actions = &replay.iter().find(|(n, _)| n == "actions").unwrap().1;
        assert_eq!(actions.iter().any(|a| a.abs() > 1.0), beyond, "clip {clip}");
    }

    // The value network's targets: one 200-row batch holds every step's target.
    for (target, monte_carlo) in [("gae", false), ("monte_carlo", true)] {
        let set = format!("ppo.value_target=\"{target}\"");
        let mut agent = policy_gradient_agent("ppo", &[&set, "ppo.batch_size=200", "ppo.min_steps_per_update=200"]);
        feed_episode(agent.as_mut(), 200, 0.0);
        let mut got = tensor(agent.as_mut(), "in.returns");
        got.sort_by(f32::total_cmp);
        let rewards: Vec<f32> = (0..200).map(|t| (1.0 + (t as f64 * 0.3).cos()) as f32).collect();
        let mut end = vec![0.0f32; 200];
        end[199] = 1.0;
        let mut want: Vec<f32> =
            vdfp_gpu::algo::ppo::monte_carlo_returns(&rewards, &end, 0.99).iter().map(|&x| x as f32).collect();
        want.sort_by(f32::total_cmp);
        assert_eq!(got == want, monte_carlo, "{target}");
    }

    // The presets: the authors' adds the time feature to PPO and A2C, and their settings.
    let authors = config(&["algo=\"ppo\"", "preset=\"authors\""]);
    assert!(authors.task().unwrap().1.time_feature);
    assert!(!config(&["algo=\"ppo\""]).task().unwrap().1.time_feature);
    assert_eq!((authors.ppo.initial_log_std, authors.ppo.log_std_lr_scale), (-0.5, 6.5));
    let a2c = config(&["algo=\"a2c\"", "preset=\"authors\""]);
    assert_eq!(a2c.a2c.actor_epochs, 1);
}

#[test]
fn monte_carlo_returns_restart_at_each_episode_end() {
    let returns = vdfp_gpu::algo::ppo::monte_carlo_returns(&[1.0, 2.0, 3.0, 4.0], &[0.0, 1.0, 0.0, 1.0], 0.5);
    assert_eq!(returns, vec![2.0, 2.0, 5.0, 4.0]);
}
