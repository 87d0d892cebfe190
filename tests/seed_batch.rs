//! Seeds trained with one set of dispatches (`nn::seed_batch`) compute
//! bit for bit what each computes alone on the same adapter.

use vdfp_gpu::agents::{SeedBatchSlot, executor};
use vdfp_gpu::algo::trainer::Agent;
use vdfp_gpu::algo::vdfp::VdfpAgent;
use vdfp_gpu::config::RunConfig;
use vdfp_gpu::gpu::DeviceChoice;
use vdfp_gpu::nn::graph::Graph;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");

fn tiny(seed: u64) -> RunConfig {
    let text = std::fs::read_to_string(TINY).unwrap();
    RunConfig::load(Some(("tiny.toml", &text)), &[format!("seed={seed}")]).unwrap()
}

/// Seed `seed`'s VDFP after `steps` updates on a pre-filled replay, with a
/// hardware GPU's defaults (fused kernels, a command buffer per level): its
/// parameters, losses and step counters.
type Outcome = (Vec<(String, Vec<f32>)>, Vec<(&'static str, f64)>, Vec<u32>);

fn train(agent: &mut VdfpAgent, steps: u64) -> Outcome {
    agent.executor().set_fusion(true);
    agent.executor().set_level_passes(true);
    agent.fill_replay_synthetic(5);
    for step in 1..=steps {
        agent.update_all(step).unwrap();
    }
    (agent.parameters().unwrap(), agent.losses().unwrap(), agent.executor().counters().unwrap())
}

/// An outcome's bits: parameters, losses, counters.
type Bits = (Vec<(String, Vec<u32>)>, Vec<u64>, Vec<u32>);

fn bits(outcome: &Outcome) -> Bits {
    let params = outcome.0.iter().map(|(n, v)| (n.clone(), v.iter().map(|x| x.to_bits()).collect())).collect();
    (params, outcome.1.iter().map(|(_, l)| l.to_bits()).collect(), outcome.2.clone())
}

/// Three seeds of the tiny VDFP in one batch on lavapipe, fused as on a
/// GPU, against each seed alone: the same bits after 40 updates through
/// the return model's, the VAE's and the actor's steps. The seeds' results
/// differ from each other (their streams are their own).
#[test]
fn three_seeds_in_one_set_of_dispatches_compute_what_each_computes_alone() {
    let steps = 40;
    let seeds = [1u64, 2, 3];
    let slot = SeedBatchSlot::new(DeviceChoice::CpuAdapter, seeds.len());
    let batched: Vec<Outcome> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .iter()
            .enumerate()
            .map(|(index, &seed)| {
                let slot = &slot;
                scope.spawn(move || {
                    let config = tiny(seed);
                    let mut agent = VdfpAgent::new(&config, &|g: &Graph| slot.executor(index, g))
                        .expect("the fallback adapter (lavapipe) is needed for this test");
                    let outcome = train(&mut agent, steps);
                    drop(agent);
                    slot.leave(index);
                    outcome
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let counts = slot.batch().expect("the seeds made the batch").counts();
    assert!(counts.merged_programs > 0, "no program ran for several seeds at once: {counts:?}");
    assert!(
        counts.merged_programs > 4 * counts.solo_programs,
        "most programs should run for the seeds together: {counts:?}"
    );
    for (&seed, got) in seeds.iter().zip(&batched) {
        let config = tiny(seed);
        let mut alone = VdfpAgent::new(&config, &|g: &Graph| executor(DeviceChoice::CpuAdapter, g)).unwrap();
        let want = train(&mut alone, steps);
        assert!(bits(got) == bits(&want), "seed {seed}: the batch and the seed alone differ");
    }
    assert!(bits(&batched[0]).0 != bits(&batched[1]).0, "seeds 1 and 2 trained the same parameters");
}
