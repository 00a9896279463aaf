//! [`MpiComm`]: the processes of an MPI job (cargo feature `mpi`), with the world
//! communicator's point-to-point messages.
//!
//! A receive polls (`MPI_Improbe`) and sleeps between polls instead of spinning, so that a
//! process waiting for rank 0's EM leaves the cores to it when ranks share a machine.

use std::cell::Cell;
use std::time::Duration;

use mpi::point_to_point::{Destination, MatchedReceiveVec, Source};
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::Tag;

use super::{Comm, CommError, Result};

/// The world of an MPI job; MPI is finalized when it is dropped.
pub struct MpiComm {
    _universe: mpi::environment::Universe,
    world: SimpleCommunicator,
    sent: Cell<u64>,
}

impl MpiComm {
    /// Initializes MPI.
    ///
    /// # Errors
    /// MPI was already initialized or cannot start.
    pub fn init() -> Result<Self> {
        let universe = mpi::initialize()
            .ok_or_else(|| CommError("MPI could not be initialized (or was already)".into()))?;
        let world = universe.world();
        Ok(Self {
            _universe: universe,
            world,
            sent: Cell::new(0),
        })
    }

    /// Ends every process of the job with `code` (after an error on this one), so that no
    /// process is left waiting for it.
    pub fn abort(&self, code: i32) -> ! {
        self.world.abort(code)
    }
}

impl Comm for MpiComm {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn size(&self) -> usize {
        self.world.size() as usize
    }
    fn send(&self, to: usize, tag: u16, data: &[u8]) -> Result<()> {
        self.sent.set(self.sent.get() + data.len() as u64);
        self.world
            .process_at_rank(to as i32)
            .send_with_tag(data, Tag::from(tag));
        Ok(())
    }
    fn recv(&self, from: usize, tag: u16) -> Result<Vec<u8>> {
        let p = self.world.process_at_rank(from as i32);
        let mut nap = Duration::from_micros(20);
        loop {
            if let Some(m) = p.immediate_matched_probe_with_tag(Tag::from(tag)) {
                let (v, _status) = m.matched_receive_vec::<u8>();
                return Ok(v);
            }
            std::thread::sleep(nap);
            nap = (nap * 2).min(Duration::from_millis(2));
        }
    }
    fn exchange(&self, partner: usize, tag: u16, data: &[u8]) -> Result<Vec<u8>> {
        self.sent.set(self.sent.get() + data.len() as u64);
        let p = self.world.process_at_rank(partner as i32);
        mpi::request::scope(|scope| {
            let req = p.immediate_send_with_tag(scope, data, Tag::from(tag));
            let got = self.recv(partner, tag);
            req.wait();
            got
        })
    }
    fn bytes_sent(&self) -> u64 {
        self.sent.get()
    }
}
