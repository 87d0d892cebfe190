//! The binary's commands as a user runs them.

use std::process::Command;

fn vdfp(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu")).args(args).output().expect("run vdfp-gpu");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

#[test]
fn info_lists_adapters_and_the_auto_choice() {
    let (ok, out, err) = vdfp(&["info"]);
    assert!(ok, "{err}");
    assert!(out.contains("MuJoCo 3.17.0"), "{out}");
    assert!(out.contains("--device auto"), "{out}");
    // CI installs lavapipe: the CPU adapter must be listed and resolvable.
    assert!(out.contains("type Cpu"), "{out}");
    assert!(!out.contains("--device cpu-adapter -> unavailable"), "{out}");
}

#[test]
fn bench_kernels_prints_a_table_for_each_executor() {
    let (ok, out, err) = vdfp(&["bench", "kernels", "--quick", "--budget-ms", "1"]);
    assert!(ok, "{err}");
    for kernel in ["dense_forward", "conv_bank_forward", "conv_bank_backward_filter", "adam", "highway_forward"] {
        assert!(out.contains(&format!("| {kernel} |")), "{kernel} missing:\n{out}");
    }
    assert!(out.contains("native CPU twin") && out.contains("llvmpipe"), "{out}");
    assert!(out.contains("GFLOP/s"));
}

#[test]
fn unknown_device_is_a_clear_error() {
    let (ok, _, err) = vdfp(&["bench", "kernels", "--device", "tpu"]);
    assert!(!ok);
    assert!(err.contains("unknown --device \"tpu\""), "{err}");
    let (ok, _, err) = vdfp(&["bench", "kernels", "--budget-ms", "0"]);
    assert!(!ok && err.contains("budget-ms"), "{err}");
}

#[test]
fn train_says_it_is_not_built_yet() {
    let (ok, _, err) = vdfp(&["train"]);
    assert!(!ok);
    assert!(err.contains("not built yet"), "{err}");
}
