//! Task behaviour beyond the Gymnasium fixtures: seeding, observation layout,
//! time feature, truncation, settings, bad input, instability, the delayed
//! rewards and the host-thread runner.

use vdfp_gpu::env::replay::ReplayInput;
use vdfp_gpu::env::{DelayedRewards, EnvError, EnvRunner, EnvSpec, RewardDelay, Task, TaskKind, TaskOverrides};

fn zeros(task: &Task) -> Vec<f64> {
    vec![0.0; task.action_dim()]
}

#[test]
fn observation_and_action_sizes_are_gymnasiums() {
    for (kind, obs, act) in [
        (TaskKind::HalfCheetah, 17, 6),
        (TaskKind::Walker2d, 17, 6),
        (TaskKind::Hopper, 11, 3),
        (TaskKind::InvertedPendulum, 4, 1),
        (TaskKind::InvertedDoublePendulum, 9, 1),
    ] {
        let mut task = Task::with_defaults(kind, 0).unwrap();
        assert_eq!((task.obs_dim(), task.action_dim()), (obs, act), "{}", kind.name());
        assert_eq!(task.reset().len(), obs);
        assert_eq!(task.step(&zeros(&task)).unwrap().obs.len(), obs);
    }
}

#[test]
fn same_seed_same_episode_bit_for_bit_other_seed_differs() {
    for kind in TaskKind::ALL {
        let run = |seed| {
            let mut task = Task::with_defaults(kind, seed).unwrap();
            let mut trace = vec![task.reset()];
            let action: Vec<f64> = (0..task.action_dim()).map(|i| 0.3 * (i as f64 - 1.0)).collect();
            for _ in 0..30 {
                let step = task.step(&action).unwrap();
                trace.push(step.obs.clone());
                trace.push(vec![step.reward]);
                if step.done() {
                    trace.push(task.reset());
                }
            }
            trace
        };
        let a = run(7);
        let b = run(7);
        let bits = |t: &Vec<Vec<f64>>| t.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "{}", kind.name());
        assert_ne!(bits(&a), bits(&run(8)), "{}: seeds 7 and 8 gave the same episode", kind.name());
    }
}

#[test]
fn reset_noise_stays_within_its_scale() {
    // Walker2d draws uniform noise in [-0.005, 0.005) on qpos and qvel.
    let mut task = Task::with_defaults(TaskKind::Walker2d, 3).unwrap();
    let base = {
        let mut t = Task::new(
            TaskKind::Walker2d,
            TaskOverrides { reset_noise_scale: Some(0.0), ..Default::default() }.apply(TaskKind::Walker2d).unwrap(),
            0,
        )
        .unwrap();
        t.reset()
    };
    let mut moved = 0.0f64;
    for _ in 0..50 {
        let obs = task.reset();
        for (i, (o, b)) in obs.iter().zip(&base).enumerate() {
            assert!((o - b).abs() <= 0.005 + 1e-12, "obs[{i}] moved {} from the initial state", o - b);
            moved = moved.max((o - b).abs());
        }
    }
    assert!(moved > 0.004, "noise too small: {moved}");
}

#[test]
fn time_feature_counts_steps_over_the_limit() {
    let params = TaskOverrides { time_feature: Some(true), ..Default::default() }.apply(TaskKind::HalfCheetah).unwrap();
    let mut task = Task::new(TaskKind::HalfCheetah, params, 0).unwrap();
    assert_eq!(task.obs_dim(), 18);
    assert_eq!(*task.reset().last().unwrap(), 0.0);
    for t in 1..=3 {
        let step = task.step(&zeros(&task)).unwrap();
        assert_eq!(*step.obs.last().unwrap(), t as f64 / 1000.0);
    }
}

#[test]
fn episodes_truncate_at_1000_steps() {
    let mut task = Task::with_defaults(TaskKind::HalfCheetah, 0).unwrap();
    task.reset();
    for t in 1..=1000 {
        let step = task.step(&zeros(&task)).unwrap();
        assert_eq!(step.truncated, t == 1000, "step {t}");
        assert!(!step.terminated);
    }
}

#[test]
fn actions_outside_the_range_are_clamped_but_cost_their_raw_size() {
    let mut a = Task::with_defaults(TaskKind::HalfCheetah, 0).unwrap();
    let mut b = Task::with_defaults(TaskKind::HalfCheetah, 0).unwrap();
    a.reset();
    b.reset();
    let inside = vec![1.0; 6];
    let outside = vec![4.0; 6];
    let sa = a.step(&inside).unwrap();
    let sb = b.step(&outside).unwrap();
    assert_eq!(sa.obs, sb.obs, "MuJoCo clamps the control to [-1, 1]");
    let ctrl = |s: &vdfp_gpu::env::Step| s.info.iter().find(|(k, _)| *k == "reward_ctrl").unwrap().1;
    assert!((ctrl(&sa) + 0.6).abs() < 1e-12);
    assert!((ctrl(&sb) + 9.6).abs() < 1e-12, "Gymnasium charges the raw action");
}

#[test]
fn bad_actions_are_rejected_before_mujoco() {
    let mut task = Task::with_defaults(TaskKind::Hopper, 0).unwrap();
    let before = task.reset();
    for (action, needle) in [
        (vec![0.0; 2], "has 2 values"),
        (vec![0.0, f64::NAN, 0.0], "value 1 is NaN"),
        (vec![f64::INFINITY, 0.0, 0.0], "value 0 is inf"),
    ] {
        let err = task.step(&action).unwrap_err().to_string();
        assert!(err.contains(needle), "{err}");
    }
    assert_eq!(task.steps(), 0);
    assert_eq!(task.observation(), before, "nothing was simulated");
}

#[test]
fn an_unstable_simulation_ends_the_episode_and_says_why() {
    let mut task = Task::with_defaults(TaskKind::Hopper, 0).unwrap();
    let mut qvel = vec![0.0; task.nv()];
    qvel[3] = 1e12; // beyond MuJoCo's mjMAXVAL (1e10): it resets and warns
    let qpos = vec![0.0, 1.25, 0.0, 0.0, 0.0, 0.0];
    task.reset_to(&qpos, &qvel).unwrap();
    let step = task.step(&zeros(&task)).unwrap();
    let why = step.unstable.as_deref().expect("instability reported");
    assert!(why.contains("qvel") && why.contains("unstable"), "{why}");
    assert!(step.truncated && step.done());
}

#[test]
fn settings_follow_gymnasium_keywords_and_reject_the_wrong_ones() {
    let p = TaskOverrides { frame_skip: Some(2), ctrl_cost_weight: Some(0.5), ..Default::default() }
        .apply(TaskKind::HalfCheetah)
        .unwrap();
    assert_eq!((p.frame_skip, p.ctrl_cost_weight), (2, Some(0.5)));
    let task = Task::new(TaskKind::HalfCheetah, p, 0).unwrap();
    assert!((task.dt() - 0.02).abs() < 1e-15);

    let err = TaskOverrides { healthy_z_range: Some([0.5, 2.0]), ..Default::default() }
        .apply(TaskKind::HalfCheetah)
        .unwrap_err();
    assert!(err.to_string().contains("healthy_z_range") && err.to_string().contains("no such setting"), "{err}");
    let err = TaskOverrides { healthy_angle_range: Some([1.0, -1.0]), ..Default::default() }
        .apply(TaskKind::Walker2d)
        .unwrap_err();
    assert!(err.to_string().contains("low < high"), "{err}");
    let err = TaskOverrides { frame_skip: Some(0), ..Default::default() }.apply(TaskKind::Walker2d).unwrap_err();
    assert!(err.to_string().contains("frame_skip"), "{err}");
    let err = toml::from_str::<TaskOverrides>("helthy_reward = 2.0").unwrap_err();
    assert!(err.to_string().contains("helthy_reward"), "{err}");
}

#[test]
fn unknown_task_lists_the_known_ones() {
    let err = TaskKind::from_name("HalfCheetah-v4").unwrap_err().to_string();
    assert!(
        err.contains("HalfCheetah-v4") && err.contains("Walker2d-v5") && err.contains("InvertedDoublePendulum-v5"),
        "{err}"
    );
    assert_eq!(TaskKind::from_name("walker2d-v5").unwrap(), TaskKind::Walker2d);
}

#[test]
fn replay_input_errors_name_the_field_and_index() {
    let cases = [
        (r#"{"qvel": [], "actions": []}"#, "missing field \"qpos\""),
        (r#"{"qpos": [1, "x"], "qvel": [], "actions": []}"#, "qpos[1] is not a number"),
        (r#"{"qpos": [], "qvel": [], "actions": [[0.1], [0.2, null]]}"#, "actions[1][1] is not a number"),
        (r#"{"qpos": [], "qvel": [], "actions": 3}"#, "actions must be an array"),
        ("[1, 2", "not valid JSON"),
    ];
    for (text, needle) in cases {
        let err = ReplayInput::parse(text, "f.json").unwrap_err().to_string();
        assert!(err.contains(needle) && err.contains("f.json"), "{err}");
    }
    let task = Task::with_defaults(TaskKind::InvertedPendulum, 0).unwrap();
    let input =
        ReplayInput::parse(r#"{"qpos": [0, 0], "qvel": [0, 0], "actions": [[0.1], [0.1, 0.2]]}"#, "f.json").unwrap();
    let err = input.check(&task, "f.json").unwrap_err().to_string();
    assert!(err.contains("actions[1] has 2 values"), "{err}");
}

// ---- delayed rewards ----

fn deliver_all(delay: RewardDelay, rewards: &[f64]) -> Vec<f64> {
    let mut d = DelayedRewards::new(delay);
    rewards.iter().enumerate().map(|(t, &r)| d.deliver(r, t + 1 == rewards.len())).collect()
}

fn episode(len: usize, salt: u64) -> Vec<f64> {
    (0..len).map(|t| ((t as u64 * 2654435761 + salt) % 1000) as f64 / 100.0 - 3.0).collect()
}

#[test]
fn delayed_rewards_always_sum_to_the_true_ones() {
    for d in [1u32, 2, 3, 5, 8, 16, 64] {
        for len in 1..=70usize {
            let rewards = episode(len, d as u64);
            let total: f64 = rewards.iter().sum();
            for delay in [RewardDelay::Sum(d), RewardDelay::Lag(d)] {
                let paid: f64 = deliver_all(delay, &rewards).iter().sum();
                assert!(
                    (paid - total).abs() <= 1e-9 * (1.0 + total.abs()),
                    "{delay} length {len}: paid {paid}, earned {total}"
                );
            }
        }
    }
}

#[test]
fn block_sums_are_paid_on_each_blocks_last_step() {
    for d in [2u32, 3, 4] {
        for len in [1usize, 2, 3, 6, 7, 8, 12, 13] {
            let rewards = episode(len, 1);
            let paid = deliver_all(RewardDelay::Sum(d), &rewards);
            for (t, p) in paid.iter().enumerate() {
                let block_end = (t + 1) % d as usize == 0;
                let last = t + 1 == len;
                if block_end || last {
                    let start = t - t % d as usize;
                    let want: f64 = rewards[start..=t].iter().sum();
                    assert!((p - want).abs() < 1e-12, "d {d} len {len} step {t}");
                } else {
                    assert_eq!(*p, 0.0, "d {d} len {len} step {t}: paid early");
                }
            }
        }
    }
}

#[test]
fn lagged_rewards_arrive_d_steps_late_and_the_rest_at_the_end() {
    for d in [1u32, 3, 5] {
        for len in [1usize, 3, 5, 6, 10, 15] {
            let rewards = episode(len, 2);
            let paid = deliver_all(RewardDelay::Lag(d), &rewards);
            let d = d as usize;
            for t in 0..len - 1 {
                let want = if t >= d { rewards[t - d] } else { 0.0 };
                assert_eq!(paid[t], want, "d {d} len {len} step {t}");
            }
            let owed: f64 = rewards[(len - 1).saturating_sub(d)..].iter().sum();
            assert!((paid[len - 1] - owed).abs() < 1e-12, "d {d} len {len}: final payment");
        }
    }
}

#[test]
fn no_delay_is_the_plain_task() {
    let rewards = episode(40, 3);
    for delay in [RewardDelay::None, RewardDelay::Sum(0), RewardDelay::Lag(0), RewardDelay::Sum(1)] {
        assert_eq!(deliver_all(delay, &rewards), rewards, "{delay}");
    }
    assert_eq!(RewardDelay::parse("sum:16").unwrap(), RewardDelay::Sum(16));
    assert_eq!(RewardDelay::parse("lag:3").unwrap(), RewardDelay::Lag(3));
    assert!(RewardDelay::parse("sum:-1").unwrap_err().contains("sum:D"));
}

// ---- runner ----

fn spec(kind: TaskKind, delay: RewardDelay) -> EnvSpec {
    EnvSpec { kind, params: kind.defaults(), delay }
}

#[test]
fn runner_matches_stepping_the_tasks_directly() {
    let n = 3;
    let mut runner = EnvRunner::spawn(spec(TaskKind::Hopper, RewardDelay::Sum(4)), n, 10).unwrap();
    let mut direct: Vec<Task> = (0..n).map(|i| Task::with_defaults(TaskKind::Hopper, 10 + i as u64).unwrap()).collect();
    let mut delays: Vec<DelayedRewards> = (0..n).map(|_| DelayedRewards::new(RewardDelay::Sum(4))).collect();
    for (i, t) in direct.iter_mut().enumerate() {
        assert_eq!(runner.initial_observations()[i], t.reset());
    }
    let mut finished = 0;
    for step in 0..120 {
        let actions: Vec<Vec<f64>> = (0..n).map(|i| vec![0.8 * ((step + i) as f64).sin(); 3]).collect();
        let outcomes = runner.step(actions.clone()).unwrap();
        for i in 0..n {
            let want = direct[i].step(&actions[i]).unwrap();
            let got = &outcomes[i];
            assert_eq!(got.obs, want.obs);
            assert_eq!(got.true_reward, want.reward);
            assert_eq!(got.reward, delays[i].deliver(want.reward, want.done()));
            assert_eq!(got.terminated, want.terminated);
            if want.done() {
                finished += 1;
                let next = direct[i].reset();
                assert_eq!(got.finished.as_ref().unwrap().next_obs, next);
            } else {
                assert!(got.finished.is_none());
            }
        }
    }
    assert!(finished > 3, "episodes ended and reset ({finished})");
    runner.stop().unwrap();
}

#[test]
fn runner_reports_true_episode_returns_under_delay() {
    let mut runner = EnvRunner::spawn(spec(TaskKind::InvertedPendulum, RewardDelay::Lag(5)), 1, 0).unwrap();
    let (mut delivered, mut checked) = (0.0, 0);
    for _ in 0..200 {
        let out = runner.step(vec![vec![2.5]]).unwrap().remove(0);
        delivered += out.reward;
        if let Some(ep) = out.finished {
            assert!((ep.episodic_return - delivered).abs() < 1e-12);
            delivered = 0.0;
            checked += 1;
        }
    }
    assert!(checked > 0);
}

#[test]
fn runner_errors_reach_the_trainer() {
    let mut runner = EnvRunner::spawn(spec(TaskKind::HalfCheetah, RewardDelay::None), 1, 0).unwrap();
    let err = runner.step(vec![vec![f64::NAN; 6]]).unwrap_err();
    assert!(matches!(err, EnvError::BadAction { .. }), "{err}");
    // The thread has stopped; further use is an error, not a hang.
    assert!(runner.step(vec![vec![0.0; 6]]).is_err());

    let mut runner = EnvRunner::spawn(spec(TaskKind::HalfCheetah, RewardDelay::None), 2, 0).unwrap();
    assert!(runner.send(vec![vec![0.0; 6]]).unwrap_err().to_string().contains("1 actions for 2"));
    runner.inject_panic();
    let err = runner.receive().unwrap_err().to_string();
    assert!(err.contains("panicked") && err.contains("injected"), "{err}");
}

#[test]
fn dropping_a_runner_mid_step_does_not_hang() {
    let mut runner = EnvRunner::spawn(spec(TaskKind::Walker2d, RewardDelay::None), 2, 0).unwrap();
    runner.send(vec![vec![0.0; 6]; 2]).unwrap();
    drop(runner);
}

/// `xml_file` loads another model, as Gymnasium's keyword does: Walker2d's v4
/// file (`walker2d.xml`, a left foot of friction 0.9) walks differently from
/// v5's under the same actions; a name that is not a model file is refused.
#[test]
fn xml_file_picks_the_model_and_names_a_missing_one() {
    let trace = |xml: Option<&str>| {
        let p =
            TaskOverrides { xml_file: xml.map(String::from), ..Default::default() }.apply(TaskKind::Walker2d).unwrap();
        let mut task = Task::new(TaskKind::Walker2d, p, 5).unwrap();
        task.reset();
        let mut obs = Vec::new();
        for t in 0..300 {
            let action: Vec<f64> = (0..6).map(|i| ((t * 6 + i) as f64 * 0.7).sin()).collect();
            let step = task.step(&action).unwrap();
            obs.extend(step.obs.iter().map(|x| x.to_bits()));
            if step.done() {
                task.reset();
            }
        }
        obs
    };
    assert_eq!(trace(None), trace(Some("walker2d_v5.xml")), "v5's file is the default");
    assert_ne!(trace(None), trace(Some("walker2d.xml")), "v4's feet make another trajectory");
    let err = TaskOverrides { xml_file: Some("walker2d.json".into()), ..Default::default() }
        .apply(TaskKind::Walker2d)
        .unwrap_err();
    assert!(err.to_string().contains("xml_file"), "{err}");
    let p =
        TaskOverrides { xml_file: Some("missing.xml".into()), ..Default::default() }.apply(TaskKind::Walker2d).unwrap();
    let err = Task::new(TaskKind::Walker2d, p, 0).err().expect("no such file").to_string();
    assert!(err.contains("missing.xml") && err.contains("xml_file"), "{err}");
}
