//! Evaluation videos: `vdfp-gpu eval RUN --video FILE.mp4` renders each
//! evaluation step with MuJoCo's own renderer and encodes the frames with
//! ffmpeg (H.264 in MP4, or a GIF when the file name ends in `.gif`).
//!
//! Rendering is headless: mujoco-rs' renderer opens an offscreen OpenGL
//! context through EGL (Mesa's software renderer where there is no GPU;
//! `scripts/setup.sh` installs it and ffmpeg). The renderer draws its own
//! copy of the model, whose offscreen framebuffer is sized for the frames;
//! each frame copies the evaluated simulation's state into it. The camera
//! follows the robot's root body from the side.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use anyhow::{Context, Result, bail};
use mujoco_rs::prelude::MjvCamera;
use mujoco_rs::renderer::MjRenderer;

use crate::env::{Task, TaskKind, TaskParams};

/// Frame size and rate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VideoOptions {
    pub width: u32,
    pub height: u32,
    /// None: the task's control frequency (1 / its step's simulated time).
    pub fps: Option<f64>,
}

impl Default for VideoOptions {
    fn default() -> Self {
        VideoOptions { width: 480, height: 480, fps: None }
    }
}

/// MP4 (H.264) or GIF, by the file's extension.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Mp4,
    Gif,
}

/// Renders frames of a task and streams them to ffmpeg.
pub struct Recorder {
    task: Task,
    renderer: MjRenderer,
    ffmpeg: Child,
    input: Option<ChildStdin>,
    partial: PathBuf,
    file: PathBuf,
    frames: u64,
}

impl Recorder {
    /// Opens the renderer and the encoder for `file`.
    pub fn new(kind: TaskKind, params: TaskParams, file: &Path, options: VideoOptions) -> Result<Self> {
        let format = match file.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("mp4") => Format::Mp4,
            Some("gif") => Format::Gif,
            _ => bail!("--video {}: the file name must end in .mp4 (H.264) or .gif", file.display()),
        };
        let VideoOptions { width, height, fps } = options;
        if !(16..=4096).contains(&width) || !(16..=4096).contains(&height) {
            bail!("a video frame must be 16 to 4096 pixels each way, not {width}x{height}");
        }
        if format == Format::Mp4 && (width % 2 == 1 || height % 2 == 1) {
            bail!("H.264 needs an even width and height, not {width}x{height} (or write a .gif)");
        }
        let task = Task::for_rendering(kind, params, width, height)?;
        let fps = fps.unwrap_or(1.0 / task.dt());
        if !(fps.is_finite() && fps > 0.0 && fps <= 1000.0) {
            bail!("--fps must be above 0 and at most 1000, not {fps}");
        }
        let mut camera = MjvCamera::new_tracking(1);
        // From the side, a little above, far enough to see the whole robot.
        let extent = task.extent();
        camera.distance = (1.5 * extent).clamp(2.5, 4.0);
        camera.azimuth = 90.0;
        camera.elevation = -20.0;
        let renderer = MjRenderer::builder()
            .width(width)
            .height(height)
            .camera(camera)
            .build(task.model())
            .map_err(|e| {
                anyhow::anyhow!(
                    "cannot open MuJoCo's offscreen renderer ({e}): it needs EGL with OpenGL, e.g. Mesa's libegl-mesa0 and libgl1-mesa-dri (scripts/setup.sh installs them)"
                )
            })?;
        let partial = file.with_file_name(format!(
            ".{}.{}.partial.{}",
            file.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
            std::process::id(),
            if format == Format::Gif { "gif" } else { "mp4" }
        ));
        let mut cmd = Command::new("ffmpeg");
        cmd.args(["-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24"]).args([
            "-s",
            &format!("{width}x{height}"),
            "-r",
            &format!("{fps}"),
            "-i",
            "-",
        ]);
        match format {
            Format::Mp4 => {
                cmd.args(["-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "20", "-movflags", "+faststart"])
            }
            // One palette for the whole clip: far better colours than ffmpeg's default.
            Format::Gif => cmd.args(["-vf", "split[a][b];[a]palettegen[p];[b][p]paletteuse"]),
        };
        let mut ffmpeg =
            cmd.arg(&partial).stdin(Stdio::piped()).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().map_err(
                |e| match e.kind() {
                    std::io::ErrorKind::NotFound => {
                        anyhow::anyhow!(
                            "ffmpeg not found on PATH: videos are encoded with it (scripts/setup.sh installs it)"
                        )
                    }
                    _ => anyhow::anyhow!("starting ffmpeg: {e}"),
                },
            )?;
        let input = ffmpeg.stdin.take();
        Ok(Recorder { task, renderer, ffmpeg, input, partial, file: file.to_path_buf(), frames: 0 })
    }

    /// Renders `source`'s current state as the next frame.
    pub fn frame(&mut self, source: &Task) -> Result<()> {
        let (qpos, qvel) = source.state();
        self.task.reset_to(qpos, qvel)?;
        self.renderer.sync_data(self.task.data_mut()).map_err(|e| anyhow::anyhow!("rendering: {e}"))?;
        self.renderer.render().map_err(|e| anyhow::anyhow!("rendering: {e}"))?;
        let rgb = self.renderer.rgb_flat().context("the renderer gave no RGB image")?;
        let input = self.input.as_mut().expect("open until finish");
        if let Err(e) = input.write_all(rgb) {
            let _ = self.ffmpeg.kill();
            bail!("ffmpeg stopped taking frames ({e}){}", stderr_of(&mut self.ffmpeg));
        }
        self.frames += 1;
        Ok(())
    }

    /// Closes the encoder and moves the finished file into place; returns the frame count.
    pub fn finish(mut self) -> Result<u64> {
        drop(self.input.take());
        let status = self.ffmpeg.wait().context("waiting for ffmpeg")?;
        if !status.success() {
            let _ = std::fs::remove_file(&self.partial);
            bail!("ffmpeg failed ({status}){}", stderr_of(&mut self.ffmpeg));
        }
        std::fs::rename(&self.partial, &self.file).with_context(|| format!("writing {}", self.file.display()))?;
        Ok(self.frames)
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // An unfinished video (an error, a stop) leaves no partial file behind.
        if self.input.is_some() {
            drop(self.input.take());
            let _ = self.ffmpeg.kill();
            let _ = self.ffmpeg.wait();
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

fn stderr_of(child: &mut Child) -> String {
    let mut text = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut text);
    }
    if text.trim().is_empty() { String::new() } else { format!(": {}", text.trim()) }
}
