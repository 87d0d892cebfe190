fn main() { println!("{}", vdfp_gpu::mujoco_version()); }
