//! The source pyramid of the far-field sums (`render`'s and the assemblies'): square tiles
//! of 4 x 4 children, each summarised per side (front points, back points) by its weight per
//! channel, its weight-centred position, the second moments of its points about it and its
//! radius, and the walk that splits the sources into exact near chunks and far summaries for
//! a box of receivers (an opening-angle criterion).

use bssrdf_api::Grid;

use super::{Sources, LANES};

/// When a tile may stand for its points: from level `min_level` up (level l tiles are 4^l
/// pixels wide), when its radius is at most `theta` times its distance from the receivers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Opening {
    pub theta: f64,
    pub min_level: usize,
}

/// Children per side of a tile: level l tiles are 4^l pixels wide.
pub(crate) const FANOUT: usize = 4;

/// Receivers share one interaction list per square of `RECEIVER_BLOCK` pixels.
pub(crate) const RECEIVER_BLOCK: usize = 4;

/// One side (front or back points) of one tile: its weight, where it sits and how it
/// spreads.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct TileSide {
    /// Weight-centred position, pixel units.
    pub c: [f64; 3],
    /// Largest distance from `c` of a point of the tile that carries weight (an upper bound
    /// above level 1).
    pub rad: f64,
    /// Sum of K_j per channel.
    pub k: [f64; 4],
    /// Sum over channels of |K_j|: the weight of the centroid and of the moments; zero means
    /// there is nothing to add.
    pub w: f64,
    /// Second moments about `c` per unit weight: xx, yy, zz, xy, xz, yz.
    pub m: [f64; 6],
}

/// Tiles of 4 x 4 children, level by level up to one tile, per side (front points, back
/// points); level 0 holds the pixels themselves.
pub(crate) struct Pyramid {
    /// Per level: grid columns, then the front and back tiles row-major.
    pub levels: Vec<(usize, [Vec<TileSide>; 2])>,
    /// Grid sizes per level (columns, rows).
    pub sizes: Vec<(usize, usize)>,
}

const _: () = assert!(FANOUT * FANOUT == LANES, "a level-1 tile must fill one chunk");

impl Pyramid {
    pub fn new(src: &Sources, width: usize, height: usize) -> Pyramid {
        let mut base = [vec![TileSide::default(); width * height], vec![TileSide::default(); width * height]];
        for j in 0..src.len {
            let p = src.pixel[j] as usize;
            let (x, y) = (src.x[j] as f64, src.y[j] as f64);
            for (side, z, k) in [(0, src.zf[j], src.kf[j]), (1, src.zb[j], src.kb[j])] {
                let w = k[0].abs() + k[1].abs() + k[2].abs();
                base[side][p] = TileSide { c: [x, y, z as f64], rad: 0.0, k, w, m: [0.0; 6] };
            }
        }
        let mut levels = vec![(width, base)];
        let mut sizes = vec![(width, height)];
        while levels.len() < 2 || sizes.last().is_some_and(|&(w, h)| w > 1 || h > 1) {
            let (cw, ch) = *sizes.last().expect("sizes are never empty");
            let children = &levels.last().expect("levels are never empty").1;
            let (w, h) = (cw.div_ceil(FANOUT), ch.div_ceil(FANOUT));
            let tiles = std::array::from_fn(|side| {
                (0..w * h)
                    .map(|t| {
                        let kids = || child_indices(t % w, t / w, cw, ch).map(|i| &children[side][i]);
                        merge(kids)
                    })
                    .collect()
            });
            levels.push((w, tiles));
            sizes.push((w, h));
        }
        Pyramid { levels, sizes }
    }

    /// The top level (one tile).
    pub fn top(&self) -> usize {
        self.levels.len() - 1
    }

    /// Level-1 tiles per side: near chunk `side * n1 + t` is tile t of `side`.
    pub fn level1_tiles(&self) -> usize {
        self.sizes[1].0 * self.sizes[1].1
    }

    /// The [`LANES`] points of near chunk `chunk` (see [`Pyramid::level1_tiles`]): the tile's
    /// pixels with weight, then zero-weight copies of one of them (distances stay in range),
    /// as (position, K per channel).
    pub fn chunk_points(&self, chunk: usize) -> [([f64; 3], [f64; 4]); LANES] {
        let n1 = self.level1_tiles();
        let (side, t) = (chunk / n1, chunk % n1);
        let (w1, _) = self.sizes[1];
        let (width, height) = self.sizes[0];
        let pixels = &self.levels[0].1[side];
        let kids = || child_indices(t % w1, t / w1, width, height).map(|i| &pixels[i]);
        let filler = kids().find(|px| px.w > 0.0).map_or([0.0; 3], |px| px.c);
        let mut out = [(filler, [0.0; 4]); LANES];
        for (slot, px) in out.iter_mut().zip(kids()) {
            if px.w > 0.0 {
                *slot = (px.c, px.k);
            }
        }
        out
    }

    /// Hand on what a receiver inside the box [lo, hi] sees of tile `t` of `level` >= 1: the
    /// tile's summary to `far` if it is far enough, else its children's, down to level-1
    /// tiles, whose points are exact (a chunk index pushed on `near`).
    #[allow(clippy::too_many_arguments)]
    pub fn gather(
        &self,
        level: usize,
        side: usize,
        t: usize,
        lo: [f64; 3],
        hi: [f64; 3],
        open: Opening,
        near: &mut Vec<u32>,
        far: &mut impl FnMut(&TileSide),
    ) {
        let (w, tiles) = &self.levels[level];
        let tile = &tiles[side][t];
        if tile.w == 0.0 {
            return;
        }
        if tile.rad > 0.0 && level >= open.min_level && tile.rad <= open.theta * box_distance(tile.c, lo, hi) {
            far(tile);
            return;
        }
        if level == 1 {
            let (w1, h1) = self.sizes[1];
            near.push((side * w1 * h1 + t) as u32);
            return;
        }
        let (cw, ch) = self.sizes[level - 1];
        for i in child_indices(t % w, t / w, cw, ch) {
            self.gather(level - 1, side, i, lo, hi, open, near, far);
        }
    }
}

/// The squared distances from a receiver to the points of a tile whose centroid is x away
/// (x = c - r): their weighted mean, u + tr M with u = |x|^2, and x^T M x, a quarter of their
/// variance (M the tile's second moments per unit weight, xx, yy, zz, xy, xz, yz), to first
/// order in the tile's size over its distance.
#[inline(always)]
pub(crate) fn squared_distance_spread(x: [f64; 3], m: [f64; 6], trace: f64) -> (f64, f64) {
    let u = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
    let q = x[0] * x[0] * m[0]
        + x[1] * x[1] * m[1]
        + x[2] * x[2] * m[2]
        + 2.0 * (x[0] * x[1] * m[3] + x[0] * x[2] * m[4] + x[1] * x[2] * m[5]);
    (u + trace, q)
}

/// The summary of a tile from its children's (parallel-axis rule for the moments).
fn merge<'a, I: Iterator<Item = &'a TileSide>>(kids: impl Fn() -> I) -> TileSide {
    let mut s = TileSide::default();
    let mut first = [0f64; 3];
    for kid in kids() {
        s.w += kid.w;
        for e in 0..4 {
            s.k[e] += kid.k[e];
        }
        for (f, c) in first.iter_mut().zip(kid.c) {
            *f += kid.w * c;
        }
    }
    if s.w == 0.0 {
        return s;
    }
    s.c = first.map(|v| v / s.w);
    for kid in kids().filter(|k| k.w > 0.0) {
        let d = [kid.c[0] - s.c[0], kid.c[1] - s.c[1], kid.c[2] - s.c[2]];
        s.rad = s.rad.max((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() + kid.rad);
        let outer = [d[0] * d[0], d[1] * d[1], d[2] * d[2], d[0] * d[1], d[0] * d[2], d[1] * d[2]];
        for ((m, km), o) in s.m.iter_mut().zip(kid.m).zip(outer) {
            *m += kid.w * (km + o);
        }
    }
    s.m = s.m.map(|v| v / s.w);
    s
}

/// Row-major indices of the children of tile (col, row) in a child grid of cw x ch.
fn child_indices(col: usize, row: usize, cw: usize, ch: usize) -> impl Iterator<Item = usize> {
    let rows = (row * FANOUT)..((row + 1) * FANOUT).min(ch);
    rows.flat_map(move |r| ((col * FANOUT)..((col + 1) * FANOUT).min(cw)).map(move |c| r * cw + c))
}

/// Distance from `p` to the box [lo, hi] (zero inside).
fn box_distance(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> f64 {
    (0..3).map(|d| (lo[d] - p[d]).max(p[d] - hi[d]).max(0.0).powi(2)).sum::<f64>().sqrt()
}

/// Object pixels grouped by square blocks of [`RECEIVER_BLOCK`] pixels (blocks row-major,
/// pixels row-major inside), and the start of each block (plus the end).
pub(crate) fn block_order(mask: &Grid<bool>) -> (Vec<u32>, Vec<usize>) {
    let pixels: Vec<u32> = (0..mask.len()).filter(|&p| mask.data[p]).map(|p| p as u32).collect();
    let (order, starts) = receiver_squares(&pixels, mask.width);
    (order.iter().map(|&i| pixels[i]).collect(), starts)
}

/// Pixels (row-major indices of an image `width` wide) grouped by squares of
/// [`RECEIVER_BLOCK`] pixels, squares row-major and the pixels in their given order inside:
/// the permutation (the k-th pixel in square order is pixel `order[k]`) and the start of
/// each square, then the end.
pub(crate) fn receiver_squares(pixels: &[u32], width: usize) -> (Vec<usize>, Vec<usize>) {
    let square = |p: u32| {
        let (row, col) = (p as usize / width, p as usize % width);
        (row / RECEIVER_BLOCK, col / RECEIVER_BLOCK)
    };
    let mut order: Vec<usize> = (0..pixels.len()).collect();
    order.sort_by_key(|&i| (square(pixels[i]), i));
    let mut starts = vec![0];
    for k in 1..order.len() {
        if square(pixels[order[k]]) != square(pixels[order[k - 1]]) {
            starts.push(k);
        }
    }
    if !order.is_empty() {
        starts.push(order.len());
    }
    (order, starts)
}

/// Far tile summaries for a block of receivers, SoA in f64, in chosen channels of the tiles'
/// weights; padded to whole chunks of [`LANES`] by [`TileList::pad`].
#[derive(Default)]
pub(crate) struct TileList {
    pub c: [Vec<f64>; 3],
    /// `k[p][t]`: weight of listed channel p (zero for channels not listed).
    pub k: [Vec<f64>; 3],
    /// Second moments per unit weight (xx, yy, zz, xy, xz, yz), and their trace.
    pub m: [Vec<f64>; 6],
    pub trace: Vec<f64>,
}

impl TileList {
    /// Add tile `t` with its weights in `channels` (indices into its RGB weights).
    pub fn push(&mut self, t: &TileSide, channels: &[usize]) {
        for d in 0..3 {
            self.c[d].push(t.c[d]);
        }
        for (p, k) in self.k.iter_mut().enumerate() {
            k.push(channels.get(p).map_or(0.0, |&ch| t.k[ch]));
        }
        for e in 0..6 {
            self.m[e].push(t.m[e]);
        }
        self.trace.push(t.m[0] + t.m[1] + t.m[2]);
    }

    pub fn len(&self) -> usize {
        self.trace.len()
    }

    pub fn clear(&mut self) {
        self.c.iter_mut().chain(&mut self.k).chain(&mut self.m).for_each(Vec::clear);
        self.trace.clear();
    }

    /// Pad to whole chunks with zero-weight copies of the last tile (far from every
    /// receiver of the block, as the tile is).
    pub fn pad(&mut self) {
        let Some(last) = self.len().checked_sub(1) else { return };
        while !self.len().is_multiple_of(LANES) {
            let copy = |v: &mut Vec<f64>| v.push(v[last]);
            self.c.iter_mut().chain(&mut self.m).for_each(copy);
            copy(&mut self.trace);
            self.k.iter_mut().for_each(|k| k.push(0.0));
        }
    }
}
