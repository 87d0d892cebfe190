//! Portability without a GPU. Every shader composes, parses and validates
//! with naga, without an adapter, and its reflected bindings agree with what
//! the host binds; every variant the host can request translates to SPIR-V
//! (checked by `spirv-val`), MSL and HLSL, as wgpu's Vulkan, Metal and DX12
//! backends translate it; and the training loop runs on lavapipe under
//! Khronos' validation layer with synchronization validation on, without a
//! message.

use vdfp_gpu::gpu::shader::{self, BindingKind, KERNELS};

/// The variants of `name` without the seed-batched ones (what the host binds a uniform to).
fn variants(name: &str) -> Vec<Vec<(&'static str, String)>> {
    shader::variants(name).into_iter().filter(|d| !d.iter().any(|(k, _)| *k == shader::SEEDS)).collect()
}

#[test]
fn every_shader_validates_with_naga() {
    assert!(KERNELS.len() >= 20, "kernel list shrank: {}", KERNELS.len());
    for def in KERNELS {
        for defines in variants(def.name) {
            let wgsl = shader::compose(def, &defines).unwrap_or_else(|e| panic!("{e}"));
            let refl = shader::reflect(def.name, &wgsl).unwrap_or_else(|e| panic!("{e}"));
            assert!(
                matches!(refl.bindings.first(), Some(BindingKind::Uniform { .. })),
                "{}: binding 0 must be the params uniform",
                def.name
            );
            assert!(refl.bindings.len() >= 2, "{}: a kernel reads or writes at least one buffer", def.name);
            let inv: u32 = refl.workgroup_size.iter().product();
            assert!(
                (1..=256).contains(&inv),
                "{}: workgroup of {inv} invocations exceeds WebGPU's default limit",
                def.name
            );
            if let Some(BindingKind::Uniform { size }) = refl.bindings.first() {
                assert_eq!(size % 16, 0, "{}: params uniform must be a multiple of 16 bytes", def.name);
            }
        }
    }
}

#[test]
fn shader_errors_name_the_shader_and_line() {
    let err = shader::reflect("broken", "fn main() { let x: u32 = 1.5; }").unwrap_err().to_string();
    assert!(err.contains("broken"), "{err}");
}

#[test]
fn placeholders_are_all_known() {
    // Each placeholder used by a shader file is either WG or one the host fills.
    for def in KERNELS {
        let mut rest = def.source;
        while let Some(pos) = rest.find("{{") {
            let end = rest[pos..].find("}}").expect("closed placeholder") + pos;
            let key = &rest[pos + 2..end];
            assert!(
                ["WG", "TRANS_A", "TRANS_B", "TILE_X", "TILE_Y"].contains(&key),
                "{}: unknown placeholder {key}",
                def.name
            );
            rest = &rest[end..];
        }
    }
}

#[test]
fn every_shader_has_a_seed_batched_variant_that_validates() {
    for def in KERNELS {
        for mut defines in variants(def.name) {
            let plain = shader::compose(def, &defines).and_then(|w| shader::reflect(def.name, &w)).unwrap();
            defines.push((shader::SEEDS, "1".into()));
            let wgsl = shader::compose(def, &defines).unwrap_or_else(|e| panic!("{e}"));
            let refl = shader::reflect(def.name, &wgsl).unwrap_or_else(|e| panic!("{}: {e}\n{wgsl}", def.name));
            let n = plain.bindings.len();
            assert_eq!(refl.bindings.len(), n + 1, "{}: one binding more, the offsets table", def.name);
            assert_eq!(refl.bindings[0], BindingKind::Storage { read_only: true }, "{}: params per seed", def.name);
            assert_eq!(refl.bindings[n], BindingKind::Storage { read_only: true }, "{}: the table", def.name);
            assert_eq!(&refl.bindings[1..n], &plain.bindings[1..], "{}: the kernel's own bindings", def.name);
            assert_eq!(&refl.element_strides[1..n], &plain.element_strides[1..], "{}", def.name);
            assert_eq!(refl.workgroup_size, plain.workgroup_size, "{}", def.name);
            // Every index into a storage binding goes through its seed's offset.
            for line in wgsl
                .lines()
                .filter(|l| !l.contains("var<") && !l.contains("seed_offsets__[") && !l.contains("seed_params__["))
            {
                for (i, _) in line.match_indices('[') {
                    let before = &line[..i];
                    let name =
                        before.rsplit(|c: char| !(c.is_alphanumeric() || c == '_' || c == '.')).next().unwrap_or("");
                    if wgsl.contains(&format!("var<storage, read> {name}:"))
                        || wgsl.contains(&format!("var<storage, read_write> {name}:"))
                    {
                        assert!(
                            line[i..].starts_with(&format!("[seed_off_{name}__ + (")),
                            "{}: {line:?} indexes {name} without its seed offset",
                            def.name
                        );
                    }
                }
            }
        }
    }
}

/// What the device-independent checks could not say: each variant translated
/// for every backend wgpu runs it on. SPIR-V 1.0 (Vulkan 1.0), MSL 2.1
/// (macOS 10.14, the oldest Metal wgpu supports) and 2.4, HLSL shader models
/// 5.1 (DX12 feature level 12_0 through FXC) and 6.0 (DXC).
#[test]
fn every_variant_translates_to_spirv_msl_and_hlsl() {
    use naga::back::{hlsl, msl, spv};
    let spirv_val = std::process::Command::new("spirv-val").arg("--version").output().is_ok();
    assert!(
        spirv_val || std::env::var_os("VDFP_NO_SPIRV_VAL").is_some(),
        "spirv-val is not installed (scripts/setup.sh --tests installs spirv-tools; VDFP_NO_SPIRV_VAL=1 skips it)"
    );
    let dir = std::env::temp_dir().join(format!("vdfp-gpu-spirv-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut count = 0;
    for def in KERNELS {
        for defines in shader::variants(def.name) {
            let what = format!("{} {defines:?}", def.name);
            let wgsl = shader::compose(def, &defines).unwrap_or_else(|e| panic!("{what}: {e}"));
            let module =
                naga::front::wgsl::parse_str(&wgsl).unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(&wgsl)));
            let info =
                naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
                    .validate(&module)
                    .unwrap_or_else(|e| panic!("{what}: {e:?}"));
            let compute_main = (naga::ShaderStage::Compute, "main".to_string());

            let spv_pipeline =
                spv::PipelineOptions { shader_stage: compute_main.0, entry_point: compute_main.1.clone() };
            let words = spv::write_vec(&module, &info, &spv::Options::default(), Some(&spv_pipeline))
                .unwrap_or_else(|e| panic!("{what}: SPIR-V: {e}"));
            if spirv_val {
                let file = dir.join("kernel.spv");
                std::fs::write(&file, bytemuck::cast_slice::<u32, u8>(&words)).unwrap();
                let out = std::process::Command::new("spirv-val")
                    .args(["--target-env", "vulkan1.0"])
                    .arg(&file)
                    .output()
                    .unwrap();
                assert!(out.status.success(), "{what}: spirv-val: {}", String::from_utf8_lossy(&out.stderr));
            }

            let msl_pipeline = msl::PipelineOptions { entry_point: Some(compute_main.clone()), ..Default::default() };
            for lang_version in [(2, 1), (2, 4)] {
                let options = msl::Options { lang_version, ..Default::default() };
                msl::write_string(&module, &info, &options, &msl_pipeline)
                    .unwrap_or_else(|e| panic!("{what}: MSL {lang_version:?}: {e}"));
            }

            let hlsl_pipeline = hlsl::PipelineOptions { entry_point: Some(compute_main.clone()) };
            for shader_model in [hlsl::ShaderModel::V5_1, hlsl::ShaderModel::V6_0] {
                let options = hlsl::Options { shader_model, ..Default::default() };
                let mut text = String::new();
                hlsl::Writer::new(&mut text, &options, &hlsl_pipeline)
                    .write(&module, &info, None)
                    .unwrap_or_else(|e| panic!("{what}: HLSL {shader_model:?}: {e}"));
                assert!(text.contains("[numthreads("), "{what}: HLSL {shader_model:?} has no compute entry point");
            }
            count += 1;
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    // 51 kernels, four variants each (alone, read-write, seed-batched, both), eight matmul transposes more.
    assert!(count >= 4 * KERNELS.len(), "{count} variants");
    eprintln!(
        "{count} variants translated to SPIR-V{}, MSL 2.1/2.4 and HLSL 5.1/6.0",
        if spirv_val { " (spirv-val)" } else { "" }
    );
}

/// The host asks only for listed variants: anything else is an error naming the list.
#[test]
fn an_unlisted_variant_is_refused() {
    let gpu = vdfp_gpu::gpu::Gpu::new(
        vdfp_gpu::gpu::GpuContext::new(vdfp_gpu::gpu::DeviceChoice::CpuAdapter).expect("lavapipe"),
    );
    let err = gpu.kernel("reduce/sum_rows", &[("WG", "32".into())]).err().expect("WG 32 is not listed").to_string();
    assert!(err.contains("gpu::shader::variants"), "{err}");
    assert!(gpu.kernel("reduce/sum_rows", &[("WG", "64".into())]).is_ok());
}

/// The real training loop (`bench train`: VDFP on InvertedPendulum with the
/// paper's networks, an evaluation every 100 steps and short episodes, so
/// that every program runs) on lavapipe under the validation layer with
/// synchronization validation: fused with a command buffer per dependency
/// level, unfused with one per program, and two seeds in one set of
/// dispatches. Any message the layer reports (error, warning or
/// performance warning) fails the test.
#[test]
fn the_training_loop_is_clean_under_the_validation_layer() {
    let dir = std::env::temp_dir().join(format!("vdfp-gpu-validation-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("messages.log");
    std::fs::write(
        dir.join("vk_layer_settings.txt"),
        format!(
            "khronos_validation.enables = VK_VALIDATION_FEATURE_ENABLE_SYNCHRONIZATION_VALIDATION_EXT\n\
             khronos_validation.report_flags = error,warn,perf\n\
             khronos_validation.debug_action = VK_DBG_LAYER_ACTION_LOG_MSG\n\
             khronos_validation.log_filename = {}\n",
            log.display()
        ),
    )
    .unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");
    for knobs in [
        ["--fusion", "on", "--level-passes", "on", "--seeds", "1"],
        ["--fusion", "off", "--level-passes", "off", "--seeds", "1"],
        ["--fusion", "on", "--level-passes", "on", "--seeds", "2"],
    ] {
        let _ = std::fs::remove_file(&log);
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
            .args(["bench", "train", "--device", "cpu-adapter", "--json", "--loop-seconds", "10", "--config", config])
            .args(["--set", "run.eval_every=100", "--set", "run.eval_episodes=2"])
            .args(knobs)
            .env("VK_INSTANCE_LAYERS", "VK_LAYER_KHRONOS_validation")
            .env("VK_LAYER_SETTINGS_PATH", &dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{knobs:?}: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_str(stdout.lines().next().unwrap()).unwrap();
        assert!(v["steps"].as_u64().unwrap() >= 50, "{knobs:?}: too few steps to say anything: {v}");
        let messages = std::fs::read_to_string(&log).unwrap_or_else(|_| {
            panic!(
                "the validation layer did not run (no {}): scripts/setup.sh --tests installs vulkan-validationlayers",
                log.display()
            )
        });
        assert!(messages.is_empty(), "{knobs:?}: the validation layer reported:\n{messages}");
        eprintln!("{knobs:?}: {} steps under synchronization validation, no message", v["steps"]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every algorithm's paper-sized model (HalfCheetah-v5, the default config)
/// builds, trains and acts on lavapipe with its limits lowered to the
/// smallest supported device (`gpu::context::minimum_device_limits`: Metal
/// on M1, DX12 feature level 12_0, NVIDIA's Vulkan driver), with fusion on
/// as on a hardware GPU: no kernel, buffer or binding needs more.
#[test]
fn every_algorithm_fits_the_minimum_device() {
    use std::sync::Arc;
    use vdfp_gpu::gpu::context::{lower_limits, minimum_device_limits};
    use vdfp_gpu::gpu::{DeviceChoice, GpuContext};
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    let minimum = minimum_device_limits();
    let ctx = GpuContext::with_limits(DeviceChoice::CpuAdapter, |l| lower_limits(l, &minimum)).expect("lavapipe");
    assert_eq!(ctx.limits.max_storage_buffers_per_shader_stage, 16);
    for algo in ["vdfp", "ddpg", "ddsr", "td3", "sac", "ppo", "a2c"] {
        let config = vdfp_gpu::config::RunConfig::from_file_and_sets(None, &[format!("algo=\"{algo}\"")]).unwrap();
        let make = |g: &vdfp_gpu::nn::graph::Graph| -> vdfp_gpu::Result<Box<dyn Executor>> {
            Ok(Box::new(GpuExecutor::new(Arc::clone(&ctx), g)?))
        };
        let mut agent = vdfp_gpu::agents::agent_from(&config, &make).unwrap_or_else(|e| panic!("{algo}: {e:#}"));
        agent.executor().set_fusion(true);
        agent.executor().set_level_passes(true);
        let (kind, params) = config.task().unwrap();
        let (obs_dim, act_dim) = {
            let task = vdfp_gpu::env::Task::new(kind, params, 0).unwrap();
            (task.obs_dim(), task.action_bounds().len())
        };
        let obs = vec![0.1f32; obs_dim];
        let start = agent.prefill_for_benchmark().unwrap_or_else(|e| panic!("{algo}: {e}"));
        for step in start..start + 3 {
            agent.policy(&obs).unwrap_or_else(|e| panic!("{algo}: {e}"));
            agent.updates(step).unwrap_or_else(|e| panic!("{algo}: {e}"));
        }
        agent.read_metrics(start + 3).unwrap_or_else(|e| panic!("{algo}: {e}"));
        let actions = agent.policy_rows(&obs.repeat(10), 10).unwrap_or_else(|e| panic!("{algo}: {e}"));
        assert_eq!(actions.len(), 10 * act_dim, "{algo}");
        assert!(actions.iter().all(|a| a.is_finite()), "{algo}: {actions:?}");
    }
}

/// No kernel's result relies on what an access out of bounds does: every
/// algorithm's steps (quick config, paper-sized networks), unfused, on a
/// lavapipe context whose kernels clamp every buffer index into range (as
/// Metal and DX12 do; `GpuContext::clamping_out_of_bounds`), give the CPU
/// twins' actions and metrics, as the default context (reads out of bounds
/// zero, writes skipped) does in `tests/counts.rs`. Unfused, so every
/// kernel but the fused ones: lavapipe takes minutes to compile a fused
/// kernel that comes in as SPIR-V.
#[test]
fn no_kernel_relies_on_out_of_bounds_reads_being_zero() {
    use std::sync::Arc;
    use vdfp_gpu::gpu::{DeviceChoice, GpuContext};
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    let clamping = GpuContext::clamping_out_of_bounds(DeviceChoice::CpuAdapter).expect("lavapipe");
    assert!(clamping.clamps_indices);
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml")).unwrap();
    for algo in ["vdfp", "ddpg", "ddsr", "td3", "sac", "ppo", "a2c"] {
        let config =
            vdfp_gpu::config::RunConfig::load(Some(("quick.toml", &text)), &[format!("algo=\"{algo}\"")]).unwrap();
        let (kind, params) = config.task().unwrap();
        let obs_dim = vdfp_gpu::env::Task::new(kind, params, 0).unwrap().obs_dim();
        let obs: Vec<f32> = (0..obs_dim).map(|i| 0.1 * i as f32 - 0.2).collect();
        let run = |device: Option<bool>| {
            let mut agent = match device {
                None => vdfp_gpu::agents::agent(&config, DeviceChoice::Cpu).unwrap(),
                Some(fuse) => {
                    let make = |g: &vdfp_gpu::nn::graph::Graph| -> vdfp_gpu::Result<Box<dyn Executor>> {
                        Ok(Box::new(GpuExecutor::new(Arc::clone(&clamping), g)?))
                    };
                    let mut agent = vdfp_gpu::agents::agent_from(&config, &make).unwrap();
                    agent.executor().set_fusion(fuse);
                    agent.executor().set_level_passes(fuse);
                    agent
                }
            };
            let start = agent.prefill_for_benchmark().unwrap();
            for step in start..start + 5 {
                agent.policy(&obs).unwrap();
                agent.updates(step).unwrap();
            }
            let metrics: Vec<f64> =
                agent.read_metrics(start + 5).unwrap().iter().map(|(_, m)| m.unwrap_or(0.0)).collect();
            let actions = agent.policy_rows(&obs.repeat(3), 3).unwrap();
            (metrics, actions)
        };
        let (want_metrics, want_actions) = run(None);
        for fuse in [false] {
            let (metrics, actions) = run(Some(fuse));
            for (w, g) in want_actions.iter().zip(&actions) {
                assert!(
                    (w - g).abs() <= 1e-4,
                    "{algo} (fused: {fuse}): action {g} with clamped indices, {w} on the twins"
                );
            }
            for (w, g) in want_metrics.iter().zip(&metrics) {
                assert!(
                    (w - g).abs() <= 1e-3 * w.abs().max(1.0),
                    "{algo} (fused: {fuse}): metric {g}, {w} on the twins"
                );
            }
        }
    }
}
