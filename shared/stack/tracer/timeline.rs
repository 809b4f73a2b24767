//! One core's kernel timeline around a miss, from tracefs's text lines, and its verdict: who
//! held the core while the controller was runnable, how late its timer woke it, how long the
//! core was silent, and the interrupts in the window.

use std::collections::BTreeMap;

use finstack_data::attribution::{TraceHolder, TraceVerdict};

/// One line of `trace_pipe`, as kept in the rolling window.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TraceLine {
    /// CLOCK_MONOTONIC ns (`trace_clock` = `mono`; the text has µs).
    pub ts_ns: u64,
    /// The CPU it was recorded on.
    pub cpu: u32,
    /// The line as the kernel wrote it.
    pub text: String,
}

impl TraceLine {
    /// Parses the CPU and time stamp of a `trace_pipe` line
    /// (`<comm>-<pid> [001] d.h2. 45364.868010: <event>: <fields>`); `None` for anything else
    /// (comments, lost-event notices).
    pub fn parse(text: &str) -> Option<Self> {
        let open = text.find(" [")?;
        let close = open + 2 + text[open + 2..].find(']')?;
        let cpu: u32 = text[open + 2..close].trim().parse().ok()?;
        let rest = text[close + 1..].trim_start();
        let (_flags, rest) = rest.split_once(' ')?;
        let (ts, _) = rest.trim_start().split_once(": ")?;
        let (s, us) = ts.split_once('.')?;
        let ts_ns = s.parse::<u64>().ok()? * 1_000_000_000 + us.parse::<u64>().ok()? * 1000;
        Some(Self { ts_ns, cpu, text: text.to_string() })
    }

    /// The event's name and its fields.
    fn event(&self) -> Option<(&str, &str)> {
        let close = self.text.find("] ")?;
        let rest = &self.text[close + 2..];
        let (_, after_ts) = rest.split_once(": ")?;
        Some(after_ts.split_once(": ").unwrap_or((after_ts, "")))
    }
}

/// `key=value` of an event's fields (values end at a space).
fn field<'a>(fields: &'a str, key: &str) -> Option<&'a str> {
    let mut from = 0;
    while let Some(i) = fields[from..].find(key) {
        let at = from + i;
        let before_ok = at == 0 || fields.as_bytes()[at - 1] == b' ';
        let value = &fields[at + key.len()..];
        if before_ok && value.starts_with('=') {
            return Some(value[1..].split(' ').next().unwrap_or(""));
        }
        from = at + key.len();
    }
    None
}

/// The verdict-relevant facts of one window, and the verdict.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WindowAnalysis {
    /// Time each task was current on the core while the controller was runnable, ns.
    pub held_while_runnable: BTreeMap<(String, u32), u64>,
    /// Time each task was current on the core in the window, ns.
    pub current: BTreeMap<(String, u32), u64>,
    /// Interrupt handlers (hard and soft) in the window, ns.
    pub interrupts_ns: u64,
    /// The controller's first wake-up in the window after the release, ns after it.
    pub woken_after_ns: Option<u64>,
    /// The longest stretch without any event on the core, ns, and where it ended.
    pub silence_ns: u64,
    /// Lines of the core in the window.
    pub lines: usize,
}

/// Whether `comm` is a process of the stack's own: the launcher (`finstack`) and every
/// `fin-*` process. The controller itself is the thread being judged, not a holder.
pub fn is_own_process(comm: &str) -> bool {
    comm.starts_with("finstack") || comm.starts_with("fin-")
}

/// The idle task of a core (`swapper/<n>`, pid 0).
fn is_idle(pid: u32) -> bool {
    pid == 0
}

/// Analyses core `core`'s `lines` (all of the core's lines up to `to_ns`, in time order) over
/// `[from_ns, to_ns]`, for the thread named `controller` released at `release_ns`.
pub fn analyse(lines: &[&TraceLine], from_ns: u64, to_ns: u64, release_ns: u64, controller: &str) -> WindowAnalysis {
    let mut a = WindowAnalysis::default();
    // who is current when the window opens: the last switch before it
    let mut current: Option<(String, u32)> = None;
    let mut runnable = false;
    let mut irq_depth = 0u32;
    let mut irq_since = 0u64;
    let mut last_ts = from_ns;
    for l in lines.iter().filter(|l| l.ts_ns < from_ns) {
        if let Some(("sched_switch", f)) = l.event() {
            current = next_task(f);
            runnable =
                field(f, "prev_comm") == Some(controller) && field(f, "prev_state").is_some_and(|s| s.starts_with('R'));
        }
        if let Some(("sched_wakeup", f)) = l.event() {
            runnable |= field(f, "comm") == Some(controller);
        }
    }
    for l in lines.iter().filter(|l| l.ts_ns >= from_ns && l.ts_ns <= to_ns) {
        a.lines += 1;
        let dt = l.ts_ns.saturating_sub(last_ts);
        a.silence_ns = a.silence_ns.max(dt);
        if let Some(task) = &current {
            *a.current.entry(task.clone()).or_insert(0) += dt;
            if runnable && task.0 != controller {
                *a.held_while_runnable.entry(task.clone()).or_insert(0) += dt;
            }
        }
        last_ts = l.ts_ns;
        let Some((event, f)) = l.event() else { continue };
        match event {
            "sched_switch" => {
                let prev_is_controller = field(f, "prev_comm") == Some(controller);
                current = next_task(f);
                if current.as_ref().is_some_and(|t| t.0 == controller) {
                    runnable = false;
                } else if prev_is_controller {
                    runnable = field(f, "prev_state").is_some_and(|s| s.starts_with('R'));
                }
            }
            "sched_wakeup" | "sched_waking" if field(f, "comm") == Some(controller) => {
                runnable = true;
                if l.ts_ns >= release_ns && a.woken_after_ns.is_none() {
                    a.woken_after_ns = Some(l.ts_ns - release_ns);
                }
            }
            "irq_handler_entry" | "softirq_entry" => {
                if irq_depth == 0 {
                    irq_since = l.ts_ns;
                }
                irq_depth += 1;
            }
            "irq_handler_exit" | "softirq_exit" if irq_depth > 0 => {
                irq_depth -= 1;
                if irq_depth == 0 {
                    a.interrupts_ns += l.ts_ns - irq_since;
                }
            }
            _ => {}
        }
    }
    let tail = to_ns.saturating_sub(last_ts);
    a.silence_ns = a.silence_ns.max(tail);
    if let Some(task) = &current {
        *a.current.entry(task.clone()).or_insert(0) += tail;
        if runnable && task.0 != controller {
            *a.held_while_runnable.entry(task.clone()).or_insert(0) += tail;
        }
    }
    a
}

fn next_task(fields: &str) -> Option<(String, u32)> {
    let comm = fields.split("next_comm=").nth(1)?.split(" next_pid=").next()?;
    let pid = field(fields, "next_pid")?.parse().ok()?;
    Some((comm.to_string(), pid))
}

impl WindowAnalysis {
    /// The verdict for miss `k` on `core` of the thread `controller`.
    /// The verdict names the holder when it held the core at least [`HOLDER_MIN_NS`] and at
    /// least as long as the timer was late; else the late timer and the core's silence.
    pub fn verdict(&self, k: u64, core: u32, controller: &str) -> TraceVerdict {
        let ms = |ns: u64| ns as f64 / 1e6;
        let holder = self
            .held_while_runnable
            .iter()
            .filter(|((_, pid), _)| !is_idle(*pid))
            .max_by_key(|(_, &ns)| ns)
            .map(|((comm, pid), &ns)| TraceHolder { comm: comm.clone(), pid: *pid, own: is_own_process(comm), ns });
        let irq = if self.interrupts_ns > 0 {
            format!("; interrupts {:.3} ms", ms(self.interrupts_ns))
        } else {
            String::new()
        };
        let held = holder.as_ref().map_or(0, |h| h.ns);
        let woken_late = self.woken_after_ns.unwrap_or(0);
        let text = if self.lines == 0 {
            format!("core {core} recorded no event in the window: the vCPU was not running, or the trace lost it")
        } else if let Some(h) = holder.as_ref().filter(|h| h.ns >= HOLDER_MIN_NS && h.ns >= woken_late) {
            let whose = if h.own { " (a process of the stack's own)" } else { "" };
            format!(
                "core {core} ran {} ({}){whose} for {:.3} ms while {controller} was runnable{irq}",
                h.comm,
                h.pid,
                ms(h.ns)
            )
        } else if woken_late >= LATE_WAKE_NS {
            format!(
                "{controller}'s timer woke it {:.3} ms after the release; core {core}'s longest silence (no event at all) {:.3} ms; then held off {:.3} ms{irq}",
                ms(woken_late),
                ms(self.silence_ns),
                ms(held)
            )
        } else {
            format!(
                "{controller} was not held off by a task; core {core}'s longest silence {:.3} ms{irq}",
                ms(self.silence_ns)
            )
        };
        TraceVerdict { k, core, verdict: text, holder, interrupts_ns: self.interrupts_ns, silence_ns: self.silence_ns }
    }
}

/// A holder named in a verdict held the core at least this long (shorter: the ordinary
/// switches of a wake-up).
const HOLDER_MIN_NS: u64 = 20_000;
/// A wake-up this late after the release is called late in a verdict.
const LATE_WAKE_NS: u64 = 100_000;

#[cfg(test)]
mod tests {
    use super::*;

    fn line(s: &str) -> TraceLine {
        TraceLine::parse(s).unwrap_or_else(|| panic!("parses: {s}"))
    }

    #[test]
    fn a_trace_pipe_line_gives_its_cpu_and_time() {
        let l = line("          <idle>-0       [001] d..2. 45364.865712: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=bash next_pid=13256 next_prio=120");
        assert_eq!((l.cpu, l.ts_ns), (1, 45_364_865_712_000));
        assert_eq!(l.event().map(|e| e.0), Some("sched_switch"));
        assert_eq!(next_task(l.event().unwrap().1), Some(("bash".to_string(), 13256)));
        assert!(TraceLine::parse("# tracer: nop").is_none());
    }

    #[test]
    fn the_task_current_while_the_controller_was_runnable_is_named() {
        // the controller is woken at 10.000100, but a hog is current until 10.040100
        let lines = [
            line("  hog-core1-900   [001] d..2. 10.000000: sched_switch: prev_comm=fin-controller prev_pid=77 prev_prio=19 prev_state=S ==> next_comm=hog-core1 next_pid=900 next_prio=9"),
            line("  hog-core1-900   [001] d.h2. 10.000100: sched_wakeup: comm=fin-controller pid=77 prio=19 target_cpu=001"),
            line("  hog-core1-900   [001] d.h1. 10.020000: irq_handler_entry: irq=36 name=virtio2-req.0"),
            line("  hog-core1-900   [001] d.h1. 10.020010: irq_handler_exit: irq=36 ret=handled"),
            line("  hog-core1-900   [001] d..2. 10.040100: sched_switch: prev_comm=hog-core1 prev_pid=900 prev_prio=9 prev_state=S ==> next_comm=fin-controller next_pid=77 next_prio=19"),
        ];
        let refs: Vec<&TraceLine> = lines.iter().collect();
        let release = 10_000_100_000;
        let a = analyse(&refs, release - 1_000_000, release + 40_100_000, release, "fin-controller");
        let v = a.verdict(5, 1, "fin-controller");
        let h = v.holder.as_ref().expect("a holder");
        assert_eq!((h.comm.as_str(), h.pid, h.own), ("hog-core1", 900, false));
        assert!((39_900_000..=40_100_000).contains(&h.ns), "{h:?}");
        assert_eq!(v.interrupts_ns, 10_000);
        assert!(v.verdict.starts_with("core 1 ran hog-core1 (900) for 40.0"), "{}", v.verdict);
        assert!(is_own_process("finstack") && is_own_process("fin-logger") && !is_own_process("kworker/u8:3"));
    }
}
