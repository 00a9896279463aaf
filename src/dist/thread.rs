//! [`ThreadComm`]: the processes of a distributed run as threads of one process, for tests
//! and for checking the collectives without an MPI installation.

use std::collections::VecDeque;
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Mutex;
use std::time::Duration;

use super::{Comm, CommError, Result};

type Msg = (u16, Vec<u8>);

/// One of `size` threads exchanging messages over channels.
pub struct ThreadComm {
    rank: usize,
    size: usize,
    to: Vec<Sender<Msg>>,
    from: Vec<Mutex<(Receiver<Msg>, VecDeque<Msg>)>>,
    sent: std::sync::atomic::AtomicU64,
}

/// How long a receive waits before it calls the run deadlocked.
const TIMEOUT: Duration = Duration::from_secs(120);

impl ThreadComm {
    /// Runs `f` on `size` threads, each with its communicator; returns their results in
    /// rank order.
    ///
    /// # Panics
    /// When a thread panics (the panic is passed on).
    pub fn run<T: Send>(size: usize, f: impl Fn(&ThreadComm) -> T + Sync) -> Vec<T> {
        // senders[from][to], receivers[to][from]
        let mut senders: Vec<Vec<Option<Sender<Msg>>>> = (0..size)
            .map(|_| (0..size).map(|_| None).collect())
            .collect();
        let mut receivers: Vec<Vec<Option<Receiver<Msg>>>> = (0..size)
            .map(|_| (0..size).map(|_| None).collect())
            .collect();
        for (from, row) in senders.iter_mut().enumerate() {
            for (to, slot) in row.iter_mut().enumerate() {
                let (tx, rx) = channel();
                *slot = Some(tx);
                receivers[to][from] = Some(rx);
            }
        }
        let comms: Vec<ThreadComm> = senders
            .into_iter()
            .zip(receivers)
            .enumerate()
            .map(|(rank, (tx, rx))| ThreadComm {
                rank,
                size,
                to: tx.into_iter().map(|t| t.expect("every pair")).collect(),
                from: rx
                    .into_iter()
                    .map(|r| Mutex::new((r.expect("every pair"), VecDeque::new())))
                    .collect(),
                sent: Default::default(),
            })
            .collect();
        std::thread::scope(|s| {
            let handles: Vec<_> = comms.iter().map(|c| s.spawn(|| f(c))).collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        })
    }
}

impl Comm for ThreadComm {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn send(&self, to: usize, tag: u16, data: &[u8]) -> Result<()> {
        let tx = self
            .to
            .get(to)
            .ok_or_else(|| CommError(format!("no process {to}")))?;
        self.sent
            .fetch_add(data.len() as u64, std::sync::atomic::Ordering::Relaxed);
        tx.send((tag, data.to_vec()))
            .map_err(|_| CommError(format!("process {to} is gone")))
    }
    fn recv(&self, from: usize, tag: u16) -> Result<Vec<u8>> {
        let slot = self
            .from
            .get(from)
            .ok_or_else(|| CommError(format!("no process {from}")))?;
        let mut g = slot
            .lock()
            .map_err(|_| CommError("a receiving thread panicked".into()))?;
        let (rx, pending) = &mut *g;
        if let Some(i) = pending.iter().position(|(t, _)| *t == tag) {
            return Ok(pending.remove(i).expect("found").1);
        }
        loop {
            match rx.recv_timeout(TIMEOUT) {
                Ok((t, d)) if t == tag => return Ok(d),
                Ok(m) => pending.push_back(m),
                Err(_) => {
                    return Err(CommError(format!(
                        "process {} waited {} s for process {from} (tag {tag})",
                        self.rank,
                        TIMEOUT.as_secs()
                    )))
                }
            }
        }
    }
    fn exchange(&self, partner: usize, tag: u16, data: &[u8]) -> Result<Vec<u8>> {
        // Channel sends never block, so send first, then receive.
        self.send(partner, tag, data)?;
        self.recv(partner, tag)
    }
    fn bytes_sent(&self) -> u64 {
        self.sent.load(std::sync::atomic::Ordering::Relaxed)
    }
}
