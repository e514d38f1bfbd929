//! The [`CanBus`] conformance suite: what every back-end must do to pass for a CAN wire, written
//! once and run for each (docs/design.md, after iceoryx2's conformance tests). The hal's cycle
//! and the simulator are written against these behaviours, not against one back-end's quirks.
//!
//! Each behaviour is a public generic function; [`run_all`] runs them all. They take a factory
//! `new_bus` that creates a fresh bus and returns an *opener*: every call of the opener gives one
//! more endpoint on that bus. An opener rather than a ready-made pair, because one behaviour sends
//! from another thread and the shared-memory endpoints cannot move between threads (iceoryx2's
//! `ipc` ports are `!Send`): that thread opens its own endpoint.
//!
//! Timing is asserted only from below (a deadline was not cut short), never from above, since
//! upper bounds flake on loaded machines. A call that blocks instead of returning is caught by a
//! watchdog that aborts the test process with a message after [`WATCHDOG_S`] seconds.
//!
//! A SocketCAN run needs the interface to itself: frames from other programs on it would break
//! the "idle bus" and ordering behaviours.

use super::{BusSet, CanBus};
use crate::frame::CanFrame;
use ipc_types::monotonic_ns;
use std::sync::mpsc;
use std::time::Duration;

/// Seconds after which a behaviour that has not finished is taken to be blocked.
pub const WATCHDOG_S: u64 = 30;
/// How long a behaviour waits for a frame that should arrive before it fails, s.
const ARRIVAL_TIMEOUT_S: u64 = 5;

/// Aborts the process if dropped later than [`WATCHDOG_S`] after arming: a blocking call would
/// otherwise hang the test run instead of failing it.
struct Watchdog(Option<mpsc::Sender<()>>);

impl Watchdog {
    fn arm(behaviour: &'static str) -> Self {
        let (tx, rx) = mpsc::channel::<()>();
        std::thread::spawn(move || {
            if let Err(mpsc::RecvTimeoutError::Timeout) =
                rx.recv_timeout(Duration::from_secs(WATCHDOG_S))
            {
                eprintln!(
                    "bus conformance: `{behaviour}` still running after {WATCHDOG_S} s; a bus \
                     call blocked"
                );
                std::process::abort();
            }
        });
        Watchdog(Some(tx))
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        if let Some(tx) = self.0.take() {
            let _ = tx.send(());
        }
    }
}

/// Sends one frame as a batch of its own: send, then flush.
fn send<B: CanBus>(bus: &mut B, f: &CanFrame) {
    bus.send(f)
        .unwrap_or_else(|e| panic!("{}: send of {f:?} failed: {e}", bus.interface()));
    bus.flush()
        .unwrap_or_else(|e| panic!("{}: flush failed: {e}", bus.interface()));
}

/// The next frame on `bus`, failing the behaviour if none arrives within
/// [`ARRIVAL_TIMEOUT_S`].
fn recv_one<B: CanBus>(bus: &mut B, expecting: &str) -> CanFrame {
    let deadline = monotonic_ns() + ARRIVAL_TIMEOUT_S * 1_000_000_000;
    loop {
        match bus.try_recv() {
            Ok(Some(f)) => return f,
            Ok(None) if monotonic_ns() < deadline => std::thread::sleep(Duration::from_millis(1)),
            Ok(None) => panic!(
                "{}: no frame within {ARRIVAL_TIMEOUT_S} s, expected {expecting}",
                bus.interface()
            ),
            Err(e) => panic!("{}: try_recv failed: {e}", bus.interface()),
        }
    }
}

fn assert_idle<B: CanBus>(bus: &mut B, why: &str) {
    match bus.try_recv() {
        Ok(None) => {}
        other => panic!(
            "{}: expected no frame ({why}), got {other:?}",
            bus.interface()
        ),
    }
}

/// Standard, extended (also one with an id below 0x800, which must stay extended) and remote
/// frames sent on A arrive on B with id, length, data and flags unchanged, in both directions.
pub fn frame_arrives_intact<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("frame_arrives_intact");
    let open = new_bus();
    let (mut a, mut b) = (open(), open());
    let frames = [
        CanFrame::from_parts(0x123, &[1, 2, 3, 4, 5, 6, 7, 0xFF], false, false),
        CanFrame::from_parts(0x1ABC_DEF0, &[9, 8, 7, 6, 5], true, false),
        CanFrame::from_parts(0x005, &[0x55], true, false),
        CanFrame::from_parts(0x7FF, &[0; 4], false, true),
        CanFrame::from_parts(0x1FFF_FFFF, &[0; 8], true, true),
    ];
    for f in &frames {
        send(&mut a, f);
        assert_eq!(&recv_one(&mut b, "the frame A sent"), f, "A → B");
    }
    send(&mut b, &frames[0]);
    assert_eq!(recv_one(&mut a, "the frame B sent"), frames[0], "B → A");
}

/// Frames arrive in the order they were sent.
pub fn frames_arrive_in_send_order<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("frames_arrive_in_send_order");
    let open = new_bus();
    let (mut a, mut b) = (open(), open());
    const N: u32 = 64;
    for i in 0..N {
        send(
            &mut a,
            &CanFrame::from_parts(0x100 + i, &i.to_le_bytes(), false, false),
        );
    }
    for i in 0..N {
        let f = recv_one(&mut b, "the next frame in send order");
        assert_eq!(
            f,
            CanFrame::from_parts(0x100 + i, &i.to_le_bytes(), false, false),
            "frame {i}"
        );
    }
    assert_idle(&mut b, "all sent frames were received");
}

/// An endpoint never receives the frames it sent itself (SocketCAN's default), while it does
/// receive the others'.
pub fn endpoint_never_receives_its_own_frames<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("endpoint_never_receives_its_own_frames");
    let open = new_bus();
    let (mut a, mut b) = (open(), open());
    let own = CanFrame::from_parts(0x10, &[1], false, false);
    let other = CanFrame::from_parts(0x20, &[2], false, false);
    send(&mut a, &own);
    // B has it, so it has been delivered to every endpoint it will ever reach.
    assert_eq!(recv_one(&mut b, "A's frame"), own);
    send(&mut b, &other);
    // Were A's own frame queued for A, it would come first.
    assert_eq!(recv_one(&mut a, "B's frame"), other);
    assert_idle(&mut a, "its own frame must not come back");
    assert_idle(&mut b, "its own frame must not come back");
}

/// `try_recv` on a bus nobody sends on returns `None`, repeatedly, without blocking.
pub fn try_recv_on_an_idle_bus_returns_none<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("try_recv_on_an_idle_bus_returns_none");
    let open = new_bus();
    let (mut a, mut b) = (open(), open());
    for _ in 0..100 {
        assert_idle(&mut a, "idle bus");
        assert_idle(&mut b, "idle bus");
    }
}

/// Payloads of 0 to 8 bytes arrive with their length, and the bytes beyond it are zero.
pub fn payloads_of_zero_to_eight_bytes_arrive_intact<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("payloads_of_zero_to_eight_bytes_arrive_intact");
    let open = new_bus();
    let (mut a, mut b) = (open(), open());
    let bytes = [0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77, 0x88];
    for n in 0..=8usize {
        let f = CanFrame::from_parts(0x200 + n as u32, &bytes[..n], false, false);
        send(&mut a, &f);
        let got = recv_one(&mut b, "a frame of every length");
        assert_eq!(got, f, "{n} bytes");
        assert_eq!(got.payload(), &bytes[..n]);
    }
}

/// [`BusSet::recv_until`] on an idle bus returns `None` once the deadline has passed, and not
/// before it.
pub fn recv_until_returns_none_at_the_deadline<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("recv_until_returns_none_at_the_deadline");
    let open = new_bus();
    let _a = open();
    let mut set = BusSet::new(vec![open()]);
    for wait_ns in [0, 20_000_000, 50_000_000] {
        let deadline = monotonic_ns() + wait_ns;
        let r = set.recv_until(deadline);
        let returned = monotonic_ns();
        assert!(
            matches!(r, Ok(None)),
            "idle bus, {wait_ns} ns deadline: {r:?}"
        );
        assert!(
            returned >= deadline,
            "recv_until returned {} ns before its deadline",
            deadline - returned
        );
    }
}

/// [`BusSet::recv_until`] waiting on B wakes up for a frame sent from another thread while it
/// waits, well before its deadline (the wake-up descriptor fired; the deadline is generous, so
/// this is no timing bound).
pub fn recv_until_wakes_for_a_frame_from_another_thread<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("recv_until_wakes_for_a_frame_from_another_thread");
    let open = new_bus();
    let mut set = BusSet::new(vec![open()]);
    let f = CanFrame::from_parts(0x321, &[4, 3, 2, 1], false, false);
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (done_tx, done_rx) = mpsc::channel::<()>();
    let sender = std::thread::spawn(move || {
        let mut a = open();
        ready_tx.send(()).unwrap();
        // Let the main thread get into its wait first.
        std::thread::sleep(Duration::from_millis(100));
        send(&mut a, &f);
        // Keep the endpoint until the frame was taken: a shared-memory sender owns its samples.
        let _ = done_rx.recv_timeout(Duration::from_secs(WATCHDOG_S));
    });
    ready_rx.recv().expect("sender thread opened its endpoint");
    let deadline = monotonic_ns() + 10 * 1_000_000_000;
    let r = set.recv_until(deadline);
    let returned = monotonic_ns();
    let _ = done_tx.send(());
    sender.join().expect("sender thread");
    assert_eq!(r, Ok(Some((0, f))));
    assert!(
        returned < deadline,
        "recv_until only returned at its deadline: the frame did not wake it"
    );
}

/// A batch of frames sent back to back and flushed once wakes an endpoint waiting in
/// [`BusSet::recv_until`] on another thread, and the whole batch arrives, in order (the hal sends
/// a cycle's commands this way, the plant its replies).
pub fn a_flushed_batch_wakes_a_waiter_and_arrives_whole<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("a_flushed_batch_wakes_a_waiter_and_arrives_whole");
    let open = new_bus();
    let mut set = BusSet::new(vec![open()]);
    let batch: Vec<CanFrame> = (0..6u8)
        .map(|k| CanFrame::from_parts(0x40 + u32::from(k), &[k; 8], false, false))
        .collect();
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (done_tx, done_rx) = mpsc::channel::<()>();
    let to_send = batch.clone();
    let sender = std::thread::spawn(move || {
        let mut a = open();
        ready_tx.send(()).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        for f in &to_send {
            a.send(f).expect("send");
        }
        a.flush().expect("flush");
        let _ = done_rx.recv_timeout(Duration::from_secs(WATCHDOG_S));
    });
    ready_rx.recv().expect("sender thread opened its endpoint");
    let deadline = monotonic_ns() + 10 * 1_000_000_000;
    let mut got = Vec::new();
    while got.len() < batch.len() {
        match set.recv_until(deadline) {
            Ok(Some((0, f))) => got.push(f),
            other => {
                let _ = done_tx.send(());
                panic!(
                    "waiting for the batch: {other:?} after {} frames",
                    got.len()
                );
            }
        }
    }
    let _ = done_tx.send(());
    sender.join().expect("sender thread");
    assert_eq!(got, batch);
}

/// A third endpoint receives the frames of both others, and each of those receives the other's:
/// the bus is a broadcast medium, not a point-to-point link.
pub fn third_endpoint_sees_frames_from_both_others<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    let _w = Watchdog::arm("third_endpoint_sees_frames_from_both_others");
    let open = new_bus();
    let (mut a, mut b, mut c) = (open(), open(), open());
    let fa = CanFrame::from_parts(0x0A, &[0xA], false, false);
    let fb = CanFrame::from_parts(0x0B, &[0xB], false, false);
    send(&mut a, &fa);
    send(&mut b, &fb);
    let mut seen = [
        recv_one(&mut c, "A's or B's frame"),
        recv_one(&mut c, "A's or B's frame"),
    ];
    // Order between two senders is arbitration's business, not the bus contract's.
    seen.sort_by_key(|f| f.id);
    assert_eq!(seen, [fa, fb]);
    assert_eq!(recv_one(&mut a, "B's frame"), fb);
    assert_eq!(recv_one(&mut b, "A's frame"), fa);
    assert_idle(&mut c, "both frames were received");
}

/// Runs every behaviour of the suite, each on a fresh bus from `new_bus`.
pub fn run_all<B, O>(mut new_bus: impl FnMut() -> O)
where
    B: CanBus,
    O: Fn() -> B + Send + 'static,
{
    frame_arrives_intact(&mut new_bus);
    frames_arrive_in_send_order(&mut new_bus);
    endpoint_never_receives_its_own_frames(&mut new_bus);
    try_recv_on_an_idle_bus_returns_none(&mut new_bus);
    payloads_of_zero_to_eight_bytes_arrive_intact(&mut new_bus);
    recv_until_returns_none_at_the_deadline(&mut new_bus);
    recv_until_wakes_for_a_frame_from_another_thread(&mut new_bus);
    a_flushed_batch_wakes_a_waiter_and_arrives_whole(&mut new_bus);
    third_endpoint_sees_frames_from_both_others(&mut new_bus);
}

#[cfg(test)]
mod tests {
    use super::super::shm::ShmBus;
    use super::super::socketcan::SocketCanBus;
    use super::*;
    use std::sync::atomic::{AtomicU32, Ordering};

    /// `<prefix><pid>_<n>`: unique across the test threads of this process and across
    /// concurrent test processes, and within the 32-byte instance name limit.
    fn unique(prefix: &str) -> String {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        format!("{prefix}{}_{n}", std::process::id())
    }

    #[test]
    fn shm_bus_passes_the_conformance_suite() {
        let instance = unique("conf");
        struct RemoveRings(String);
        impl Drop for RemoveRings {
            fn drop(&mut self) {
                ipc_types::ring::remove_rings(&self.0);
                for f in ipc_types::services::global_mgmt_files(&self.0) {
                    let _ = std::fs::remove_file(f);
                }
            }
        }
        let _cleanup = RemoveRings(instance.clone());
        run_all(|| {
            let interface = format!("shm:conf_{}", unique(""));
            let instance = instance.clone();
            move || ShmBus::open(&interface, &instance).unwrap_or_else(|e| panic!("{e}"))
        });
    }

    #[test]
    fn socketcan_bus_passes_the_conformance_suite_on_vcan0() {
        if !std::path::Path::new("/sys/class/net/vcan0").exists() {
            println!(
                "skipped SocketCAN conformance: no vcan0 (kernel without CAN, docs/vcan-vm.md); \
                 run it under scripts/vcan-vm"
            );
            return;
        }
        run_all(|| || SocketCanBus::open("vcan0").unwrap_or_else(|e| panic!("{e}")));
    }
}
