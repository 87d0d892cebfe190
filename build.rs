//! Adds the MuJoCo library folder (the one mujoco-rs links against, set in
//! .cargo/config.toml or by the user) as an rpath, so `vdfp-gpu`, the tests and
//! the benches find `libmujoco.so` at run time without LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        let dir = std::fs::canonicalize(&dir).unwrap_or_else(|_| dir.into());
        if !dir.join("libmujoco.so").exists() && cfg!(target_os = "linux") {
            println!(
                "cargo:warning=no libmujoco.so in {} (run scripts/setup.sh first)",
                dir.display()
            );
        }
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}
