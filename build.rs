//! Adds the MuJoCo library folder (the one mujoco-rs links against, set in
//! .cargo/config.toml or by the user) as an rpath, so `vdfp-gpu`, the tests and
//! the benches find `libmujoco.so` at run time without LD_LIBRARY_PATH; and
//! embeds the git commit the binary is built from (`VDFP_GIT_COMMIT`, with
//! `-dirty` when tracked files differ from it), which every run's `run.json`
//! records.
fn main() {
    embed_git_commit();
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        let dir = std::fs::canonicalize(&dir).unwrap_or_else(|_| dir.into());
        if !dir.join("libmujoco.so").exists() && cfg!(target_os = "linux") {
            println!("cargo:warning=no libmujoco.so in {} (run scripts/setup.sh first)", dir.display());
        }
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}

fn embed_git_commit() {
    for path in [".git/HEAD", ".git/refs/heads", ".git/packed-refs", ".git/index"] {
        if std::path::Path::new(path).exists() {
            println!("cargo:rerun-if-changed={path}");
        }
    }
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = match git(&["rev-parse", "HEAD"]) {
        Some(hash) if !hash.is_empty() => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty { format!("{hash}-dirty") } else { hash }
        }
        _ => "unknown".to_string(),
    };
    println!("cargo:rustc-env=VDFP_GIT_COMMIT={commit}");
}
