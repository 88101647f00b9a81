//! The SAMatcher keypoint prefilter (a.1 step 9) and the grid mask post-filter (step 12).

use super::image::Grid;
use serde::{Deserialize, Serialize};

/// One view's prefilter constants: keep a keypoint if the crop mask's maximum over a
/// `(2r+1)²` window around its rounded position is ≥ `thr`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prefilter {
    pub thr: f32,
    pub radius: usize,
}

impl Prefilter {
    /// Official view 0: th 0.3, r 3 (7×7).
    pub const VIEW0: Prefilter = Prefilter {
        thr: 0.3,
        radius: 3,
    };
    /// Official view 1: th 0.10, r 1 (3×3).
    pub const VIEW1: Prefilter = Prefilter {
        thr: 0.10,
        radius: 1,
    };
}

/// Keep-mask of the prefilter. Positions are rounded half to even (`torch.round`) and clamped
/// into the mask; a NaN position is treated as outside (dropped). If fewer than `min_keep`
/// survive, every keypoint is kept (the official min-3 rule).
pub fn prefilter_keypoints(
    kpts: &[[f32; 2]],
    crop_mask: &Grid,
    p: Prefilter,
    min_keep: usize,
) -> Vec<bool> {
    if crop_mask.is_empty() {
        return vec![true; kpts.len()];
    }
    let (w, h) = (crop_mask.w as i64, crop_mask.h as i64);
    let r = p.radius as i64;
    let keep: Vec<bool> = kpts
        .iter()
        .map(|k| {
            if k[0].is_nan() || k[1].is_nan() {
                return false;
            }
            let x = (k[0].round_ties_even() as i64).clamp(0, w - 1);
            let y = (k[1].round_ties_even() as i64).clamp(0, h - 1);
            let (xa, xb) = ((x - r).max(0), (x + r + 1).min(w));
            let (ya, yb) = ((y - r).max(0), (y + r + 1).min(h));
            let mut m = f32::NEG_INFINITY;
            for yy in ya..yb {
                let row = crop_mask.row(yy as usize);
                for &v in &row[xa as usize..xb as usize] {
                    m = m.max(v);
                }
            }
            m >= p.thr
        })
        .collect();
    if keep.iter().filter(|&&b| b).count() >= min_keep {
        keep
    } else {
        vec![true; kpts.len()]
    }
}

/// `_gridify_bin_mask`: G = (P > thr) max-pooled over `cell×cell` cells anchored at (0, 0)
/// (bottom/right padded with zeros). Stored per cell; [`GridMask::value`] reads it per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct GridMask {
    pub w: usize,
    pub h: usize,
    pub cell: usize,
    pub cols: usize,
    pub rows: usize,
    pub cells: Vec<bool>,
}

impl GridMask {
    pub fn new(soft: &Grid, thr: f32, cell: usize) -> Self {
        let cell = cell.max(1);
        let cols = soft.w.div_ceil(cell);
        let rows = soft.h.div_ceil(cell);
        let mut cells = vec![false; cols * rows];
        for y in 0..soft.h {
            let row = soft.row(y);
            let cy = y / cell;
            for (x, &v) in row.iter().enumerate() {
                if v > thr {
                    cells[cy * cols + x / cell] = true;
                }
            }
        }
        GridMask {
            w: soft.w,
            h: soft.h,
            cell,
            cols,
            rows,
            cells,
        }
    }

    /// An all-ones mask (the fallbacks' no-op mask).
    pub fn ones(w: usize, h: usize, cell: usize) -> Self {
        let cell = cell.max(1);
        let (cols, rows) = (w.div_ceil(cell), h.div_ceil(cell));
        GridMask {
            w,
            h,
            cell,
            cols,
            rows,
            cells: vec![true; cols * rows],
        }
    }

    #[inline]
    pub fn value(&self, x: usize, y: usize) -> f32 {
        if self.cells[(y / self.cell) * self.cols + x / self.cell] {
            1.0
        } else {
            0.0
        }
    }

    /// `_local_max(mask, x, y, r)`: 0 if the rounded point (half to even) is outside the image,
    /// else the maximum over `[x−r, x+r]×[y−r, y+r]` clipped to the image. NaN → 0.
    pub fn local_max(&self, x: f32, y: f32, r: usize) -> f32 {
        if x.is_nan() || y.is_nan() {
            return 0.0;
        }
        let (xi, yi) = (x.round_ties_even() as i64, y.round_ties_even() as i64);
        let (w, h, r) = (self.w as i64, self.h as i64, r as i64);
        if xi < 0 || yi < 0 || xi >= w || yi >= h {
            return 0.0;
        }
        let (xa, xb) = ((xi - r).max(0) as usize, (xi + r).min(w - 1) as usize);
        let (ya, yb) = ((yi - r).max(0) as usize, (yi + r).min(h - 1) as usize);
        for cy in ya / self.cell..=yb / self.cell {
            for cx in xa / self.cell..=xb / self.cell {
                if self.cells[cy * self.cols + cx] {
                    return 1.0;
                }
            }
        }
        0.0
    }

    /// The gridified mask at pixel resolution (for pictures and tests).
    pub fn to_grid(&self) -> Grid {
        let mut g = Grid::new(self.w, self.h, 0.0);
        for y in 0..self.h {
            for x in 0..self.w {
                g.set(x, y, self.value(x, y));
            }
        }
        g
    }
}

/// Post-filter constants.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PostFilter {
    /// `--mask_filter_thresh` (0.4 in the official script; the CLI default would be 0.5).
    pub thr: f32,
    /// `--viz_grid_win` (16): the cell size (it changes filtering, despite the name).
    pub cell: usize,
    /// `--mask_filter_dilate` (2).
    pub dilate: usize,
}

impl Default for PostFilter {
    fn default() -> Self {
        PostFilter {
            thr: 0.4,
            cell: 16,
            dilate: 2,
        }
    }
}

/// `mask_filter_and_reweight`: keep a match iff both keypoints read ≥ thr on their gridified
/// mask (within `dilate` px). Returns the keep-mask.
pub fn filter_matches(
    mk0: &[[f32; 2]],
    mk1: &[[f32; 2]],
    g0: &GridMask,
    g1: &GridMask,
    p: &PostFilter,
) -> Vec<bool> {
    mk0.iter()
        .zip(mk1)
        .map(|(a, b)| {
            let v0 = g0.local_max(a[0], a[1], p.dilate);
            let v1 = g1.local_max(b[0], b[1], p.dilate);
            v0.min(v1) >= p.thr
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefilter_window_threshold_and_min_three() {
        let mut m = Grid::new(20, 20, 0.0);
        m.set(10, 10, 0.35);
        let kp = [
            [13.0, 10.0],
            [14.0, 10.0],
            [10.0, 7.0],
            [10.0, 6.0],
            [2.0, 2.0],
        ];
        // view 0: r = 3, th = 0.3 → (13,10) and (10,7) see (10,10); 3 keep → applies? only 2 → all kept
        let k = prefilter_keypoints(&kp, &m, Prefilter::VIEW0, 3);
        assert_eq!(k, vec![true; 5]);
        let k = prefilter_keypoints(&kp, &m, Prefilter::VIEW0, 2);
        assert_eq!(k, vec![true, false, true, false, false]);
        // view 1: r = 1, th = 0.1
        let k = prefilter_keypoints(
            &[[11.0, 11.0], [12.0, 10.0], [9.4, 9.4]],
            &m,
            Prefilter::VIEW1,
            1,
        );
        assert_eq!(k, vec![true, false, true]);
    }

    #[test]
    fn prefilter_rounds_half_to_even_and_clamps() {
        let mut m = Grid::new(10, 10, 0.0);
        m.set(2, 5, 1.0);
        // x = 3.5 rounds to 4 (even) → window [3, 5] with r = 1 misses column 2
        let k = prefilter_keypoints(
            &[[3.5, 5.0]],
            &m,
            Prefilter {
                thr: 0.5,
                radius: 1,
            },
            1,
        );
        assert_eq!(k, vec![true]); // < min_keep survive → all kept
        let k = prefilter_keypoints(
            &[[3.5, 5.0], [2.5, 5.0], [2.5, 5.0]],
            &m,
            Prefilter {
                thr: 0.5,
                radius: 0,
            },
            2,
        );
        assert_eq!(k, vec![false, true, true]);
        // far outside clamps to the border
        m.set(9, 9, 1.0);
        let k = prefilter_keypoints(
            &[[100.0, 100.0], [100.0, 100.0], [f32::NAN, 1.0]],
            &m,
            Prefilter {
                thr: 0.5,
                radius: 0,
            },
            2,
        );
        assert_eq!(k, vec![true, true, false]);
    }

    #[test]
    fn gridify_cells_anchor_at_origin_and_pad() {
        let mut p = Grid::new(40, 20, 0.0);
        p.set(17, 3, 0.41); // cell (1, 0)
        p.set(39, 19, 0.9); // cell (2, 1), a padded cell
        let g = GridMask::new(&p, 0.4, 16);
        assert_eq!((g.cols, g.rows), (3, 2));
        assert_eq!(g.cells, vec![false, true, false, false, false, true]);
        let full = g.to_grid();
        assert_eq!(full.get(16, 0), 1.0);
        assert_eq!(full.get(15, 0), 0.0);
        assert_eq!(full.get(32, 16), 1.0);
        // threshold is strict
        p.set(17, 3, 0.4);
        assert!(!GridMask::new(&p, 0.4, 16).cells[1]);
    }

    #[test]
    fn post_filter_dilation_and_outside() {
        let mut p = Grid::new(64, 64, 0.0);
        p.set(20, 20, 1.0); // cell (1,1) = [16,32)²
        let g = GridMask::new(&p, 0.4, 16);
        let ones = GridMask::ones(64, 64, 16);
        let pf = PostFilter::default();
        let mk0 = [
            [14.0, 20.0],
            [13.4, 20.0],
            [33.0, 33.0],
            [34.0, 20.0],
            [63.6, 10.0],
        ];
        let mk1 = [[1.0, 1.0]; 5];
        let keep = filter_matches(&mk0, &mk1, &g, &ones, &pf);
        // 14 is within 2 px of column 16; 13.4 rounds to 13 (3 px); 33 within 2 of 31; 34 is 3 px off;
        // 63.6 rounds to 64 = outside → 0
        assert_eq!(keep, vec![true, false, true, false, false]);
        let keep = filter_matches(&[[63.4, 10.0]], &[[0.0, 0.0]], &ones, &ones, &pf);
        assert_eq!(keep, vec![true]);
    }
}
