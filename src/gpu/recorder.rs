//! Command buffers recorded ahead of use, on a helper thread. wgpu cannot
//! replay a command buffer, so every run of a program records its
//! dispatches again (about a microsecond each on the host). The loop runs
//! the same programs step after step, so after each submit the executor
//! asks for that program's next command buffer, which the helper records
//! while the GPU computes and the host waits for the action: the host's
//! own path is then a submit.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;

use crate::error::{Error, Result};
use crate::gpu::DispatchList;
use crate::gpu::program::Readback;

/// What is recorded: a program (its id), and the readback recorded after
/// it, if any (a tag naming the tensor; 0 for none).
pub type RecordKey = (u64, u64);

type Recorded = (RecordKey, std::result::Result<Vec<wgpu::CommandBuffer>, String>);

/// A job for the helper: what to record, and the readback to record after it.
type Job = (RecordKey, Arc<DispatchList>, Option<Readback>);

/// A helper thread that records [`DispatchList`]s into command buffers, keyed by program and readback.
pub struct Recorder {
    jobs: Option<Sender<Job>>,
    done: Receiver<Recorded>,
    /// Asked for and not yet received.
    pending: HashSet<RecordKey>,
    ready: HashMap<RecordKey, std::result::Result<Vec<wgpu::CommandBuffer>, String>>,
    thread: Option<JoinHandle<()>>,
}

impl Recorder {
    pub fn new(device: wgpu::Device) -> Self {
        let (jobs, job_rx) = channel::<Job>();
        let (done_tx, done) = channel::<Recorded>();
        let thread = std::thread::Builder::new()
            .name("wgpu recorder".into())
            .spawn(move || {
                for (id, list, readback) in job_rx {
                    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
                    let buffer = list.record_with(&device, readback.as_ref());
                    let recorded = match pollster::block_on(validation.pop()) {
                        Some(e) => Err(e.to_string()),
                        None => Ok(buffer),
                    };
                    if done_tx.send((id, recorded)).is_err() {
                        break;
                    }
                }
            })
            .expect("spawning the wgpu recorder thread");
        Recorder { jobs: Some(jobs), done, pending: HashSet::new(), ready: HashMap::new(), thread: Some(thread) }
    }

    /// Asks for the next command buffers of `id` (a program and its
    /// readback, recorded with `readback`): once, so a buffer asked for and
    /// not yet taken is not recorded twice.
    pub fn prepare(&mut self, id: RecordKey, list: &Arc<DispatchList>, readback: Option<&Readback>) {
        if self.pending.contains(&id) || self.ready.contains_key(&id) {
            return;
        }
        if let Some(jobs) = &self.jobs
            && jobs.send((id, Arc::clone(list), readback.cloned())).is_ok()
        {
            self.pending.insert(id);
        }
    }

    /// Program `id`'s command buffers if they were asked for, waiting for the
    /// helper where it is still recording them.
    pub fn take(&mut self, id: RecordKey) -> Result<Option<Vec<wgpu::CommandBuffer>>> {
        while !self.ready.contains_key(&id) && self.pending.contains(&id) {
            let Ok((got, recorded)) = self.done.recv() else {
                // The helper is gone: record inline from now on.
                self.pending.clear();
                self.jobs = None;
                return Ok(None);
            };
            self.pending.remove(&got);
            self.ready.insert(got, recorded);
        }
        match self.ready.remove(&id) {
            None => Ok(None),
            Some(Ok(buffer)) => Ok(Some(buffer)),
            Some(Err(message)) => Err(Error::Gpu { context: "recording a program ahead".into(), message }),
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // Closing the job channel ends the helper's loop.
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}
