//! Executors count what they run and move (`nn::counts`), and `bench train
//! --json` reports the real loop's figures per env step from those counts.

use std::process::Command;

mod common;
use common::quick_config;

use vdfp_gpu::agents::agent;
use vdfp_gpu::env::Task;
use vdfp_gpu::gpu::DeviceChoice;
use vdfp_gpu::kernels::dense::{Activation, MatmulShape};
use vdfp_gpu::nn::counts::ExecutorCounts;
use vdfp_gpu::nn::cpu_executor::CpuExecutor;
use vdfp_gpu::nn::executor::Executor;
use vdfp_gpu::nn::gpu_executor::GpuExecutor;
use vdfp_gpu::nn::graph::{Graph, Op, Program};

#[test]
fn the_cpu_executor_counts_programs_ops_and_transfers() {
    let mut g = Graph::new();
    let (a, b, c) = (g.tensor("a", 6), g.tensor("b", 12), g.tensor("c", 8));
    let mut p = Program::new("two ops");
    let shape = MatmulShape { m: 2, n: 4, k: 3, trans_a: false, trans_b: false };
    p.push(Op::Matmul { a, b, bias: None, c, shape, act: Activation::Relu, accumulate: false });
    p.push(Op::Fill { out: a, value: 1.0 });
    let mut exec: Box<dyn Executor> = Box::new(CpuExecutor::new(&g));
    exec.upload(b, &[0.5; 12]).unwrap();
    exec.run(&p).unwrap();
    exec.run(&p).unwrap();
    exec.download(c).unwrap();
    let n = exec.counts();
    // Two programs and a readback in a submit of its own; the fill writes
    // what the matmul read, so each program is two dependency levels.
    assert_eq!((n.submits, n.compute_passes, n.dispatches, n.dependency_levels), (3, 2, 4, 4));
    assert_eq!((n.uploads, n.upload_bytes, n.readbacks, n.readback_bytes), (1, 48, 1, 32));
    // A program and the readback of its result: one submit.
    exec.run_and_download(&p, c).unwrap();
    let m = exec.counts().since(&n);
    assert_eq!((m.submits, m.compute_passes, m.dispatches, m.readbacks, m.readback_bytes), (1, 1, 2, 1, 32));
    // Several tensors read back together: one submit.
    let before = exec.counts();
    let values = exec.download_many(&[b, c]).unwrap();
    assert_eq!(values, vec![vec![0.5; 12], exec.download(c).unwrap()]);
    let k = exec.counts().since(&before);
    assert_eq!(
        (k.submits, k.readbacks, k.readback_bytes),
        (2, 3, 48 + 32 + 32),
        "the pair in one submit, then c alone"
    );
}

/// `download_many` on lavapipe reads what the twins hold, in one submit.
#[test]
fn lavapipe_reads_several_tensors_back_in_one_submit() {
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    let mut g = Graph::new();
    let ts: Vec<_> = [1usize, 7, 300, 64].iter().enumerate().map(|(i, &n)| g.tensor(format!("t{i}"), n)).collect();
    let mut exec = GpuExecutor::new(common::gpu().ctx.clone(), &g).unwrap();
    let values: Vec<Vec<f32>> = ts.iter().map(|t| (0..t.len).map(|i| i as f32 * 0.5 - 3.0).collect()).collect();
    for (t, v) in ts.iter().zip(&values) {
        exec.upload(*t, v).unwrap();
    }
    let before = exec.counts();
    assert_eq!(exec.download_many(&ts).unwrap(), values);
    let k = exec.counts().since(&before);
    assert_eq!((k.submits, k.readbacks), (1, 4));
}

/// The same steps submit the same programs and move the same bytes on both
/// executors; on wgpu some runs of ops are one dispatch (`nn::fusion`), so
/// it dispatches less, and with fusion off exactly as many as the twins.
#[test]
fn the_cpu_twins_and_lavapipe_count_the_same_work_for_the_same_steps() {
    for algo in ["vdfp", "ddpg", "sac", "td3", "ddsr"] {
        let config = quick_config(&[&format!("algo=\"{algo}\"")]);
        let (kind, params) = config.task().unwrap();
        let obs = vec![0.1f32; Task::new(kind, params, 0).unwrap().obs_dim()];
        let runs: Vec<_> =
            [(DeviceChoice::Cpu, false), (DeviceChoice::CpuAdapter, true), (DeviceChoice::CpuAdapter, false)]
                .into_iter()
                .map(|(device, fuse)| {
                    let mut agent = agent(&config, device).unwrap();
                    agent.executor().set_fusion(fuse);
                    agent.executor().set_level_passes(true);
                    let start = agent.prefill_for_benchmark().unwrap();
                    let before = agent.executor().counts();
                    for step in start..start + 5 {
                        agent.policy(&obs).unwrap();
                        agent.updates(step).unwrap();
                    }
                    let metrics = agent.read_metrics(start + 5).unwrap();
                    let action = agent.policy(&obs).unwrap();
                    (agent.executor().counts().since(&before), metrics, action)
                })
                .collect();
        // On wgpu each dependency level is a compute pass (a command buffer)
        // of its own, with a barrier where wgpu needs one.
        for run in &runs[1..] {
            assert_eq!(run.0.compute_passes, run.0.dependency_levels, "{algo}: {:?}", run.0);
            assert!(run.0.barriers > 0 && run.0.barriers <= run.0.dispatches, "{algo}: {:?}", run.0);
        }
        // Which submits a helper thread recorded ahead, and how programs are
        // cut into passes with barriers, is lavapipe's own.
        let counts: Vec<_> =
            runs.iter().map(|r| ExecutorCounts { recorded_ahead: 0, compute_passes: 0, barriers: 0, ..r.0 }).collect();
        assert!(counts[0].dispatches > 0 && counts[0].submits >= 10, "{algo}: {:?}", counts[0]);
        assert_eq!(counts[0], counts[2], "{algo}: CPU twins, then lavapipe without fusion");
        let fused = counts[1];
        let like_twins = ExecutorCounts {
            dispatches: counts[0].dispatches,
            dependency_levels: counts[0].dependency_levels,
            ..fused
        };
        assert_eq!(like_twins, counts[0], "{algo}: lavapipe fused");
        assert!(fused.dependency_levels <= counts[0].dependency_levels, "{algo}: a fused run is one level, no deeper");
        assert!(fused.dispatches < counts[0].dispatches, "{algo}: fusion saves dispatches: {fused:?}");
        // The fused programs train as the twins do: the same losses and
        // actions after five updates, within float rounding.
        for run in &runs[1..] {
            for (want, got) in runs[0].2.iter().zip(&run.2) {
                assert!((want - got).abs() <= 1e-4, "{algo}: action {got} on lavapipe, {want} on the twins");
            }
            for ((spec, want), (_, got)) in runs[0].1.iter().zip(run.1.iter()) {
                let (w, g) = (want.unwrap_or(0.0), got.unwrap_or(0.0));
                let name = spec.name;
                assert!((w - g).abs() <= 1e-3 * w.abs().max(1.0), "{algo}: {name} {g} on lavapipe, {w} on the twins");
            }
        }
    }
}

#[test]
fn bench_train_json_reports_the_real_loop_per_executor() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(["bench", "train", "--device", "cpu", "--config", config, "--loop-seconds", "1", "--json"])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "one executor, one line: {stdout}");
    let v: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    for key in [
        "executor",
        "adapter",
        "seeds",
        "steps_per_s",
        "dispatches_per_step",
        "submits_per_step",
        "upload_bytes_per_step",
        "readback_bytes_per_step",
        "barriers_per_step",
        "exact_barriers_per_step",
    ] {
        assert!(v.get(key).is_some(), "{key} missing from {v}");
    }
    assert!(v["executor"].as_str().unwrap().starts_with("native CPU twins"), "{v}");
    assert!(v["steps"].as_u64().unwrap() >= 100 && v["steps_per_s"].as_f64().unwrap() > 0.0, "{v}");
    // After pre-training a VDFP step runs a training program and acts: at least two submits and one readback.
    assert!(v["submits_per_step"].as_f64().unwrap() >= 2.0, "{v}");
    assert!(v["readback_bytes_per_step"].as_f64().unwrap() >= 4.0, "{v}");
    assert!(v["dispatches_per_step"].as_f64().unwrap() > 10.0, "{v}");
    // Independent ops share a level: fewer barriers needed than dispatches
    // (and the CPU twins record none).
    let (barriers, exact) = (v["barriers_per_step"].as_f64().unwrap(), v["exact_barriers_per_step"].as_f64().unwrap());
    assert!(exact > 0.0 && exact < v["dispatches_per_step"].as_f64().unwrap() && barriers == 0.0, "{v}");
}

/// On wgpu a program is recorded level by level, a command buffer per
/// level, with each tensor in a buffer of its own: a barrier where a level
/// reads what the one before wrote (or writes what an earlier one read),
/// none between the dispatches of a level.
#[test]
fn lavapipe_puts_a_barrier_only_between_dependency_levels() {
    let mut g = Graph::new();
    let [a, b, c, d, e] = ["a", "b", "c", "d", "e"].map(|name| g.tensor(name, 4));
    let mut p = Program::new("levels");
    p.push(Op::Fill { out: a, value: 1.0 }); // level 1
    p.push(Op::Fill { out: d, value: 3.0 }); // level 1
    p.push(Op::PairwiseForward { a, b, out: c }); // level 2
    p.push(Op::PairwiseForward { a, b: d, out: e }); // level 2
    let mut exec = GpuExecutor::new(common::gpu().ctx.clone(), &g).unwrap();
    exec.set_fusion(false);
    assert!(!exec.level_passes(), "off by default on a CPU adapter");
    exec.set_level_passes(true);
    exec.run(&p).unwrap();
    let before = exec.counts();
    exec.run(&p).unwrap();
    let n = exec.counts().since(&before);
    assert_eq!((n.dispatches, n.dependency_levels, n.compute_passes), (4, 2, 2), "{n:?}");
    // Before level 1 (it rewrites a and d, which the last run's level 2
    // read) and before level 2 (it reads them): two, where one buffer for
    // every tensor puts one before each of the four dispatches.
    assert_eq!(n.barriers, 2, "{n:?}");
    // As one command buffer, in level order: a barrier before each level-2
    // dispatch, since each reads what level 1 wrote in the same buffer.
    let mut one = GpuExecutor::new(common::gpu().ctx.clone(), &g).unwrap();
    one.set_fusion(false);
    one.run(&p).unwrap();
    let before = one.counts();
    one.run(&p).unwrap();
    let m = one.counts().since(&before);
    assert_eq!((m.compute_passes, m.barriers), (1, 3), "{m:?}");
    // sigmoid(a) * relu(b): b is never written (zero); d is 3.
    assert_eq!(exec.download(c).unwrap(), vec![0.0; 4]);
    let want = 3.0 / (1.0 + (-1.0f32).exp());
    assert!(exec.download(e).unwrap().iter().all(|v| (v - want).abs() < 1e-6));
}

/// A program run later rides with the next submit (a program's or a
/// readback's), unless an upload into what it touches comes first, which
/// submits it before the upload lands; runs deferred until a readback ride
/// with it; both executors count the same.
#[test]
fn a_program_run_later_rides_with_the_next_submit() {
    let mut g = Graph::new();
    let [a, b, c] = ["a", "b", "c"].map(|name| g.tensor(name, 4));
    let mut fill_b = Program::new("fill b");
    fill_b.push(Op::Fill { out: b, value: 2.0 });
    let mut product = Program::new("product");
    product.push(Op::PairwiseForward { a, b, out: c });
    let gpu: Box<dyn Executor> = Box::new(GpuExecutor::new(common::gpu().ctx.clone(), &g).unwrap());
    for mut exec in [Box::new(CpuExecutor::new(&g)) as Box<dyn Executor>, gpu] {
        exec.upload(a, &[0.0; 4]).unwrap();
        let start = exec.counts();
        exec.run_later(&fill_b).unwrap();
        exec.run(&product).unwrap();
        assert_eq!(exec.counts().since(&start).submits, 1, "{}", exec.describe());
        // relu(2) * sigmoid(0)
        assert_eq!(exec.download(c).unwrap(), vec![1.0; 4], "{}", exec.describe());
        // An upload into b waits for the queued fill: the upload wins.
        let before = exec.counts();
        exec.run_later(&fill_b).unwrap();
        exec.upload(a, &[0.0; 4]).unwrap(); // not touched by the fill: no submit
        assert_eq!(exec.counts().since(&before).submits, 0, "{}", exec.describe());
        exec.upload(b, &[4.0; 4]).unwrap();
        assert_eq!(exec.counts().since(&before).submits, 1, "{}", exec.describe());
        exec.run_later(&product).unwrap();
        assert_eq!(exec.download(c).unwrap(), vec![2.0; 4], "{}", exec.describe());
        assert_eq!(exec.counts().since(&before).submits, 2, "{}: the readback took the product", exec.describe());
        // Deferred until the next readback: two runs and the readback in one submit, then runs submit again.
        let before = exec.counts();
        exec.defer_until_readback();
        exec.run(&fill_b).unwrap();
        exec.run(&product).unwrap();
        assert_eq!(exec.counts().since(&before).submits, 0, "{}", exec.describe());
        assert_eq!(exec.download_many(&[c]).unwrap(), vec![vec![1.0; 4]], "{}", exec.describe());
        exec.run(&product).unwrap();
        assert_eq!(exec.counts().since(&before).submits, 2, "{}", exec.describe());
    }
}

/// A program's dependency depth counts the levels its ops fall into: ops
/// that touch disjoint memory share one.
#[test]
fn dependency_depth_counts_levels_of_independent_ops() {
    let mut g = Graph::new();
    let (a, b, c, d) = (g.tensor("a", 4), g.tensor("b", 4), g.tensor("c", 4), g.tensor("d", 4));
    let mut p = Program::new("levels");
    p.push(Op::Fill { out: a, value: 1.0 }); // level 1
    p.push(Op::Fill { out: b, value: 2.0 }); // level 1: independent of the first
    p.push(Op::PairwiseForward { a, b, out: c }); // level 2: reads both
    p.push(Op::Fill { out: d, value: 3.0 }); // level 1
    p.push(Op::PairwiseForward { a: c, b: d, out: a }); // level 3: reads c, rewrites a
    assert_eq!(p.op_graph().depth, 3);
    assert_eq!(Program::new("empty").op_graph().depth, 0);
}

/// VDFP on HalfCheetah-v5 as configured by default, on wgpu with fusion:
/// a step after pre-training (train, then act) records at most 44
/// dispatches in at most 2 submits. An episode end's return-model updates
/// add about 0.3 dispatches per step on average (`bench train` measures
/// that), so a whole episode stays within 45 per step.
#[test]
fn a_fused_vdfp_step_on_halfcheetah_records_at_most_44_dispatches_in_2_submits() {
    let config = vdfp_gpu::config::RunConfig::load(None, &[]).unwrap();
    assert_eq!((config.algo.as_str(), config.env.task.as_str()), ("vdfp", "HalfCheetah-v5"), "the default config");
    let (kind, params) = config.task().unwrap();
    let obs = vec![0.1f32; Task::new(kind, params, 0).unwrap().obs_dim()];
    let mut agent = agent(&config, DeviceChoice::CpuAdapter).unwrap();
    // A hardware GPU's defaults.
    agent.executor().set_fusion(true);
    agent.executor().set_level_passes(true);
    let start = agent.prefill_for_benchmark().unwrap();
    // The first step compiles the programs.
    agent.updates(start).unwrap();
    agent.policy(&obs).unwrap();
    let before = agent.executor().counts();
    let steps = 4;
    for step in start + 1..start + 1 + steps {
        agent.updates(step).unwrap();
        agent.policy(&obs).unwrap();
    }
    let n = agent.executor().counts().since(&before);
    let per_step = |x: u64| x as f64 / steps as f64;
    assert!(per_step(n.dispatches) <= 44.0, "{} dispatches per step: {n:?}", per_step(n.dispatches));
    assert!(per_step(n.submits) <= 2.0, "{} submits per step: {n:?}", per_step(n.submits));
    // A barrier where a dependency level begins, and between two dispatches
    // of one level only where they write one region: the encoder's two
    // heads' backward passes, whose weight gradients lie in one parameter
    // set's gradient region (Adam reads it as one tensor), twice a step;
    // and one before each readback's copy and each command buffer of
    // uploads (at most one per upload).
    let copies = n.readbacks + n.uploads;
    assert!(n.barriers <= n.dependency_levels + 2 * steps + copies, "{n:?}");
    assert!(n.barriers >= n.readbacks + steps, "a readback's copy and at least one upload buffer a step: {n:?}");
    assert!(n.barriers - copies + 10 * steps < n.dispatches, "{n:?}");
}

/// Recording each program's next command buffer on a helper thread
/// (`gpu::recorder`) changes what the host does, not what the GPU computes:
/// the same losses and actions bit for bit as recording at each submit, with
/// every submit after a program's first taking the buffer recorded ahead.
#[test]
fn recording_ahead_trains_bit_for_bit_as_recording_at_each_submit() {
    for algo in ["vdfp", "sac"] {
        let config = quick_config(&[&format!("algo=\"{algo}\"")]);
        let (kind, params) = config.task().unwrap();
        let obs = vec![0.1f32; Task::new(kind, params, 0).unwrap().obs_dim()];
        let runs: Vec<_> = [false, true]
            .into_iter()
            .map(|ahead| {
                let mut agent = agent(&config, DeviceChoice::CpuAdapter).unwrap();
                agent.executor().set_record_ahead(ahead);
                assert_eq!(agent.executor().record_ahead(), ahead);
                let start = agent.prefill_for_benchmark().unwrap();
                let before = agent.executor().counts();
                let mut actions = Vec::new();
                for step in start..start + 6 {
                    actions.push(agent.policy(&obs).unwrap());
                    agent.updates(step).unwrap();
                }
                let metrics = agent.read_metrics(start + 6).unwrap();
                let values: Vec<Option<f64>> = metrics.iter().map(|(_, v)| v).collect();
                (agent.executor().counts().since(&before), values, actions)
            })
            .collect();
        let (at_submit, ahead) = (&runs[0], &runs[1]);
        assert_eq!(ahead.1, at_submit.1, "{algo}: metrics");
        assert_eq!(ahead.2, at_submit.2, "{algo}: actions");
        assert_eq!(at_submit.0.recorded_ahead, 0, "{algo}");
        // Each program's first run in the window may record inline; every later one was recorded ahead.
        let programs = ahead.0.programs;
        assert!(ahead.0.recorded_ahead * 3 >= programs * 2, "{algo}: {:?}", ahead.0);
        assert_eq!(ExecutorCounts { recorded_ahead: 0, ..ahead.0 }, at_submit.0, "{algo}: the same work otherwise");
    }
}

/// `bench train` ends at its deadline wherever the loop is, mid-episode or
/// mid-evaluation (HalfCheetah's episodes are 1000 steps, and here an
/// evaluation of 10 episodes comes every 200 steps), and prints what it
/// measured: a caller's time limit never waits for an episode's end.
#[test]
fn bench_train_stops_at_its_deadline() {
    let began = std::time::Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(["bench", "train", "--device", "cpu", "--loop-seconds", "2", "--json"])
        .args(["--set", "run.eval_every=200", "--set", "run.eval_episodes=10"])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let wall = began.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(stdout.lines().next().unwrap()).unwrap();
    let setup = v["setup_seconds"].as_f64().unwrap_or_else(|| panic!("setup_seconds missing: {v}"));
    let looped = v["loop_wall_seconds"].as_f64().unwrap_or_else(|| panic!("loop_wall_seconds missing: {v}"));
    // The deadline: a tenth of warm-up plus the 2 s measured.
    assert!((2.2..=2.2 + 2.0).contains(&looped), "the loop ran {looped:.2} s for a 2.2 s deadline: {v}");
    assert!(wall - setup <= 2.2 + 2.0 + 1.0, "{wall:.2} s in all, {setup:.2} s of it setting up: {v}");
    assert!(v["steps"].as_u64().unwrap() > 0, "{v}");
}

/// `bench train --seeds 2` runs two seeds' loops at once, as `train
/// --seeds` does, and reports their aggregate.
#[test]
fn bench_train_with_seeds_reports_the_aggregate_of_their_loops() {
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args([
            "bench",
            "train",
            "--device",
            "cpu",
            "--config",
            config,
            "--loop-seconds",
            "1",
            "--json",
            "--seeds",
            "2",
        ])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(stdout.lines().next().unwrap()).unwrap();
    assert_eq!(v["seeds"], 2, "{v}");
    assert!(v["steps"].as_u64().unwrap() >= 200 && v["steps_per_s"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["submits_per_step"].as_f64().unwrap() >= 2.0, "per seed's step, not summed: {v}");
    let zero = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu")).args(["bench", "train", "--seeds", "0"]).output().unwrap();
    assert!(!zero.status.success(), "--seeds 0 is refused");
}
