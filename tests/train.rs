//! VDFP training end to end: the two executors agree step by step, a resumed
//! run reproduces an uninterrupted one, and bad input or faults stop cleanly.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use vdfp_gpu::agents::executor;
use vdfp_gpu::algo::vdfp::VdfpAgent;
use vdfp_gpu::config::RunConfig;
use vdfp_gpu::gpu::DeviceChoice;
use vdfp_gpu::nn::graph::Graph;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");

fn tiny(sets: &[&str]) -> RunConfig {
    let text = std::fs::read_to_string(TINY).unwrap();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    RunConfig::load(Some(("tiny.toml", &text)), &sets).unwrap()
}

fn vdfp(args: &[&str], envs: &[(&str, &str)]) -> (bool, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"));
    cmd.args(args);
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run vdfp-gpu");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// What every `train` on the tiny config starts with: the CPU twins, no progress bar.
const TRAIN_TINY: [&str; 6] = ["train", "--config", TINY, "--device", "cpu", "--no-progress"];

/// `vdfp-gpu train` on the tiny config ([`TRAIN_TINY`]) with `args` after.
fn train_tiny(args: &[&str], envs: &[(&str, &str)]) -> (bool, String, String) {
    vdfp(&[&TRAIN_TINY[..], args].concat(), envs)
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vdfp-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn only_run_in(dir: &Path) -> PathBuf {
    let runs: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    runs[0].clone()
}

#[test]
fn cpu_twins_and_fallback_adapter_agree_step_by_step() {
    agree_step_by_step(&[], 200, 1e-3);
}

/// Lavapipe with a hardware GPU's defaults (fused runs of ops, a command
/// buffer per dependency level) against the twins, as above.
#[test]
fn cpu_twins_and_fallback_adapter_with_a_gpus_defaults_agree_step_by_step() {
    agree_step_by_step_on(&[], 100, 1e-3, true);
}

#[test]
fn cpu_twins_and_fallback_adapter_agree_step_by_step_with_the_lstm_representation() {
    // 64 recurrent steps put more rounding into the code than the conv bank's max-pool,
    // so the first steps get the later steps' per-tensor tolerance (the median bound is the same).
    agree_step_by_step(&["vdfp.representation=\"lstm\"", "vdfp.lstm_hidden=12"], 50, 5e-2);
}

/// The CPU executor runs a program's independent ops at the same time; that
/// must give the same bits as running them one by one (the paper's CVAE, the
/// LSTM ablation's long chains, and the overlapped actor update).
#[test]
fn overlapping_independent_ops_gives_the_same_bits_as_program_order() {
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    // The paper's widths and batch on the tiny task, so that no program is
    // small enough to run inline.
    let paper = [
        "vdfp.batch_size=64",
        "vdfp.code_size=100",
        "vdfp.latent_size=50",
        "vdfp.conv_heights=[1, 2, 4, 8, 16, 32, 64]",
        "vdfp.conv_filters=[20, 20, 10, 10, 5, 5, 5]",
    ];
    let widths = [
        "vdfp.encoder_width=400",
        "vdfp.encoder_hidden=200",
        "vdfp.decoder_width=200",
        "vdfp.decoder_hidden=400",
        "vdfp.actor_hidden=[200, 100]",
    ];
    for extra in [
        &[][..],
        &["vdfp.representation=\"lstm\"", "vdfp.lstm_hidden=100"][..],
        &["vdfp.overlap_actor_update=true"][..],
    ] {
        let sets: Vec<&str> = paper.iter().chain(&widths).chain(extra).copied().collect();
        let config = tiny(&sets);
        let run = |overlap_ops: bool| {
            let make = move |g: &Graph| -> vdfp_gpu::Result<Box<dyn Executor>> {
                let mut e = CpuExecutor::new(g);
                e.overlap_ops = overlap_ops;
                Ok(Box::new(e))
            };
            let mut agent = VdfpAgent::new(&config, &make).unwrap();
            let model = agent.model();
            assert!(!model.train_vae.is_small() && !model.train_actor.is_small() && !model.train_return.is_small());
            agent.fill_replay_synthetic(5);
            for step in 1..=5 {
                agent.update_all(step).unwrap();
            }
            agent.parameters().unwrap()
        };
        let (overlapped, in_order) = (run(true), run(false));
        assert_eq!(overlapped.len(), in_order.len());
        for ((name, x), (_, y)) in overlapped.iter().zip(&in_order) {
            assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()), "{extra:?}: {name} differs");
        }
    }
}

/// Ends an episode of `len` made-up steps at `step` (states, actions and rewards of fixed patterns).
fn end_synthetic_episode(agent: &mut VdfpAgent, step: u64, len: usize) {
    use vdfp_gpu::algo::trainer::{Agent, EpisodeData};
    let (s, a) = (agent.model().dims.obs, agent.model().dims.act);
    let states: Vec<f32> = (0..len * s).map(|i| (i as f32 * 0.37).sin()).collect();
    let actions: Vec<f32> = (0..len * a).map(|i| (i as f32 * 0.11).cos()).collect();
    let rewards: Vec<f64> = (0..len).map(|i| (i as f64 * 0.05).sin()).collect();
    agent.episode_end(step, EpisodeData { states: &states, actions: &actions, rewards: &rewards }).unwrap();
}

/// The prefetch (the next step's batch gathered and encoded during this
/// step) gives the same bits as computing each batch in its own step, through
/// episode ends and return-model updates that make a prefetch stale, in both
/// step orders, on the CPU twins and on the fallback adapter.
#[test]
fn prefetching_the_next_batch_gives_the_same_bits_as_not() {
    use vdfp_gpu::algo::trainer::Agent;
    // The interleaved return schedule invalidates the prefetch on its own
    // steps; the episode-end one right after an episode is stored.
    let cases = [
        (DeviceChoice::Cpu, "false", "interleaved", "shared"),
        (DeviceChoice::Cpu, "false", "episode_end", "shared"),
        (DeviceChoice::Cpu, "true", "interleaved", "shared"),
        (DeviceChoice::Cpu, "false", "episode_end", "separate"),
        (DeviceChoice::CpuAdapter, "false", "interleaved", "shared"),
    ];
    for (device, order, schedule, actor_batch) in cases {
        let run = |prefetch: bool| {
            let overlap = format!("vdfp.overlap_actor_update={order}");
            let config = tiny(&[
                &format!("vdfp.prefetch_batch={prefetch}"),
                &overlap,
                &format!("vdfp.return_schedule=\"{schedule}\""),
                &format!("vdfp.actor_batch=\"{actor_batch}\""),
            ]);
            let mut agent = VdfpAgent::new(&config, &|g: &Graph| executor(device, g)).unwrap();
            agent.fill_replay_synthetic(5);
            let start = config.vdfp.pretrain_until;
            for step in start..start + 40 {
                agent.updates(step).unwrap();
                if step % 13 == 12 {
                    // An episode ends: the replay changes under the prefetched batch.
                    end_synthetic_episode(&mut agent, step, 70);
                }
            }
            (agent.parameters().unwrap(), agent.prefetch_hits())
        };
        let ((with, hits), (without, no_hits)) = (run(true), run(false));
        assert_eq!(no_hits, 0);
        // 40 steps, of which the ones after a return update (every 10) or an episode end (every 13) start cold.
        assert!(hits >= 25, "{device:?}: only {hits} steps used a prefetched batch");
        for ((name, x), (_, y)) in with.iter().zip(&without) {
            assert!(
                x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()),
                "{device:?}, overlap {order}, {schedule}, {actor_batch} actor batch: {name} differs with the prefetch"
            );
        }
    }
}

/// Several return-model updates in one program (an episode end's, each
/// batch in an upload slot of its own) train exactly as one program per
/// update, on the twins and on lavapipe: the same parameters bit for bit.
/// Each program rides with the next submit, unless the next one's slot
/// uploads need it done first.
#[test]
fn return_updates_batched_in_one_submit_match_one_submit_each() {
    use vdfp_gpu::algo::trainer::Agent;
    use vdfp_gpu::algo::vdfp_model::RETURN_UPDATES_PER_SUBMIT;
    let indices: Vec<u64> = (0..RETURN_UPDATES_PER_SUBMIT as u64 + 5).map(|i| 7 * i + 3).collect();
    for device in [DeviceChoice::Cpu, DeviceChoice::CpuAdapter] {
        let run = |batched: bool| {
            let config = tiny(&[]);
            let mut agent = VdfpAgent::new(&config, &|g: &Graph| executor(device, g)).unwrap();
            agent.fill_replay_synthetic(5);
            let before = agent.executor().counts();
            if batched {
                agent.train_return_models(&indices).unwrap();
            } else {
                for &i in &indices {
                    agent.train_return_models(&[i]).unwrap();
                }
            }
            let submits = agent.executor().counts().since(&before).submits;
            (agent.parameters().unwrap(), agent.return_updates(), submits)
        };
        let ((batched, n_batched, submits_batched), (single, n_single, submits_single)) = (run(true), run(false));
        assert_eq!((n_batched, n_single), (indices.len() as u64, indices.len() as u64));
        // Batched: the second program's uploads submit the first, and the
        // parameters' readback takes the second. One each: every upload
        // after the first submits the program before it.
        assert_eq!((submits_batched, submits_single), (1, indices.len() as u64 - 1), "{device:?}");
        for ((name, x), (_, y)) in batched.iter().zip(&single) {
            assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()), "{device:?}: {name} differs");
        }
    }
}

/// Both return schedules run one return-model update per `return_every`
/// training steps; the episode-end one runs an episode's share when it is
/// stored, so none has run mid-episode and all have after it.
#[test]
fn the_episode_end_return_schedule_runs_the_interleaved_count_at_episode_ends() {
    use vdfp_gpu::algo::trainer::Agent;
    let run = |schedule: &str, stop_mid_episode: bool| {
        let config = tiny(&[&format!("vdfp.return_schedule=\"{schedule}\"")]);
        let mut agent = VdfpAgent::new(&config, &|g: &Graph| executor(DeviceChoice::Cpu, g)).unwrap();
        agent.fill_replay_synthetic(5);
        let (start, len) = (config.vdfp.pretrain_until, 35u64);
        let before = agent.return_updates();
        let end = start + if stop_mid_episode { 2 * len + 20 } else { 3 * len };
        for step in start..end {
            agent.updates(step).unwrap();
            if (step + 1 - start).is_multiple_of(len) {
                end_synthetic_episode(&mut agent, step + 1, len as usize);
            }
        }
        agent.return_updates() - before
    };
    let v = tiny(&[]).vdfp;
    let multiples = |steps: u64| {
        (v.pretrain_until..v.pretrain_until + steps).filter(|s| s.is_multiple_of(v.return_every)).count() as u64
    };
    assert_eq!(run("interleaved", false), multiples(3 * 35));
    assert_eq!(run("episode_end", false), multiples(3 * 35));
    assert_eq!(run("interleaved", true), multiples(2 * 35 + 20));
    assert_eq!(run("episode_end", true), multiples(2 * 35), "the third episode's share waits for its end");
}

#[test]
fn cpu_twins_and_fallback_adapter_agree_step_by_step_with_the_actor_update_overlapped() {
    agree_step_by_step(&["vdfp.overlap_actor_update=true"], 50, 1e-3);
}

/// The switch changes what the actor trains through: after one update from
/// the same start, the actors differ, and the VAEs (which see the same
/// batch either way) do not.
#[test]
fn overlapping_the_actor_update_uses_the_decoder_from_before_the_vae_step() {
    let (paper, overlapped) =
        (two_updates_with("vdfp.overlap_actor_update=false"), two_updates_with("vdfp.overlap_actor_update=true"));
    assert!(any_bits_differ(&paper, &overlapped, "actor"), "the actor should train through a different decoder");
    assert!(!any_bits_differ(&paper, &overlapped, "vae"), "the VAE's update does not depend on the order");
}

/// The parameters after two updates of every model on the CPU twins from the seed's start, with `set`.
fn two_updates_with(set: &str) -> Vec<(String, Vec<f32>)> {
    let config = tiny(&[set]);
    let mut agent = VdfpAgent::new(&config, &|g: &Graph| executor(DeviceChoice::Cpu, g)).unwrap();
    agent.fill_replay_synthetic(5);
    agent.update_all(1).unwrap();
    agent.update_all(2).unwrap();
    agent.parameters().unwrap()
}

/// Whether any parameter named `prefix.*` has other bits in `a` than in `b` (there must be one).
fn any_bits_differ(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)], prefix: &str) -> bool {
    assert!(a.iter().any(|(name, _)| name.starts_with(prefix)), "no parameter is named {prefix}.*");
    a.iter()
        .zip(b)
        .filter(|((name, _), _)| name.starts_with(prefix))
        .any(|((_, x), (_, y))| x.iter().zip(y).any(|(p, q)| p.to_bits() != q.to_bits()))
}

#[test]
fn cpu_twins_and_fallback_adapter_agree_step_by_step_with_a_separate_actor_batch() {
    agree_step_by_step(&["vdfp.actor_batch=\"separate\""], 50, 1e-3);
}

/// `actor_batch = "separate"` gives the actor states of its own: after two
/// updates from the same start the actors differ and the VAEs (whose batch
/// does not change) are the same bits; and the actor's batch is its own
/// draw, not a copy of the VAE's.
#[test]
fn a_separate_actor_batch_changes_the_actors_states_and_nothing_else() {
    let (shared, separate) =
        (two_updates_with("vdfp.actor_batch=\"shared\""), two_updates_with("vdfp.actor_batch=\"separate\""));
    assert!(any_bits_differ(&shared, &separate, "actor"), "the actor should train on other states");
    assert!(!any_bits_differ(&shared, &separate, "vae"), "the VAE's batch does not depend on the actor's");
    assert!(!any_bits_differ(&shared, &separate, "return"), "nor does the return model's");
}

/// VDFP with `sets` on both executors from the same seed and batches: parameters and losses agree
/// after several steps (each tensor within `early_tol` of its norm up to step 10, 5e-2 after).
fn agree_step_by_step(sets: &[&str], steps: u64, early_tol: f32) {
    agree_step_by_step_on(sets, steps, early_tol, false)
}

/// [`agree_step_by_step`], lavapipe with a hardware GPU's defaults where `gpu_defaults`.
fn agree_step_by_step_on(sets: &[&str], steps: u64, early_tol: f32, gpu_defaults: bool) {
    use vdfp_gpu::algo::trainer::Agent;
    let config = tiny(sets);
    let mut a = VdfpAgent::new(&config, &|g: &Graph| executor(DeviceChoice::Cpu, g)).unwrap();
    let mut b = VdfpAgent::new(&config, &|g: &Graph| executor(DeviceChoice::CpuAdapter, g))
        .expect("the fallback adapter (lavapipe) is needed for this test");
    if gpu_defaults {
        b.executor().set_fusion(true);
        b.executor().set_level_passes(true);
    }
    a.fill_replay_synthetic(5);
    b.fill_replay_synthetic(5);
    let checkpoints = [1u64, 10, 50, 100, 200];
    let mut worst_overall = 0.0f32;
    for step in 1..=steps {
        a.update_all(step).unwrap();
        b.update_all(step).unwrap();
        if checkpoints.contains(&step) {
            let (pa, pb) = (a.parameters().unwrap(), b.parameters().unwrap());
            let mut all = Vec::new();
            for ((name, x), (_, y)) in pa.iter().zip(&pb) {
                // Norm of the difference relative to the tensor's norm: float
                // sums run in different orders on the two sides (and log/cos
                // differ in the last bits); where a gradient is ~0, Adam turns
                // that noise into a full-size step of either sign, so single
                // coordinates may differ by ~lr while the tensor agrees.
                let norm = x.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt().max(1e-6);
                let diff = x.iter().zip(y).map(|(p, q)| ((p - q) as f64).powi(2)).sum::<f64>().sqrt();
                let worst = (diff / norm) as f32;
                let tol = if step <= 10 { early_tol } else { 5e-2 };
                assert!(worst <= tol, "step {step}: {name} differs by {worst:e} of its norm");
                worst_overall = worst_overall.max(worst);
                all.push(worst);
            }
            all.sort_by(f32::total_cmp);
            let median = all[all.len() / 2];
            eprintln!("step {step}: median relative difference {median:e}, largest {:e}", all.last().unwrap());
            assert!(median <= 1e-5, "step {step}: median relative parameter difference {median:e}");
            for ((name, x), (_, y)) in a.losses().unwrap().iter().zip(b.losses().unwrap()) {
                assert!((x - y).abs() <= 1e-3 * (1.0 + x.abs()), "step {step}: loss {name} {x} vs {y}");
            }
        }
    }
    eprintln!("largest relative parameter difference after {steps} steps: {worst_overall:e}");
}

/// `--set`s that turn the tiny config into a tiny DDPG.
const TINY_DDPG: [&str; 10] = [
    "--set",
    "algo=\"ddpg\"",
    "--set",
    "ddpg.random_steps=50",
    "--set",
    "ddpg.batch_size=8",
    "--set",
    "ddpg.actor_hidden=[16, 8]",
    "--set",
    "ddpg.critic_hidden=8",
];

/// `--set`s that turn the tiny config into a tiny TD3.
const TINY_TD3: [&str; 10] = [
    "--set",
    "algo=\"td3\"",
    "--set",
    "td3.random_steps=50",
    "--set",
    "td3.batch_size=8",
    "--set",
    "td3.actor_hidden=[16, 8]",
    "--set",
    "td3.critic_hidden=[16, 8]",
];

/// `--set`s that turn the tiny config into a tiny DDSR.
const TINY_DDSR: [&str; 16] = [
    "--set",
    "algo=\"ddsr\"",
    "--set",
    "ddsr.random_steps=50",
    "--set",
    "ddsr.batch_size=8",
    "--set",
    "ddsr.actor_hidden=[16, 8]",
    "--set",
    "ddsr.representation_hidden=[16]",
    "--set",
    "ddsr.representation_dim=6",
    "--set",
    "ddsr.reconstruction_hidden=[8]",
    "--set",
    "ddsr.sr_hidden=[16, 8]",
];

/// `--set`s that turn the tiny config into a tiny SAC.
const TINY_SAC: [&str; 10] = [
    "--set",
    "algo=\"sac\"",
    "--set",
    "sac.random_steps=50",
    "--set",
    "sac.batch_size=8",
    "--set",
    "sac.actor_hidden=[16, 8]",
    "--set",
    "sac.critic_hidden=[16, 8]",
];

/// `--set`s that turn the tiny config into a tiny PPO (A2C: [`TINY_A2C`]).
const TINY_PPO: [&str; 12] = [
    "--set",
    "algo=\"ppo\"",
    "--set",
    "ppo.batch_size=8",
    "--set",
    "ppo.min_steps_per_update=16",
    "--set",
    "ppo.actor_hidden=[16, 8]",
    "--set",
    "ppo.critic_hidden=[16]",
    "--set",
    "ppo.actor_epochs=3",
];

const TINY_A2C: [&str; 12] = [
    "--set",
    "algo=\"a2c\"",
    "--set",
    "a2c.batch_size=8",
    "--set",
    "a2c.min_steps_per_update=16",
    "--set",
    "a2c.actor_hidden=[16, 8]",
    "--set",
    "a2c.critic_hidden=[16]",
    "--set",
    "a2c.actor_epochs=3",
];

#[test]
fn a_resumed_run_matches_one_that_never_stopped_on_both_executors() {
    let algos = [
        ("vdfp", &[][..]),
        ("ddpg", &TINY_DDPG[..]),
        ("td3", &TINY_TD3[..]),
        ("sac", &TINY_SAC[..]),
        ("ddsr", &TINY_DDSR[..]),
        ("ppo", &TINY_PPO[..]),
        ("a2c", &TINY_A2C[..]),
    ];
    for (algo, extra) in algos {
        for device in ["cpu", "cpu-adapter"] {
            let dir = scratch(&format!("resume-{algo}-{device}"));
            let (straight, stopped) = (dir.join("straight"), dir.join("stopped"));
            let mut args = vec!["train", "--config", TINY, "--device", device, "--no-progress"];
            args.extend_from_slice(extra);
            let set_dir = |d: &Path| format!("run.dir=\"{}\"", d.display());
            let (a1, a2) = (set_dir(&straight), set_dir(&stopped));
            fn with<'a>(args: &[&'a str], d: &'a str) -> Vec<&'a str> {
                let mut v = args.to_vec();
                v.extend_from_slice(&["--set", d]);
                v
            }
            let (ok, _, err) = vdfp(&with(&args, &a1), &[]);
            assert!(ok, "{err}");
            let (ok, out, err) = vdfp(&with(&args, &a2), &[("VDFP_STOP_AFTER_STEP", "170")]);
            assert!(ok, "{err}");
            assert!(out.contains("stopped"), "{out}");
            let run = only_run_in(&stopped);
            let (ok, out, err) =
                vdfp(&["train", "--resume", run.to_str().unwrap(), "--device", device, "--no-progress"], &[]);
            assert!(ok, "{err}");
            assert!(err.contains("resumed at step") && out.contains("finished at step 400"), "{out}\n{err}");
            let a = only_run_in(&straight);
            let (ma, mb) = (common::comparable(&a.join("metrics.csv")), common::comparable(&run.join("metrics.csv")));
            assert!(ma.len() > 10, "too few episodes logged");
            assert!(ma.last().unwrap().split(',').nth(4).is_some_and(|c| !c.is_empty()), "{algo}: losses were logged");
            assert_eq!(ma, mb, "{algo} on {device}: metrics differ after resume");
            assert_eq!(
                common::comparable(&a.join("eval.csv")),
                common::comparable(&run.join("eval.csv")),
                "{algo} on {device}: evaluations differ"
            );
            let (ok, out, err) = vdfp(&["eval", run.to_str().unwrap(), "--episodes", "2", "--device", device], &[]);
            assert!(ok && out.contains("mean return"), "{out}{err}");
        }
    }
}

#[test]
fn checkpoints_record_layer_shapes_and_flat_ones_from_older_binaries_still_resume() {
    let dir = scratch("shapes");
    let (straight, stopped) = (dir.join("straight"), dir.join("stopped"));
    let run_into = |d: &Path, envs: &[(&str, &str)]| {
        let set_dir = format!("run.dir=\"{}\"", d.display());
        let (ok, out, err) = train_tiny(&["--set", &set_dir], envs);
        assert!(ok, "{out}{err}");
    };
    run_into(&straight, &[]);
    run_into(&stopped, &[("VDFP_STOP_AFTER_STEP", "170")]);
    let run = only_run_in(&stopped);
    let model = run.join("checkpoint/model.safetensors");
    let bytes = std::fs::read(&model).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let shape = |name: &str| file.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}")).shape().to_vec();
    // InvertedPendulum: 4 observations + the time feature; tiny.toml's actor is 32-16.
    assert_eq!(shape("actor.hidden0.weight"), [5, 32]);
    assert_eq!(shape("actor.hidden0.weight.adam_v"), [5, 32]);
    assert_eq!(shape("actor.hidden1.weight"), [32, 16]);
    assert_eq!(shape("actor.out.bias"), [1]);
    assert_eq!(shape("vae.encoder.mu.weight"), [24, 8]);
    for (name, view) in file.tensors() {
        assert_eq!(view.shape().iter().product::<usize>() * 4, view.data().len(), "{name}");
    }
    // What binaries before shapes were recorded wrote: every tensor 1-D.
    let flat: Vec<(String, safetensors::tensor::TensorView<'_>)> = file
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let len = view.data().len() / 4;
            (name, safetensors::tensor::TensorView::new(view.dtype(), vec![len], view.data()).unwrap())
        })
        .collect();
    let flat_bytes = safetensors::serialize(flat, &None).unwrap();
    std::fs::write(&model, flat_bytes).unwrap();
    // Those binaries wrote no checksum manifest either, nor the state's
    // `checksummed` mark (such a checkpoint loads unverified).
    std::fs::remove_file(run.join("checkpoint/manifest.json")).unwrap();
    let state_path = run.join("checkpoint/state.json");
    let mut state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    assert_eq!(state.as_object_mut().unwrap().remove("checksummed"), Some(serde_json::Value::Bool(true)));
    std::fs::write(&state_path, serde_json::to_string_pretty(&state).unwrap()).unwrap();
    let (ok, out, err) = vdfp(&["train", "--resume", run.to_str().unwrap(), "--device", "cpu", "--no-progress"], &[]);
    assert!(ok && out.contains("finished at step 400"), "{out}{err}");
    let a = only_run_in(&straight);
    assert_eq!(
        common::comparable(&a.join("metrics.csv")),
        common::comparable(&run.join("metrics.csv")),
        "a flat checkpoint resumed differently"
    );
}

#[test]
fn a_nan_loss_stops_the_run_naming_the_loss_and_keeps_the_last_checkpoint() {
    let cases: [(&str, &[&str], &str); 4] = [
        ("vdfp", &[][..], "vdfp.lr_return=1e30"),
        ("sac", &TINY_SAC[..], "sac.lr_critic=1e30"),
        ("ddsr", &TINY_DDSR[..], "ddsr.lr_sr=1e30"),
        ("ppo", &TINY_PPO[..], "ppo.lr_critic=1e30"),
    ];
    for (algo, extra, blow_up) in cases {
        let dir = scratch(&format!("nan-{algo}"));
        let set_dir = format!("run.dir=\"{}\"", dir.display());
        let mut args = vec!["--set", &set_dir, "--set", "run.checkpoint_every=10", "--set", "run.log_every=10"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--set", blow_up]);
        let (ok, _, err) = train_tiny(&args, &[]);
        assert!(!ok, "{algo}: the run went on");
        // Either a loss read-back or the next action sees the divergence first.
        assert!(
            (err.contains("loss losses/") || err.contains("the policy's action became")) && err.contains("at step"),
            "{algo}: {err}"
        );
        let run = only_run_in(&dir);
        let state: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap()).unwrap();
        let at = state["step"].as_u64().unwrap();
        assert!(at > 0 && at < 400, "{algo}: checkpoint kept from step {at}");
    }
}

#[test]
fn resume_refuses_folders_that_are_not_runs_or_whose_config_changed() {
    let dir = scratch("refuse");
    let (ok, _, err) = vdfp(&["train", "--resume", dir.to_str().unwrap(), "--device", "cpu"], &[]);
    assert!(!ok && err.contains("not a run folder"), "{err}");

    let (ok, _, err) =
        train_tiny(&["--set", &format!("run.dir=\"{}\"", dir.display()), "--set", "total_steps=120"], &[]);
    assert!(ok, "{err}");
    let run = only_run_in(&dir);
    let (ok, _, err) =
        vdfp(&["train", "--resume", run.to_str().unwrap(), "--set", "vdfp.lr_vae=1", "--device", "cpu"], &[]);
    assert!(!ok && err.contains("only --set total_steps"), "{err}");
    let config = run.join("config.toml");
    let text = std::fs::read_to_string(&config).unwrap().replace("kl_weight = 1000.0", "kl_weight = 10.0");
    std::fs::write(&config, text).unwrap();
    let (ok, _, err) = vdfp(&["train", "--resume", run.to_str().unwrap(), "--device", "cpu"], &[]);
    assert!(!ok && err.contains("differs") && err.contains("vdfp.kl_weight: 1000.0 -> 10.0"), "{err}");
    assert_eq!(
        err.lines().filter(|l| l.starts_with("  ") && l.contains(" -> ")).count(),
        1,
        "only the changed key is named: {err}"
    );
}

/// The refusal names each changed key with both values, nested keys dotted,
/// and a key the checkpoint's older binary did not have as "(not set)".
#[test]
fn config_differences_name_changed_added_and_removed_keys() {
    use vdfp_gpu::config::toml_differences;
    let old = "seed = 1\n[vdfp]\nkl_weight = 1000.0\nwindow = 64\ngone = true\n";
    let new = "seed = 1\n[vdfp]\nkl_weight = 10.0\nwindow = 64\nactor_batch = \"shared\"\n";
    assert_eq!(
        toml_differences(old, new),
        ["vdfp.actor_batch: (not set) -> \"shared\"", "vdfp.gone: true -> (not set)", "vdfp.kl_weight: 1000.0 -> 10.0"]
    );
    assert!(toml_differences(new, new).is_empty());
}

/// A key the checkpoint's binary did not have yet counts at its default,
/// which is what that binary did: such a checkpoint resumes unless the key
/// is now set to something else.
#[test]
fn a_key_newer_than_the_checkpoint_counts_at_its_default() {
    use vdfp_gpu::algo::trainer::{config_matches_checkpoint, model_config};
    use vdfp_gpu::config::RunConfig;
    let without = |text: String, key: &str| text.lines().filter(|l| !l.starts_with(key)).collect::<Vec<_>>().join("\n");
    let standard = RunConfig::load(None, &[]).unwrap();
    let recorded = without(model_config(&standard), "preset =");
    assert!(config_matches_checkpoint(&recorded, &standard));
    let actor_first = RunConfig::load(None, &["algo=ddpg".into(), "ddpg.update_order=actor_first".into()]).unwrap();
    let recorded = without(model_config(&actor_first), "update_order =");
    assert!(!config_matches_checkpoint(&recorded, &actor_first), "the key's default is not what this run sets");
    assert!(config_matches_checkpoint(&model_config(&actor_first), &actor_first));
}

/// DDPG's two switches from the authors' code: targets from their own random
/// weights, and the actor trained before the critic.
#[test]
fn ddpg_targets_can_start_independent_and_the_actor_can_train_first() {
    use vdfp_gpu::algo::transitions::OffPolicyModel;
    let build = |sets: &[&str]| {
        let mut all = vec!["algo=ddpg".to_string()];
        all.extend(sets.iter().map(|s| s.to_string()));
        let config = RunConfig::load(None, &all).unwrap();
        vdfp_gpu::algo::ddpg::DdpgModel::build(17, 6, &config.ddpg, 1).unwrap()
    };
    let names = |m: &vdfp_gpu::algo::ddpg::DdpgModel| m.update_programs(0).iter().map(|p| p.name).collect::<Vec<_>>();
    assert_eq!(names(&build(&[])), ["train_critic", "train_actor", "update_targets"]);
    assert_eq!(names(&build(&["ddpg.update_order=actor_first"])), ["train_actor", "train_critic", "update_targets"]);
    assert!(build(&[]).targets_start_as_copies());
    assert!(!build(&["ddpg.target_init=independent"]).targets_start_as_copies());
    // In a run: the target actor's first weights equal the online actor's only when copied.
    for (init, equal) in [("copy", true), ("independent", false)] {
        let dir = scratch(&format!("ddpg-targets-{init}"));
        let set_dir = format!("run.dir=\"{}\"", dir.display());
        let target_init = format!("ddpg.target_init={init}");
        let mut args = vec!["--set", "total_steps=1", "--set", &target_init, "--set", &set_dir];
        args.extend_from_slice(&TINY_DDPG[..]);
        let (ok, _, err) = train_tiny(&args, &[]);
        assert!(ok, "{err}");
        let bytes = std::fs::read(only_run_in(&dir).join("checkpoint/model.safetensors")).unwrap();
        let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let data = |name: &str| file.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}")).data().to_vec();
        assert_eq!(data("actor.hidden0.weight") == data("actor_target.hidden0.weight"), equal, "{init}");
    }
}

#[test]
fn resume_refuses_a_checkpoint_written_by_another_algorithm() {
    let dir = scratch("other-algo");
    let mut runs = Vec::new();
    for (name, extra) in [("ddpg", &TINY_DDPG[..]), ("sac", &TINY_SAC[..])] {
        let sub = dir.join(name);
        let set_dir = format!("run.dir=\"{}\"", sub.display());
        let mut args = vec!["--set", "total_steps=120"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--set", &set_dir]);
        let (ok, _, err) = train_tiny(&args, &[]);
        assert!(ok, "{err}");
        runs.push(only_run_in(&sub));
    }
    // The SAC checkpoint moved into the DDPG run.
    std::fs::remove_dir_all(runs[0].join("checkpoint")).unwrap();
    assert!(
        Command::new("cp")
            .args(["-r", runs[1].join("checkpoint").to_str().unwrap(), runs[0].to_str().unwrap()])
            .status()
            .unwrap()
            .success()
    );
    let (ok, _, err) =
        vdfp(&["train", "--resume", runs[0].to_str().unwrap(), "--device", "cpu", "--set", "total_steps=200"], &[]);
    assert!(!ok && err.contains("written by algorithm \"sac\"") && err.contains("\"ddpg\""), "{err}");
    let (ok, _, err) = vdfp(&["train", "--resume", runs[1].to_str().unwrap(), "--algo", "td3", "--device", "cpu"], &[]);
    assert!(!ok, "{err}");
}

#[test]
fn every_vdfp_ablation_trains_on_the_tiny_config() {
    for variant in vdfp_gpu::sweep::suite::ABLATIONS.iter().map(|(_, sets)| *sets) {
        let dir = scratch(&format!("ablation-{}", variant.join("-").replace(['"', '.', '='], "_")));
        let set_dir = format!("run.dir=\"{}\"", dir.display());
        let mut args = vec![
            "--set",
            &set_dir,
            "--set",
            "total_steps=250",
            "--set",
            "vdfp.lstm_hidden=12",
            "--set",
            "vdfp.predictor_hidden=[16]",
        ];
        for s in variant {
            args.extend_from_slice(&["--set", s]);
        }
        let (ok, _, err) = train_tiny(&args, &[]);
        assert!(ok, "{variant:?}: {err}");
        let rows = common::comparable(&only_run_in(&dir).join("metrics.csv"));
        let last = rows.last().unwrap();
        let actor_loss = last.split(',').nth(8).unwrap();
        assert!(actor_loss.parse::<f64>().is_ok_and(f64::is_finite), "{variant:?}: the actor trained: {last}");
    }
}

#[test]
fn an_unwritable_runs_folder_is_a_clear_error() {
    let (ok, _, err) =
        vdfp(&["train", "--config", TINY, "--device", "cpu", "--set", "run.dir=\"/proc/vdfp-runs\""], &[]);
    assert!(!ok && err.contains("/proc/vdfp-runs"), "{err}");
}

#[test]
fn ctrl_c_flushes_metrics_writes_a_checkpoint_and_exits_cleanly() {
    let dir = scratch("ctrlc");
    let child = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(TRAIN_TINY)
        .args([
            "--set",
            &format!("run.dir=\"{}\"", dir.display()),
            "--set",
            "total_steps=1000000",
            "--set",
            "run.checkpoint_every=0",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until it is training (the metrics file has rows), then interrupt.
    let start = std::time::Instant::now();
    loop {
        let rows = std::fs::read_dir(&dir)
            .ok()
            .and_then(|mut d| d.next())
            .and_then(|e| std::fs::read_to_string(e.ok()?.path().join("metrics.csv")).ok())
            .map_or(0, |t| t.lines().count());
        if rows > 3 || start.elapsed().as_secs() > 60 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("stopped (checkpoint written)"), "{stdout}");
    let run = only_run_in(&dir);
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap()).unwrap();
    let step = state["step"].as_u64().unwrap();
    let last_row = std::fs::read_to_string(run.join("metrics.csv")).unwrap().lines().last().unwrap().to_string();
    assert_eq!(
        last_row.split(',').next().unwrap(),
        step.to_string(),
        "the checkpoint is at the last logged episode end"
    );
}

/// A tiny tmpfs, unmounted when dropped (needs root, as CI and scripts/test.sh run).
struct SmallDisk(PathBuf);

impl SmallDisk {
    fn mount(name: &str, bytes: usize) -> Self {
        let dir = scratch(name);
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs", dir.to_str().unwrap()])
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        assert!(
            ok,
            "mounting a small tmpfs at {} failed: this test needs root (it simulates a full disk)",
            dir.display()
        );
        SmallDisk(dir)
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_a_clear_error_and_the_checkpoint_survives() {
    let disk = SmallDisk::mount("full", 4 << 20);
    let (ok, _, err) =
        train_tiny(&["--set", &format!("run.dir=\"{}\"", disk.0.display()), "--set", "total_steps=150"], &[]);
    assert!(ok, "{err}");
    let run = only_run_in(&disk.0);
    let before = std::fs::read(run.join("checkpoint/state.json")).unwrap();
    // Fill the disk.
    let filler = disk.0.join("filler");
    let _ = Command::new("dd")
        .args(["if=/dev/zero", &format!("of={}", filler.display()), "bs=64k"])
        .stderr(std::process::Stdio::null())
        .status();
    let (ok, _, err) = vdfp(
        &["train", "--resume", run.to_str().unwrap(), "--set", "total_steps=400", "--device", "cpu", "--no-progress"],
        &[],
    );
    assert!(!ok, "training went on with a full disk");
    assert!(err.contains("No space left on device") && err.contains(&run.display().to_string()), "{err}");
    assert_eq!(std::fs::read(run.join("checkpoint/state.json")).unwrap(), before, "the checkpoint is untouched");
}

/// The tiny config with `extra`'s `--set`s applied.
fn tiny_from(extra: &[&str]) -> RunConfig {
    let mut sets: Vec<&str> = extra.iter().skip(1).step_by(2).copied().collect();
    sets.push("total_steps=400");
    tiny(&sets)
}

/// The same algorithm on the CPU twins and on the fallback adapter.
fn agent_pair(extra: &[&str]) -> (Box<dyn vdfp_gpu::algo::trainer::Agent>, Box<dyn vdfp_gpu::algo::trainer::Agent>) {
    let config = tiny_from(extra);
    let make = |device| vdfp_gpu::agents::agent(&config, device).unwrap();
    (make(DeviceChoice::Cpu), make(DeviceChoice::CpuAdapter))
}

/// Greedy and sampled actions and every metric agree between two agents.
fn assert_agents_agree(
    algo: &str,
    step: u64,
    a: &mut dyn vdfp_gpu::algo::trainer::Agent,
    b: &mut dyn vdfp_gpu::algo::trainer::Agent,
    obs: &[f32],
) {
    let (pa, pb) = (a.policy(obs).unwrap(), b.policy(obs).unwrap());
    assert!((pa[0] - pb[0]).abs() < 1e-4, "{algo} step {step}: actions {pa:?} vs {pb:?}");
    let (sa, sb) = (a.sample_action(obs, step).unwrap(), b.sample_action(obs, step).unwrap());
    assert!((sa[0] - sb[0]).abs() < 1e-4, "{algo} step {step}: sampled actions {sa:?} vs {sb:?}");
    let (ma, mb) = (a.read_metrics(step).unwrap(), b.read_metrics(step).unwrap());
    let known =
        |m: &vdfp_gpu::algo::trainer::MetricsRecord| m.iter().map(|(s, v)| (s.name, v.is_some())).collect::<Vec<_>>();
    assert_eq!(known(&ma), known(&mb));
    for ((_, x), (_, y)) in ma.iter().zip(mb.iter()) {
        if let (Some(x), Some(y)) = (x, y) {
            assert!((x - y).abs() <= 1e-3 * (1.0 + x.abs()), "{algo} step {step}: metrics {ma:?} vs {mb:?}");
        }
    }
}

#[test]
fn off_policy_baselines_on_cpu_twins_and_fallback_adapter_agree_step_by_step() {
    for (algo, extra) in
        [("ddpg", &TINY_DDPG[..]), ("td3", &TINY_TD3[..]), ("sac", &TINY_SAC[..]), ("ddsr", &TINY_DDSR[..])]
    {
        let (mut a, mut b) = agent_pair(extra);
        // DDPG sees the time feature (a fifth input).
        let mut obs: Vec<f32> = vec![0.01, -0.02, 0.03, 0.1];
        if algo == "ddpg" {
            obs.push(0.05);
        }
        for i in 0..300u64 {
            let s: Vec<f32> = obs.iter().map(|x| x * (1.0 + (i % 7) as f32)).collect();
            let act = [((i as f32) * 0.37).sin()];
            let s2: Vec<f32> = s.iter().map(|x| x + 0.01).collect();
            for agent in [&mut a, &mut b] {
                agent.observe(&s, &act, 1.0, &s2, i % 50 == 49).unwrap();
            }
        }
        for step in 100..200u64 {
            a.updates(step).unwrap();
            b.updates(step).unwrap();
            if step % 25 == 0 || step == 199 {
                assert_agents_agree(algo, step, a.as_mut(), b.as_mut(), &obs);
            }
        }
    }
}

#[test]
fn ppo_and_a2c_on_cpu_twins_and_fallback_adapter_agree_update_by_update() {
    use vdfp_gpu::algo::trainer::EpisodeData;
    for (algo, extra) in [("ppo", &TINY_PPO[..]), ("a2c", &TINY_A2C[..])] {
        let (mut a, mut b) = agent_pair(extra);
        let obs: Vec<f32> = vec![0.01, -0.02, 0.03, 0.1];
        let empty = || EpisodeData { states: &[], actions: &[], rewards: &[] };
        for i in 0..300u64 {
            let s: Vec<f32> = obs.iter().map(|x| x * (1.0 + (i % 7) as f32)).collect();
            let act = [((i as f32) * 0.37).sin() * 1.5];
            let s2: Vec<f32> = s.iter().map(|x| x + 0.01).collect();
            let reward = 1.0 - 0.1 * (i % 5) as f64;
            for agent in [&mut a, &mut b] {
                agent.observe(&s, &act, reward, &s2, i % 50 == 49 && i % 100 != 99).unwrap();
            }
            if i % 25 == 24 {
                // Episodes of 25 steps, alternately terminated and timed out; an update every 2.
                a.episode_end(i + 1, empty()).unwrap();
                b.episode_end(i + 1, empty()).unwrap();
                assert_agents_agree(algo, i, a.as_mut(), b.as_mut(), &obs);
            }
        }
        let m = a.read_metrics(300).unwrap();
        assert!(m.get("losses/actor").is_some() && m.get("losses/value").is_some(), "{algo} updated: {m:?}");
    }
}

#[test]
fn gae_matches_a_hand_computation() {
    use vdfp_gpu::algo::ppo::gae;
    // Two episodes: a termination after 2 steps, then a time-out after 1 (bootstrapped from V(s')).
    let (rewards, values, next_values) = ([1.0f32, 2.0, 3.0], [0.5f32, 1.0, 2.0], [1.0f32, 9.0, 4.0]);
    let (terminated, ends) = ([0.0f32, 1.0, 0.0], [0.0f32, 1.0, 1.0]);
    let (g, l) = (0.9, 0.5);
    let (adv, ret) = gae(&rewards, &values, &next_values, &terminated, &ends, g, l);
    let d2 = 3.0 + g * 4.0 - 2.0;
    let d1 = 2.0 - 1.0;
    let d0 = 1.0 + g * 1.0 - 0.5;
    let want = [d0 + g * l * d1, d1, d2];
    for i in 0..3 {
        assert!((adv[i] - want[i]).abs() < 1e-9, "{adv:?} vs {want:?}");
        assert!((ret[i] - (want[i] + values[i] as f64)).abs() < 1e-6);
    }
}

#[test]
fn ddpg_actor_update_raises_q_on_its_batch() {
    use vdfp_gpu::algo::trainer::Agent;
    // A critic that barely moves, so the actor's own effect shows.
    let config = tiny(&[
        "algo=\"ddpg\"",
        "ddpg.random_steps=0",
        "ddpg.batch_size=32",
        "ddpg.lr_critic=1e-9",
        "ddpg.tau=1e-9",
        "ddpg.lr_actor=1e-2",
    ]);
    let mut a = vdfp_gpu::algo::ddpg::DdpgAgent::new(&config, &|g: &Graph| executor(DeviceChoice::Cpu, g)).unwrap();
    for i in 0..200u64 {
        // InvertedPendulum's 4 observations and the time feature.
        let s: Vec<f32> = (0..5).map(|k| (((i * 7 + k) % 11) as f32 - 5.0) * 0.1).collect();
        let act = [((i as f32) * 0.37).sin()];
        a.observe(&s, &act, 1.0, &s, false).unwrap();
    }
    let mut losses = Vec::new();
    for _ in 0..20 {
        a.updates(7).unwrap(); // the same batch each time
        losses.push(a.read_metrics(7).unwrap().get("losses/actor").unwrap());
    }
    assert!(losses.last().unwrap() < &(losses[0] - 1e-4), "actor loss -mean Q did not fall: {losses:?}");
}

/// During pre-training an episode's return-model updates are the multiples
/// of `pretrain_return_every` among its steps, as the authors count them: a
/// 15-step episode over steps 46..=60 crosses 50 and 60 (two updates), where
/// 15 / 10 would give one.
#[test]
fn pretraining_counts_the_multiples_of_ten_an_episode_crosses() {
    let config = tiny(&[]);
    let v = &config.vdfp;
    assert_eq!((v.collect_steps, v.pretrain_until, v.pretrain_return_every), (50, 150, 10), "tiny.toml's schedule");
    let mut agent = VdfpAgent::new(&config, &|g: &Graph| executor(DeviceChoice::Cpu, g)).unwrap();
    agent.fill_replay_synthetic(5);
    for (end, len, want) in [(60u64, 15usize, 2u64), (75, 15, 1), (79, 4, 0), (100, 21, 3)] {
        let before = agent.return_updates();
        end_synthetic_episode(&mut agent, end, len);
        assert_eq!(agent.return_updates() - before, want, "an episode of {len} steps ending at step {end}");
    }
}

/// The run folders of a seed group, by seed (from its `seeds.json`).
fn group_runs(group: &Path) -> Vec<(u64, PathBuf)> {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(group.join("seeds.json")).unwrap()).unwrap();
    let seeds = json["seeds"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap());
    seeds.zip(json["runs"].as_array().unwrap().iter().map(|r| group.join(r.as_str().unwrap()))).collect()
}

/// Whether two runs logged, evaluated and checkpointed the same bits.
fn assert_same_run(a: &Path, b: &Path, what: &str) {
    assert_eq!(
        common::comparable(&a.join("metrics.csv")),
        common::comparable(&b.join("metrics.csv")),
        "{what}: metrics"
    );
    assert_eq!(common::comparable(&a.join("eval.csv")), common::comparable(&b.join("eval.csv")), "{what}: evaluations");
    let model = |run: &Path| std::fs::read(run.join("checkpoint/model.safetensors")).unwrap();
    assert!(model(a) == model(b), "{what}: checkpoints differ");
}

/// `train --seeds 1,2,3` trains three runs in one process, each in its own
/// folder with its own seed and bit for bit what training that seed alone
/// gives, on the CPU twins and on lavapipe, through pre-training and
/// episode ends; stopped and resumed as a group, the same again.
#[test]
fn a_seed_group_trains_each_seed_as_it_trains_alone_and_resumes_as_one() {
    // Every algorithm on both executors.
    let cases = [
        ("vdfp", &[][..], "cpu"),
        ("vdfp", &[][..], "cpu-adapter"),
        ("ddpg", &TINY_DDPG[..], "cpu"),
        // Every baseline in one set of dispatches too.
        ("ddpg", &TINY_DDPG[..], "cpu-adapter"),
        ("td3", &TINY_TD3[..], "cpu-adapter"),
        ("sac", &TINY_SAC[..], "cpu-adapter"),
        ("ddsr", &TINY_DDSR[..], "cpu-adapter"),
        ("ppo", &TINY_PPO[..], "cpu-adapter"),
        ("a2c", &TINY_A2C[..], "cpu-adapter"),
        ("td3", &TINY_TD3[..], "cpu"),
        ("sac", &TINY_SAC[..], "cpu"),
        ("ddsr", &TINY_DDSR[..], "cpu"),
        ("ppo", &TINY_PPO[..], "cpu"),
        ("a2c", &TINY_A2C[..], "cpu"),
    ];
    for (algo, extra, device) in cases {
        let dir = scratch(&format!("seeds-{algo}-{device}"));
        let args = |d: &Path| {
            let mut a = vec![
                "train".to_string(),
                "--config".into(),
                TINY.into(),
                "--device".into(),
                device.into(),
                "--no-progress".into(),
                "--set".into(),
                format!("run.dir=\"{}\"", d.display()),
            ];
            a.extend(extra.iter().map(|s| s.to_string()));
            a
        };
        let run = |extra: &[&str], d: &Path, envs: &[(&str, &str)]| {
            let mut a = args(d);
            a.extend(extra.iter().map(|s| s.to_string()));
            let a: Vec<&str> = a.iter().map(String::as_str).collect();
            vdfp(&a, envs)
        };
        let (ok, out, err) = run(&["--seeds", "1-3"], &dir.join("group"), &[]);
        assert!(ok, "{err}");
        assert_eq!(out.matches("finished at step 400").count(), 3, "{out}");
        let group = only_run_in(&dir.join("group"));
        let members = group_runs(&group);
        assert_eq!(members.iter().map(|m| m.0).collect::<Vec<_>>(), vec![1, 2, 3]);
        for (seed, member) in &members {
            let config = std::fs::read_to_string(member.join("config.toml")).unwrap();
            assert!(config.lines().any(|l| l == format!("seed = {seed}")), "seed {seed}'s config:\n{config}");
            let alone = dir.join(format!("alone{seed}"));
            let (ok, _, err) = run(&["--set", &format!("seed={seed}")], &alone, &[]);
            assert!(ok, "{err}");
            assert_same_run(
                &only_run_in(&alone),
                member,
                &format!("{algo} seed {seed} on {device}, in a group and alone"),
            );
        }
        // Stopped at step 170 (each seed checkpoints at its episode's end), then resumed together.
        let (ok, out, err) = run(&["--seeds", "1-3"], &dir.join("stopped"), &[("VDFP_STOP_AFTER_STEP", "170")]);
        assert!(ok, "{err}");
        assert_eq!(out.matches("stopped (checkpoint written)").count(), 3, "{out}");
        let stopped = only_run_in(&dir.join("stopped"));
        let (ok, out, err) = vdfp(&["train", "--resume", stopped.to_str().unwrap(), "--device", device], &[]);
        assert!(ok, "{err}");
        assert_eq!(out.matches("finished at step 400").count(), 3, "{out}");
        for ((seed, resumed), (_, straight)) in group_runs(&stopped).iter().zip(&members) {
            assert_same_run(straight, resumed, &format!("{algo} seed {seed} on {device}, resumed"));
        }
    }
}

/// A seed that cannot go on stops alone, with its message: the group's
/// other seeds run to their end, and the command fails naming the seed.
#[test]
fn a_failing_seed_stops_alone_and_the_others_finish() {
    // On lavapipe the seeds share one set of dispatches, which the failed seed leaves.
    for device in ["cpu", "cpu-adapter"] {
        let dir = scratch(&format!("seeds-failing-{device}"));
        let set_dir = format!("run.dir=\"{}\"", dir.display());
        let args =
            ["train", "--config", TINY, "--device", device, "--no-progress", "--set", &set_dir, "--seeds", "1,2"];
        let (ok, _, err) = vdfp(&args, &[("VDFP_STOP_AFTER_STEP", "170")]);
        assert!(ok, "{err}");
        let group = only_run_in(&dir);
        let members = group_runs(&group);
        // Seed 2's checkpoint is damaged.
        let state = members[1].1.join("checkpoint/state.json");
        std::fs::write(&state, "{ not json").unwrap();
        let (ok, out, err) = vdfp(&["train", "--resume", group.to_str().unwrap(), "--device", device], &[]);
        assert!(!ok, "a damaged seed fails the command: {out}");
        assert!(err.contains("1 of 2 seeds failed") && err.contains("seed 2:"), "{device}: {err}");
        assert!(out.contains("finished at step 400") && out.contains(members[0].1.to_str().unwrap()), "{out}");
    }
    let dir = scratch("seeds-failing");
    let set_dir = format!("run.dir=\"{}\"", dir.display());
    let base = ["--set", &set_dir, "--seeds", "1,2"];
    // Bad seed lists are refused before anything is made.
    for bad in ["3-1", "1,1", "x"] {
        let mut args = base.to_vec();
        *args.last_mut().unwrap() = bad;
        let (ok, _, err) = train_tiny(&args, &[]);
        assert!(!ok && err.contains("--seeds"), "{bad}: {err}");
    }
}

/// On a wgpu adapter, seeds whose copies of the largest tensor exceed what
/// the adapter binds in one dispatch are refused before any folder is
/// made, naming the seeds and the limit.
#[test]
fn seeds_beyond_the_adapters_binding_limit_are_refused() {
    let dir = scratch("seeds-binding-limit");
    let set_dir = format!("run.dir=\"{}\"", dir.display());
    let args = [
        "train",
        "--config",
        TINY,
        "--device",
        "cpu-adapter",
        "--set",
        &set_dir,
        "--set",
        "vdfp.replay_windows=400000",
        "--seeds",
        "1-64",
    ];
    let (ok, _, err) = vdfp(&args, &[]);
    assert!(!ok && err.contains("64 seeds of the vdfp model in one set of dispatches need"), "{err}");
    assert!(err.contains("more than the adapter binds") && err.contains("train fewer seeds"), "{err}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "no folder is made");
}

/// `seeds = [...]` in a config trains a group as `--seeds` does; each
/// seed's own `config.toml` holds its seed and no list.
#[test]
fn seeds_in_a_config_train_a_group() {
    let dir = scratch("seeds-config");
    let set_dir = format!("run.dir=\"{}\"", dir.display());
    let (ok, out, err) = train_tiny(&["--set", &set_dir, "--set", "seeds=[4, 2]"], &[]);
    assert!(ok, "{err}");
    assert_eq!(out.matches("finished at step 400").count(), 2, "{out}");
    let members = group_runs(&only_run_in(&dir));
    assert_eq!(members.iter().map(|m| m.0).collect::<Vec<_>>(), vec![4, 2]);
    for (seed, run) in members {
        let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
        assert!(config.contains(&format!("seed = {seed}\n")) && !config.contains("seeds = "), "{config}");
    }
    let (ok, _, err) = vdfp(&["train", "--config", TINY, "--set", "seeds=[1, 1]", "--print-config"], &[]);
    assert!(!ok && err.contains("seeds: seed 1 is given twice"), "{err}");
}

/// Seeds that fit the host's memory one by one but not together are
/// refused before anything is made, naming the seeds, the bytes and the
/// limit; a group that fits says what each seed takes.
#[test]
fn a_seed_group_larger_than_memory_is_refused_naming_the_seeds() {
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap();
    let kib: u64 = meminfo
        .lines()
        .find(|l| l.starts_with("MemAvailable:"))
        .unwrap()
        .split_whitespace()
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    // VDFP's replay ring lives with its tensors: about 0.4 of the memory per
    // seed at 24 bytes per stored step (InvertedPendulum: 5 observations with
    // the time feature, 1 action), 1.25 ring steps per stored window.
    let windows = (kib * 1024) as f64 * 0.4 / 24.0 / 1.25;
    let dir = scratch("seeds-memory");
    let set_dir = format!("run.dir=\"{}\"", dir.display());
    let replay = format!("vdfp.replay_windows={}", windows as u64);
    let args = ["train", "--config", TINY, "--device", "cpu", "--set", &set_dir, "--set", &replay, "--seeds", "1-3"];
    let (ok, _, err) = vdfp(&args, &[]);
    assert!(!ok && err.contains("3 seeds of the vdfp model need") && err.contains("train fewer seeds"), "{err}");
    assert_eq!(std::fs::read_dir(&dir).map(|d| d.count()).unwrap_or(0), 0, "nothing was made");
    let (ok, _, err) = vdfp(&["train", "--config", TINY, "--device", "cpu", "--set", &set_dir, "--seeds", "1,2"], &[]);
    assert!(ok && err.contains("per seed") && err.contains("for 2 seeds"), "{err}");
}

/// With the metrics read at every step, the rows right after a resume show
/// whether the losses that only some steps update (VDFP's return model,
/// at episode ends) survived the checkpoint: they log what a run that never
/// stopped logs, not a fresh executor's zeros.
#[test]
fn a_resumed_run_logs_its_sparsely_updated_losses_as_before() {
    let dir = scratch("resume-sparse-losses");
    let run = |sub: &str, envs: &[(&str, &str)]| {
        let set_dir = format!("run.dir=\"{}\"", dir.join(sub).display());
        let (ok, _, err) = train_tiny(&["--set", "run.log_every=1", "--set", &set_dir], envs);
        assert!(ok, "{err}");
        only_run_in(&dir.join(sub))
    };
    let straight = run("straight", &[]);
    let stopped = run("stopped", &[("VDFP_STOP_AFTER_STEP", "200")]);
    let (ok, _, err) = vdfp(&["train", "--resume", stopped.to_str().unwrap(), "--device", "cpu", "--no-progress"], &[]);
    assert!(ok, "{err}");
    assert_eq!(common::comparable(&straight.join("metrics.csv")), common::comparable(&stopped.join("metrics.csv")));
}

#[test]
fn a_run_ends_at_the_first_evaluation_that_reaches_stop_at_return_and_counts_as_finished() {
    // InvertedPendulum pays 1 per step survived: every evaluation reaches a
    // return of 1, and none reaches 1e9.
    let read_state = |run: &Path| vdfp_gpu::run::checkpoint::load_state(run).unwrap();
    let eval_steps = |run: &Path| -> Vec<u64> {
        vdfp_gpu::report::read_evaluations(&run.join("eval.csv")).unwrap().iter().map(|&(step, _)| step).collect()
    };
    let dir = scratch("stop-at-return");
    let set_dir = format!("run.dir=\"{}\"", dir.display());
    let sets = ["--set", &set_dir, "--set", "run.eval_every=100", "--set", "run.stop_at_return=1"];
    let (ok, out, err) = train_tiny(&sets, &[]);
    assert!(ok, "{err}");
    assert!(out.contains("finished (an evaluation reached run.stop_at_return) at step 100"), "{out}");
    let run = only_run_in(&dir);
    let state = read_state(&run);
    assert_eq!((state.step, state.reached_stop_return), (100, true));
    assert_eq!(eval_steps(&run), [100]);
    // A resume trains no further: the run is finished.
    let (ok, out, err) = vdfp(&["train", "--resume", run.to_str().unwrap(), "--device", "cpu", "--no-progress"], &[]);
    assert!(ok && out.contains("at step 100"), "{out}{err}");
    assert_eq!((read_state(&run).step, eval_steps(&run).len()), (100, 1));

    // A return no evaluation reaches trains to total_steps.
    let dir = scratch("stop-at-return-unreached");
    let set_dir = format!("run.dir=\"{}\"", dir.display());
    let (ok, out, err) =
        train_tiny(&["--set", &set_dir, "--set", "run.eval_every=100", "--set", "run.stop_at_return=1e9"], &[]);
    assert!(ok && out.contains("finished at step 400"), "{out}{err}");
    let run = only_run_in(&dir);
    let state = read_state(&run);
    assert_eq!((state.step, state.reached_stop_return), (400, false));
    assert_eq!(eval_steps(&run), [100, 200, 300, 400]);

    // Without evaluations there is nothing to watch.
    let (ok, _, err) = train_tiny(&["--set", "run.eval_every=0", "--set", "run.stop_at_return=1"], &[]);
    assert!(!ok && err.contains("run.stop_at_return needs evaluations"), "{err}");
}

#[test]
fn a_seed_that_reaches_its_stop_return_leaves_the_seed_batch_and_the_others_train_on_unchanged() {
    // On the tiny config at step 100, seed 2 evaluates at 9.5 and seed 1 at
    // 5.5: with a stop return of 8, seed 2 ends there and seed 1 goes on (to
    // 25.5 at step 200), in one seed batch on the fallback adapter.
    let on_adapter = |dir: &Path, seeds: &[&str]| {
        let set_dir = format!("run.dir=\"{}\"", dir.display());
        let sets = ["--set", &set_dir, "--set", "run.eval_every=100", "--set", "run.stop_at_return=8"];
        vdfp(&[&TRAIN_TINY[..3], &["--device", "cpu-adapter", "--no-progress"], seeds, &sets].concat(), &[])
    };
    let (group, alone) = (scratch("stop-in-batch"), scratch("stop-alone"));
    let (ok, out, err) = on_adapter(&group, &["--seeds", "1,2"]);
    assert!(ok, "{err}");
    let stopped = "finished (an evaluation reached run.stop_at_return) at step";
    assert!(out.contains(&format!("{stopped} 100")) && out.contains(&format!("{stopped} 200")), "{out}");
    let (ok, _, err) = on_adapter(&alone, &["--set", "seed=1"]);
    assert!(ok, "{err}");
    let seed_run = |seed: &str| {
        std::fs::read_dir(only_run_in(&group))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.is_dir() && p.file_name().unwrap().to_string_lossy().contains(&format!("__{seed}__")))
            .unwrap()
    };
    assert_eq!(common::comparable(&seed_run("2").join("eval.csv")).len(), 1, "seed 2 ends at its first evaluation");
    for file in ["eval.csv", "metrics.csv"] {
        assert_eq!(
            common::comparable(&seed_run("1").join(file)),
            common::comparable(&only_run_in(&alone).join(file)),
            "{file}: seed 1 in the batch differs from seed 1 alone"
        );
    }
}
