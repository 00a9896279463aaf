//! Sort-last compositing: partial images of z-slabs combined with the "over" operator in
//! each pixel's visibility order, by binary swap.
//!
//! A partial image holds, per pixel, the premultiplied colour a ray gathers inside one slab
//! and its alpha 1 − T (T: the slab's transmittance along the ray). A ray crosses the slabs
//! in increasing z when its direction has dz > 0 and in decreasing z otherwise, so each
//! pixel's order is one bit ([`lower_first`]); a ray with dz = 0 meets one slab only. "Over"
//! is associative, so any grouping of z-adjacent slabs gives the same image up to float
//! rounding.
//!
//! Binary swap (Ma et al. 1994) on P = 2^⌊log₂ N⌋ processes: in round k each process
//! exchanges half of the pixels it holds with the process whose rank differs in bit k and
//! composites the half it keeps, so after log₂ P rounds each holds 1/P of the final image,
//! having sent about the whole image's bytes once. With N not a power of two, the first
//! 2(N − P) ranks fold pairwise first (rank 2i+1 sends its image to rank 2i). Rank 0
//! collects the pieces. Slab order is rank order (rank r owns slab r, `dist::own_layers`).

use super::{tags, Comm, CommError, Result};

/// One RGBA pixel, premultiplied.
pub type Pixel = [f32; 4];

/// `front` over `back` (premultiplied).
#[inline]
pub fn over(front: Pixel, back: Pixel) -> Pixel {
    let t = 1.0 - front[3];
    [
        front[0] + t * back[0],
        front[1] + t * back[1],
        front[2] + t * back[2],
        front[3] + t * back[3],
    ]
}

/// Per pixel: whether the ray meets lower z first (direction dz ≥ 0), from the rays'
/// z-directions in row order.
pub fn lower_first(dz: impl Iterator<Item = f64>) -> Vec<bool> {
    dz.map(|d| d >= 0.0).collect()
}

/// Composites slab images given in z order on one process (the reference of
/// [`binary_swap`]).
pub fn composite_in_order(parts: &[Vec<Pixel>], lower_first: &[bool]) -> Vec<Pixel> {
    let n = lower_first.len();
    (0..n)
        .map(|i| {
            let mut acc = [0.0f32; 4];
            let mut add = |p: Pixel| acc = over(acc, p);
            if lower_first[i] {
                parts.iter().for_each(|p| add(p[i]));
            } else {
                parts.iter().rev().for_each(|p| add(p[i]));
            }
            acc
        })
        .collect()
}

/// Puts the final background behind a composited image: RGB gains T·a_bg·rgb_bg, alpha
/// becomes 1 − T(1 − a_bg) (as the single-process renderer's finalize).
pub fn apply_background(img: &mut [Pixel], bg: [f64; 4]) {
    let bg = bg.map(|x| x as f32);
    for p in img {
        let t = 1.0 - p[3];
        p[0] += t * bg[3] * bg[0];
        p[1] += t * bg[3] * bg[1];
        p[2] += t * bg[3] * bg[2];
        p[3] = 1.0 - t * (1.0 - bg[3]);
    }
}

fn to_bytes(px: &[Pixel]) -> Vec<u8> {
    bytemuck::cast_slice(px).to_vec()
}

fn from_bytes(b: &[u8], n: usize) -> Result<Vec<Pixel>> {
    if b.len() != 16 * n {
        return Err(CommError(format!(
            "a partial image of {} bytes where {} were expected",
            b.len(),
            16 * n
        )));
    }
    Ok(bytemuck::pod_collect_to_vec::<u8, Pixel>(b))
}

/// `mine` over/under `theirs` per pixel of `range`, `mine_lower`: whether this process's
/// group of slabs lies below the partner's in z.
fn merge(
    mine: &mut [Pixel],
    theirs: &[Pixel],
    lower_first: &[bool],
    offset: usize,
    mine_lower: bool,
) {
    for (i, (m, t)) in mine.iter_mut().zip(theirs).enumerate() {
        let front_is_mine = lower_first[offset + i] == mine_lower;
        *m = if front_is_mine {
            over(*m, *t)
        } else {
            over(*t, *m)
        };
    }
}

/// Binary-swap compositing of each process's slab image `img` (this process's slab, z order
/// = rank order); rank 0 returns the whole composited image (no background), the others
/// `None`.
///
/// # Errors
/// Failed exchanges, images of different sizes.
pub fn binary_swap(
    c: &dyn Comm,
    mut img: Vec<Pixel>,
    lower_first: &[bool],
) -> Result<Option<Vec<Pixel>>> {
    let (n, r) = (c.size(), c.rank());
    let npx = img.len();
    if lower_first.len() != npx {
        return Err(CommError("image and ray order differ in size".into()));
    }
    if n == 1 {
        return Ok(Some(img));
    }
    let p = 1usize << (usize::BITS - 1 - n.leading_zeros());
    let extra = n - p;
    // Fold: rank 2i+1 (upper) hands its image to rank 2i for i < extra.
    let active = if r < 2 * extra {
        if r % 2 == 1 {
            c.send(r - 1, tags::FOLD, &to_bytes(&img))?;
            None
        } else {
            let theirs = from_bytes(&c.recv(r + 1, tags::FOLD)?, npx)?;
            merge(&mut img, &theirs, lower_first, 0, true);
            Some(r / 2)
        }
    } else {
        Some(r - extra)
    };
    let rank_of = |a: usize| if a < extra { 2 * a } else { a + extra };
    let mut lo = 0usize;
    let mut hi = npx;
    if let Some(a) = active {
        let mut m = 1;
        while m < p {
            let partner = rank_of(a ^ m);
            let mid = lo + (hi - lo) / 2;
            let mine_lower = a & m == 0;
            // The lower-ranked keeps the first half.
            let (keep, give) = if mine_lower {
                ((lo, mid), (mid, hi))
            } else {
                ((mid, hi), (lo, mid))
            };
            let got = c.exchange(partner, tags::SWAP, &to_bytes(&img[give.0..give.1]))?;
            let theirs = from_bytes(&got, keep.1 - keep.0)?;
            merge(
                &mut img[keep.0..keep.1],
                &theirs,
                lower_first,
                keep.0,
                mine_lower,
            );
            lo = keep.0;
            hi = keep.1;
            m <<= 1;
        }
    }
    // Collect the pieces on rank 0.
    if r == 0 {
        for a in 1..p {
            let src = rank_of(a);
            let b = c.recv(src, tags::COLLECT)?;
            if b.len() < 16 {
                return Err(CommError(format!("process {src} sent no image piece")));
            }
            let start = u64::from_le_bytes(b[..8].try_into().expect("8 bytes")) as usize;
            let end = u64::from_le_bytes(b[8..16].try_into().expect("8 bytes")) as usize;
            if start > end || end > npx {
                return Err(CommError(format!(
                    "process {src} sent pixels [{start}, {end})"
                )));
            }
            let piece = from_bytes(&b[16..], end - start)?;
            img[start..end].copy_from_slice(&piece);
        }
        Ok(Some(img))
    } else {
        if active.is_some() {
            let mut b = (lo as u64).to_le_bytes().to_vec();
            b.extend_from_slice(&(hi as u64).to_le_bytes());
            b.extend_from_slice(&to_bytes(&img[lo..hi]));
            c.send(0, tags::COLLECT, &b)?;
        }
        Ok(None)
    }
}
