//! The launcher's own place: every thread of the process on one core, and back.

/// Every thread of this process pinned to `core` for as long as it lives, and each put back
/// on the cores it had when it is dropped: the launcher of a stack, so that it and whatever it
/// starts without a core of its own stay off the controller's core.
#[derive(Debug)]
pub struct ProcessPin {
    previous: Vec<(rustix::process::Pid, rustix::thread::CpuSet)>,
}

impl ProcessPin {
    /// Pins every thread of this process (`/proc/self/task`) to `core`; threads and child
    /// processes created later inherit it. A thread that refuses keeps its cores.
    pub fn to_core(core: usize) -> std::io::Result<Self> {
        let mut set = rustix::thread::CpuSet::new();
        set.set(core);
        let mut previous = Vec::new();
        for entry in std::fs::read_dir("/proc/self/task")? {
            let Some(tid) = entry?.file_name().to_str().and_then(|t| t.parse::<i32>().ok()) else { continue };
            let Some(pid) = rustix::process::Pid::from_raw(tid) else { continue };
            if let Ok(before) = rustix::thread::sched_getaffinity(Some(pid)) {
                if rustix::thread::sched_setaffinity(Some(pid), &set).is_ok() {
                    previous.push((pid, before));
                }
            }
        }
        if previous.is_empty() {
            return Err(std::io::Error::other(format!("no thread of this process could be pinned to core {core}")));
        }
        Ok(Self { previous })
    }
}

impl Drop for ProcessPin {
    fn drop(&mut self) {
        for (pid, set) in &self.previous {
            let _ = rustix::thread::sched_setaffinity(Some(*pid), set);
        }
    }
}
