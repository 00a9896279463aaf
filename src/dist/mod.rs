//! Distributed runs: a volume split into z-slabs over the processes of an MPI job, fitted
//! with one reduction per streamed pass and rendered sort-last.
//!
//! How it works: [`Comm`] is the point-to-point layer (MPI under the cargo feature `mpi`,
//! [`ThreadComm`] in one process for tests, [`Solo`] for one process). The collectives on top
//! of it ([`broadcast`], [`all_reduce_f64`], [`all_reduce_u64`], [`all_gather`]) are binomial
//! trees that combine partial results in a fixed order, so a run is deterministic for a given
//! number of processes; the histogram of a fit is summed exactly (64-bit fixed point), so the
//! model does not depend on that number at all ([`CommReduce`] implements the streamed
//! passes' `features::stream::Reduce`). [`own_layers`] splits the layers into balanced slabs
//! on brick boundaries; [`fit`] and [`render`] are the distributed fit and frame;
//! [`composite`] is the binary-swap compositing of the partial images.
//!
//! Every process streams only its own layers (plus ghost layers) from the file, so the
//! memory of each is that of its slab; rank 0 fits on the reduced histogram, writes the
//! files and prints.

pub mod composite;
pub mod em;
pub mod fit;
#[cfg(feature = "mpi")]
pub mod mpi;
pub mod render;
pub mod series;
mod thread;

pub use thread::ThreadComm;

use crate::features::stream::Reduce;
use crate::features::FeatureError;

/// A failed exchange between processes.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct CommError(pub String);

impl From<CommError> for FeatureError {
    fn from(e: CommError) -> Self {
        FeatureError::Comm(e.0)
    }
}

/// Result of the exchanges.
pub type Result<T> = std::result::Result<T, CommError>;

/// Point-to-point messages between the processes of a run, numbered 0..size.
///
/// Messages between one pair with one tag arrive in the order they were sent.
pub trait Comm {
    /// This process's number.
    fn rank(&self) -> usize;
    /// Number of processes.
    fn size(&self) -> usize;
    /// Sends `data` to process `to`.
    ///
    /// # Errors
    /// A process that is gone.
    fn send(&self, to: usize, tag: u16, data: &[u8]) -> Result<()>;
    /// Receives the next message from `from` with `tag`.
    ///
    /// # Errors
    /// A process that is gone.
    fn recv(&self, from: usize, tag: u16) -> Result<Vec<u8>>;
    /// Sends `data` to `partner` while receiving its message (both call this).
    ///
    /// # Errors
    /// A process that is gone.
    fn exchange(&self, partner: usize, tag: u16, data: &[u8]) -> Result<Vec<u8>>;
    /// Bytes this process has sent so far.
    fn bytes_sent(&self) -> u64;
}

/// Tags of the collectives (one per kind, so that none takes another's message).
mod tags {
    pub const BCAST: u16 = 1;
    pub const REDUCE: u16 = 2;
    pub const GATHER: u16 = 3;
    pub const SWAP: u16 = 4;
    pub const FOLD: u16 = 5;
    pub const COLLECT: u16 = 6;
    pub const HAND_ON: u16 = 7;
}

/// One process: every collective is the identity.
#[derive(Debug, Default)]
pub struct Solo;

impl Comm for Solo {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn send(&self, to: usize, _tag: u16, _data: &[u8]) -> Result<()> {
        Err(CommError(format!(
            "one process has no process {to} to send to"
        )))
    }
    fn recv(&self, from: usize, _tag: u16) -> Result<Vec<u8>> {
        Err(CommError(format!(
            "one process has no process {from} to receive from"
        )))
    }
    fn exchange(&self, partner: usize, _tag: u16, _data: &[u8]) -> Result<Vec<u8>> {
        Err(CommError(format!("one process has no partner {partner}")))
    }
    fn bytes_sent(&self) -> u64 {
        0
    }
}

/// `data` of process `root` on every process (binomial tree, ⌈log₂ N⌉ rounds).
///
/// # Errors
/// Failed exchanges.
pub fn broadcast(c: &dyn Comm, root: usize, data: Vec<u8>) -> Result<Vec<u8>> {
    let n = c.size();
    if n == 1 {
        return Ok(data);
    }
    // Ranks relative to the root.
    let me = (c.rank() + n - root) % n;
    let mut data = if me == 0 { data } else { Vec::new() };
    // Receive from the parent (my lowest set bit cleared), then send to the children
    // (me + each lower power of two).
    let mut m = 1;
    while m < n {
        if me & m != 0 {
            data = c.recv((me - m + root) % n, tags::BCAST)?;
            break;
        }
        m <<= 1;
    }
    m >>= 1;
    while m > 0 {
        if me + m < n {
            c.send((me + m + root) % n, tags::BCAST, &data)?;
        }
        m >>= 1;
    }
    Ok(data)
}

/// Combines every process's `v` into process 0's with `op(lower, upper)`, where `lower` holds
/// the partial result of a contiguous range of ranks just below `upper`'s: a fixed order for
/// a given number of processes. Other processes' `v` is left partial.
fn reduce_to_root(c: &dyn Comm, v: &mut [u8], op: &dyn Fn(&mut [u8], &[u8])) -> Result<()> {
    let (n, r) = (c.size(), c.rank());
    let mut m = 1;
    while m < n {
        if r & m != 0 {
            c.send(r - m, tags::REDUCE, v)?;
            return Ok(());
        }
        if r + m < n {
            let other = c.recv(r + m, tags::REDUCE)?;
            if other.len() != v.len() {
                return Err(CommError(format!(
                    "reduction of {} bytes met {} bytes from process {}",
                    v.len(),
                    other.len(),
                    r + m
                )));
            }
            op(v, &other);
        }
        m <<= 1;
    }
    Ok(())
}

fn all_reduce_bytes(c: &dyn Comm, v: &mut Vec<u8>, op: &dyn Fn(&mut [u8], &[u8])) -> Result<()> {
    if c.size() == 1 {
        return Ok(());
    }
    reduce_to_root(c, v, op)?;
    *v = broadcast(c, 0, std::mem::take(v))?;
    Ok(())
}

fn f64s_to_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn u64s_to_bytes(v: &[u64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn le8(b: &[u8]) -> [u8; 8] {
    let mut a = [0u8; 8];
    a.copy_from_slice(b);
    a
}

/// Element-wise f64 combination across processes with `op` (sum, min or max), in the fixed
/// order of [`reduce_to_root`]; every process gets the result.
///
/// # Errors
/// Failed exchanges.
pub fn all_reduce_f64(c: &dyn Comm, v: &mut [f64], op: fn(f64, f64) -> f64) -> Result<()> {
    if c.size() == 1 {
        return Ok(());
    }
    let mut b = f64s_to_bytes(v);
    all_reduce_bytes(c, &mut b, &|a, o| {
        for (x, y) in a.chunks_exact_mut(8).zip(o.chunks_exact(8)) {
            let r = op(f64::from_le_bytes(le8(x)), f64::from_le_bytes(le8(y)));
            x.copy_from_slice(&r.to_le_bytes());
        }
    })?;
    for (x, y) in v.iter_mut().zip(b.chunks_exact(8)) {
        *x = f64::from_le_bytes(le8(y));
    }
    Ok(())
}

/// Element-wise wrapping u64 sums across processes (exact, so order-free); every process
/// gets the result.
///
/// # Errors
/// Failed exchanges.
pub fn all_reduce_u64(c: &dyn Comm, v: &mut [u64]) -> Result<()> {
    if c.size() == 1 {
        return Ok(());
    }
    let mut b = u64s_to_bytes(v);
    all_reduce_bytes(c, &mut b, &|a, o| {
        for (x, y) in a.chunks_exact_mut(8).zip(o.chunks_exact(8)) {
            let r = u64::from_le_bytes(le8(x)).wrapping_add(u64::from_le_bytes(le8(y)));
            x.copy_from_slice(&r.to_le_bytes());
        }
    })?;
    for (x, y) in v.iter_mut().zip(b.chunks_exact(8)) {
        *x = u64::from_le_bytes(le8(y));
    }
    Ok(())
}

/// Length-prefixed concatenation of byte blocks.
fn pack_blocks(blocks: &[Vec<u8>]) -> Vec<u8> {
    let mut out = Vec::new();
    for b in blocks {
        out.extend_from_slice(&(b.len() as u64).to_le_bytes());
        out.extend_from_slice(b);
    }
    out
}

fn unpack_blocks(mut b: &[u8]) -> Result<Vec<Vec<u8>>> {
    let mut out = Vec::new();
    while !b.is_empty() {
        if b.len() < 8 {
            return Err(CommError("a gathered message is truncated".into()));
        }
        let n = u64::from_le_bytes(le8(&b[..8])) as usize;
        b = &b[8..];
        if b.len() < n {
            return Err(CommError("a gathered message is truncated".into()));
        }
        out.push(b[..n].to_vec());
        b = &b[n..];
    }
    Ok(out)
}

/// Every process's bytes on every process, in rank order (tree gather, then broadcast).
///
/// # Errors
/// Failed exchanges.
pub fn all_gather(c: &dyn Comm, mine: Vec<u8>) -> Result<Vec<Vec<u8>>> {
    let (n, r) = (c.size(), c.rank());
    if n == 1 {
        return Ok(vec![mine]);
    }
    let mut blocks = vec![mine];
    let mut m = 1;
    let mut sent = false;
    while m < n {
        if r & m != 0 {
            c.send(r - m, tags::GATHER, &pack_blocks(&blocks))?;
            sent = true;
            break;
        }
        if r + m < n {
            blocks.extend(unpack_blocks(&c.recv(r + m, tags::GATHER)?)?);
        }
        m <<= 1;
    }
    let all = broadcast(
        c,
        0,
        if sent {
            Vec::new()
        } else {
            pack_blocks(&blocks)
        },
    )?;
    let out = unpack_blocks(&all)?;
    if out.len() != n {
        return Err(CommError(format!(
            "gathered {} blocks from {n} processes",
            out.len()
        )));
    }
    Ok(out)
}

/// The layers `[z0, z1)` process `rank` of `size` owns in an `nz`-layer volume: balanced
/// slabs whose boundaries fall on multiples of `features::stream::SPLIT_LAYERS` (= the
/// renderer's brick edge) when every slab can hold that many: the exact log-likelihood's
/// partial sums and per-brick empty-space skipping then decide alike in the whole volume
/// and in the parts.
///
/// # Errors
/// Fewer layers than processes.
pub fn own_layers(nz: usize, size: usize, rank: usize) -> Result<(usize, usize)> {
    if size == 0 || rank >= size {
        return Err(CommError(format!("process {rank} of {size}")));
    }
    if nz < size {
        return Err(CommError(format!(
            "{nz} z-layers cannot be split over {size} processes; run with at most {nz}"
        )));
    }
    let q = crate::features::stream::SPLIT_LAYERS;
    let unit = if nz >= q * size { q } else { 1 };
    let units = nz.div_ceil(unit);
    let cut = |i: usize| ((units * i / size) * unit).min(nz);
    Ok((cut(rank), cut(rank + 1)))
}

/// The streamed passes' reductions over a [`Comm`]: this process owns [`own_layers`].
pub struct CommReduce<'c> {
    /// The processes.
    pub comm: &'c dyn Comm,
}

impl Reduce for CommReduce<'_> {
    fn layers(&self, nz: usize) -> Option<(usize, usize)> {
        if self.comm.size() == 1 {
            return None;
        }
        // Callers check the split first (`check_split`); a volume too thin gets all layers
        // on rank 0 here rather than a panic.
        own_layers(nz, self.comm.size(), self.comm.rank()).ok()
    }
    fn processes(&self) -> usize {
        self.comm.size()
    }
    fn sum_u64(&self, v: &mut [u64]) -> std::result::Result<(), FeatureError> {
        Ok(all_reduce_u64(self.comm, v)?)
    }
    fn sum_f64(&self, v: &mut [f64]) -> std::result::Result<(), FeatureError> {
        Ok(all_reduce_f64(self.comm, v, |a, b| a + b)?)
    }
    fn min_f64(&self, v: &mut [f64]) -> std::result::Result<(), FeatureError> {
        Ok(all_reduce_f64(self.comm, v, f64::min)?)
    }
    fn max_f64(&self, v: &mut [f64]) -> std::result::Result<(), FeatureError> {
        Ok(all_reduce_f64(self.comm, v, f64::max)?)
    }
    fn all_gather(&self, mine: Vec<u8>) -> std::result::Result<Vec<Vec<u8>>, FeatureError> {
        Ok(all_gather(self.comm, mine)?)
    }
    fn rank(&self) -> usize {
        self.comm.rank()
    }
    fn take_over(&self) -> std::result::Result<Vec<u8>, FeatureError> {
        Ok(self.comm.recv(self.comm.rank() - 1, tags::HAND_ON)?)
    }
    fn hand_on(&self, state: Vec<u8>) -> std::result::Result<(), FeatureError> {
        Ok(self
            .comm
            .send(self.comm.rank() + 1, tags::HAND_ON, &state)?)
    }
    fn last_to_all(&self, state: Vec<u8>) -> std::result::Result<Vec<u8>, FeatureError> {
        Ok(broadcast(self.comm, self.comm.size() - 1, state)?)
    }
}

/// Checks that a volume of `nz` layers splits over the processes of `c`.
///
/// # Errors
/// Fewer layers than processes, naming the file.
pub fn check_split(c: &dyn Comm, file: &str, nz: usize) -> Result<()> {
    own_layers(nz, c.size(), c.rank())
        .map(|_| ())
        .map_err(|e| CommError(format!("{file}: {e}")))
}

/// Whether this process was started by an MPI launcher (`mpirun`, `mpiexec`, `srun`).
pub fn launched() -> bool {
    launcher_size() > 0
}

/// The job size an MPI launcher announces in the environment (0 when none did).
pub fn launcher_size() -> usize {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE"]
        .iter()
        .find_map(|v| std::env::var(v).ok()?.parse::<usize>().ok())
        .unwrap_or(0)
}
