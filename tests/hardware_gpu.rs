//! Runs on a hardware GPU adapter when the machine has one (the rest of the
//! suite runs on lavapipe unless `VDFP_TEST_DEVICE=gpu`). On a machine
//! without one it says so and checks only that asking for one is a clear error.

use rand::{Rng, SeedableRng};
use vdfp_gpu::gpu::{DeviceChoice, Gpu, GpuContext, list_adapters};
use vdfp_gpu::kernels::conv::{self, ConvBank, ConvBankGpu};
use vdfp_gpu::kernels::dense::{self, Activation, MatmulShape};

#[test]
fn hardware_gpu_matches_the_twins_when_present() {
    if !list_adapters().iter().any(|a| a.is_hardware()) {
        let err = GpuContext::new(DeviceChoice::Gpu)
            .err()
            .expect("no hardware adapter, so --device gpu must fail")
            .to_string();
        assert!(err.contains("--device gpu"), "{err}");
        eprintln!("needs a hardware GPU adapter: none found, only the error path was checked");
        return;
    }
    let g = Gpu::new(GpuContext::new(DeviceChoice::Gpu).expect("hardware adapter"));
    eprintln!("hardware GPU: {}", g.ctx.adapter.label());
    let mut r = rand::rngs::StdRng::seed_from_u64(1);
    let mut rv = |n: usize| -> Vec<f32> { (0..n).map(|_| r.random_range(-1.0..1.0)).collect() };
    let shape = MatmulShape::new(64, 200, 100);
    let (a, b, bias) = (rv(64 * 100), rv(100 * 200), rv(200));
    let c = g.ctx.tensor_from("c", &vec![f32::NAN; 64 * 200]).unwrap();
    let d = dense::matmul(
        &g,
        &g.ctx.tensor_from("a", &a).unwrap(),
        &g.ctx.tensor_from("b", &b).unwrap(),
        Some(&g.ctx.tensor_from("bias", &bias).unwrap()),
        &c,
        shape,
        Activation::Tanh,
        false,
    )
    .unwrap();
    g.run_one(d).unwrap();
    let mut want = vec![0.0; 64 * 200];
    dense::cpu::matmul(&a, &b, Some(&bias), &mut want, shape, Activation::Tanh, false).unwrap();
    let got = g.ctx.read(&c).unwrap();
    assert!(got.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-4), "dense differs on the hardware GPU");

    let bank = ConvBank::paper(24);
    let (x, w, bb) = (rv(64 * 64 * 24), rv(bank.weights()), rv(75));
    let gb = ConvBankGpu::new(&g, bank.clone()).unwrap();
    let (y, am) = (
        g.ctx.tensor_from("y", &vec![f32::NAN; 64 * 75]).unwrap(),
        g.ctx.tensor("am", 64 * 75, vdfp_gpu::gpu::DType::U32).unwrap(),
    );
    g.run_one(
        gb.forward(
            &g,
            &g.ctx.tensor_from("x", &x).unwrap(),
            &g.ctx.tensor_from("w", &w).unwrap(),
            &g.ctx.tensor_from("b", &bb).unwrap(),
            &y,
            &am,
            64,
        )
        .unwrap(),
    )
    .unwrap();
    let (mut wy, mut wam) = (vec![0.0; 64 * 75], vec![0; 64 * 75]);
    conv::cpu::conv_bank_forward(&bank, &x, &w, &bb, &mut wy, &mut wam, 64).unwrap();
    let got = g.ctx.read(&y).unwrap();
    assert!(got.iter().zip(&wy).all(|(x, y)| (x - y).abs() < 1e-3), "conv differs on the hardware GPU");
}
