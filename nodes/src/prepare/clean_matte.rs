//! `clean_matte`: a hand-drawn or segmented matte made consistent with one solid object,
//! stray specks removed and small enclosed holes filled.
//!
//! The single-image path reads the object's shape from its matte. A speck far from the
//! object stretches the bounding box whose larger side is the object width, the unit of
//! every distance and of the profile; a pinhole is a contour to the depth inflation and to
//! the light detection, which dent the surface around it. For the globally convex objects
//! the method assumes, both are errors of the matte, not features of the object.
//!
//! - Parts are 8-connected sets of object pixels. A part with fewer pixels than
//!   `min_part` times the largest part is removed.
//! - Holes are 4-connected sets of background pixels that do not touch the image border
//!   (the dual connectivity, so a diagonal gap in the object's outline is not a hole). A
//!   hole with fewer pixels than `max_hole` times the object's area is filled.
//!
//! Every change is reported as a warning of the node with its counts (it is part of the
//! result, shown again when the result comes from the cache); 0 turns a step off.

use bssrdf_api::node::Outputs;
use bssrdf_api::{Mask, MaskValue, Node, NodeError, ParamSpec, Params, PortSpec, RunContext, Value, ValueType};
use serde::Deserialize;

pub struct CleanMatte;

#[derive(Deserialize)]
struct P {
    min_part: f64,
    max_hole: f64,
}

impl P {
    fn check(&self) -> Result<(), NodeError> {
        crate::shape::in_range("min_part", self.min_part, 0.0, 1.0)?;
        crate::shape::in_range("max_hole", self.max_hole, 0.0, 1.0)
    }
}

/// What [`clean`] changed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Changes {
    pub parts_removed: usize,
    pub pixels_removed: usize,
    pub holes_filled: usize,
    pub pixels_filled: usize,
}

/// Connected components of the pixels equal to `value`: a label per pixel (`NONE` for the
/// others), and per component its size and whether it touches the image border.
struct Components {
    label: Vec<u32>,
    size: Vec<usize>,
    on_border: Vec<bool>,
}

const NONE: u32 = u32::MAX;

fn components(mask: &Mask, value: bool, eight_connected: bool) -> Components {
    let (w, h) = (mask.width, mask.height);
    let mut c = Components { label: vec![NONE; w * h], size: vec![], on_border: vec![] };
    let mut stack = Vec::new();
    for start in 0..w * h {
        if mask.data[start] != value || c.label[start] != NONE {
            continue;
        }
        let id = c.size.len() as u32;
        let (mut size, mut border) = (0usize, false);
        c.label[start] = id;
        stack.push(start);
        while let Some(p) = stack.pop() {
            size += 1;
            let (row, col) = ((p / w) as isize, (p % w) as isize);
            border |= row == 0 || col == 0 || row == h as isize - 1 || col == w as isize - 1;
            for (dr, dc) in NEIGHBOURS.iter().take(if eight_connected { 8 } else { 4 }) {
                let (r, q) = (row + dr, col + dc);
                if r < 0 || q < 0 || r >= h as isize || q >= w as isize {
                    continue;
                }
                let n = r as usize * w + q as usize;
                if mask.data[n] == value && c.label[n] == NONE {
                    c.label[n] = id;
                    stack.push(n);
                }
            }
        }
        c.size.push(size);
        c.on_border.push(border);
    }
    c
}

/// The four edge neighbours first, then the four corners.
const NEIGHBOURS: [(isize, isize); 8] = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)];

/// The matte without parts below `min_part` of the largest and with the enclosed holes
/// below `max_hole` of the object's area (after the removal) filled.
pub fn clean(mask: &Mask, min_part: f64, max_hole: f64) -> (Mask, Changes) {
    let mut out = mask.clone();
    let mut changes = Changes::default();
    let parts = components(mask, true, true);
    let largest = parts.size.iter().copied().max().unwrap_or(0);
    let removed: Vec<bool> = parts.size.iter().map(|&s| (s as f64) < min_part * largest as f64).collect();
    for (p, &l) in parts.label.iter().enumerate() {
        if l != NONE && removed[l as usize] {
            out.data[p] = false;
        }
    }
    changes.parts_removed = removed.iter().filter(|&&r| r).count();
    changes.pixels_removed = parts.size.iter().zip(&removed).filter(|(_, &r)| r).map(|(s, _)| s).sum();

    let area = out.data.iter().filter(|&&m| m).count();
    let holes = components(&out, false, false);
    let filled: Vec<bool> =
        (0..holes.size.len()).map(|k| !holes.on_border[k] && (holes.size[k] as f64) < max_hole * area as f64).collect();
    for (p, &l) in holes.label.iter().enumerate() {
        if l != NONE && filled[l as usize] {
            out.data[p] = true;
        }
    }
    changes.holes_filled = filled.iter().filter(|&&f| f).count();
    changes.pixels_filled = holes.size.iter().zip(&filled).filter(|(_, &f)| f).map(|(s, _)| s).sum();
    (out, changes)
}

/// `n` and `word`, with an `s` unless `n` is 1.
fn counted(n: usize, word: &str) -> String {
    format!("{n} {word}{}", if n == 1 { "" } else { "s" })
}

/// What the user is told about the changes: the matte file differs from the matte used.
fn warnings(changes: &Changes, p: &P) -> Vec<String> {
    let mut out = Vec::new();
    if changes.parts_removed > 0 {
        out.push(format!(
            "removed {} of the input `matte` ({} in all), each smaller than `min_part` = {} of the \
             largest part, as stray specks (a speck would stretch the object width, the unit of every \
             distance). If a removed part belongs to the object, lower `min_part` (0 keeps every part); \
             otherwise erase the specks from the matte file.",
            counted(changes.parts_removed, "stray part"),
            counted(changes.pixels_removed, "pixel"),
            p.min_part
        ));
    }
    if changes.holes_filled > 0 {
        out.push(format!(
            "filled {} of the input `matte` ({} in all), each smaller than `max_hole` = {} of the \
             object's area, as pinholes (a pinhole would dent the estimated depth and light). If a \
             filled hole is real, lower `max_hole` (0 keeps every hole); otherwise fill it in the matte file.",
            counted(changes.holes_filled, "enclosed hole"),
            counted(changes.pixels_filled, "pixel"),
            p.max_hole
        ));
    }
    out
}

impl Node for CleanMatte {
    fn kind(&self) -> &'static str {
        "clean_matte"
    }

    fn doc(&self) -> &'static str {
        "Make a matte describe one solid object: 8-connected parts smaller than `min_part` times the \
         largest part are removed (stray specks, which would stretch the object width), and enclosed \
         4-connected background holes smaller than `max_hole` times the object's area are filled \
         (pinholes, which the depth and light estimates would take for contours). Each change is reported \
         as a warning. A part or hole at or above its threshold is kept: a second object piece, or a \
         real hole, stays as drawn. 0 turns a step off."
    }

    fn version(&self) -> u32 {
        // 2: the changes are warnings of the result.
        bssrdf_api::compose_version(2, &[crate::shape::VERSION])
    }

    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("matte", ValueType::Mask, "the object matte, as loaded")]
    }

    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("matte", ValueType::Mask, "the matte without specks and pinholes")]
    }

    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::float(
                "min_part",
                0.01,
                "parts with fewer pixels than this fraction of the largest part are removed (0: keep all)",
            ),
            ParamSpec::float(
                "max_hole",
                0.02,
                "enclosed holes with fewer pixels than this fraction of the object's area are filled (0: keep all)",
            ),
        ]
    }

    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        params.decode::<P>().map_err(|e| NodeError::new(format!("parameters: {e}")))?.check()
    }

    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let p: P = ctx.params()?;
        p.check()?;
        let MaskValue(mask) = ctx.input::<MaskValue>("matte")?;
        crate::shape::check_matte(mask)?;
        let (cleaned, changes) = clean(mask, p.min_part, p.max_hole);
        for message in warnings(&changes, &p) {
            ctx.warn(message);
        }
        Ok(Outputs::from([("matte".to_string(), Value::Mask(MaskValue(cleaned)))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bssrdf_api::Grid;

    /// A disc of radius `r` centred in a `w` x `h` mask.
    fn disc(w: usize, h: usize, r: f64) -> Mask {
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let data = (0..w * h)
            .map(|p| {
                let (x, y) = ((p % w) as f64 + 0.5 - cx, (p / w) as f64 + 0.5 - cy);
                x * x + y * y <= r * r
            })
            .collect();
        Grid::from_vec(w, h, data)
    }

    fn set(mask: &mut Mask, pixels: &[(usize, usize)], value: bool) {
        for &(row, col) in pixels {
            let i = mask.index(row, col);
            mask.data[i] = value;
        }
    }

    fn count(mask: &Mask) -> usize {
        mask.data.iter().filter(|&&m| m).count()
    }

    #[test]
    fn specks_and_pinholes_go_and_the_object_comes_back_exactly() {
        let truth = disc(80, 60, 20.0);
        let mut damaged = truth.clone();
        // Specks at the border and in a corner, one of two pixels, and a 3 x 3 pinhole.
        set(&mut damaged, &[(0, 0), (59, 79), (5, 70), (5, 71), (30, 2)], true);
        set(&mut damaged, &[(29, 39), (29, 40), (29, 41), (30, 39), (30, 40), (30, 41), (31, 39), (31, 40)], false);
        let (cleaned, changes) = clean(&damaged, 0.01, 0.02);
        assert_eq!(cleaned, truth);
        assert_eq!(
            changes,
            Changes { parts_removed: 4, pixels_removed: 5, holes_filled: 1, pixels_filled: 8 },
            "the changes are counted"
        );
    }

    #[test]
    fn a_second_piece_and_a_real_hole_stay_as_drawn() {
        let mut two = disc(100, 60, 20.0);
        // A second piece of 5 x 5 (2 % of the disc) far from the first.
        for row in 5..10 {
            for col in 90..95 {
                set(&mut two, &[(row, col)], true);
            }
        }
        // A hole of 15 % of the object: a ring, which is kept open.
        let mut ring = disc(100, 60, 20.0);
        let inner = disc(100, 60, 8.0);
        for p in 0..ring.len() {
            ring.data[p] &= !inner.data[p];
        }
        let (cleaned, changes) = clean(&two, 0.01, 0.02);
        assert_eq!(cleaned, two, "a part above min_part stays");
        assert_eq!(changes, Changes::default());
        let (cleaned, changes) = clean(&ring, 0.01, 0.02);
        assert_eq!(cleaned, ring, "a hole above max_hole stays");
        assert_eq!(changes, Changes::default());
        // ...unless the thresholds say otherwise.
        let (cleaned, _) = clean(&ring, 0.01, 0.5);
        assert_eq!(count(&cleaned), count(&disc(100, 60, 20.0)));
    }

    #[test]
    fn connectivity_is_eight_for_the_object_and_four_for_holes() {
        // A pixel touching a 3 x 3 block only at a corner belongs to it.
        let mut m = Grid::filled(8, 8, false);
        for row in 2..5 {
            for col in 2..5 {
                set(&mut m, &[(row, col)], true);
            }
        }
        set(&mut m, &[(1, 1)], true);
        let (cleaned, changes) = clean(&m, 0.5, 0.0);
        assert_eq!(cleaned, m, "a corner-connected pixel is part of the object");
        assert_eq!(changes.parts_removed, 0);
        // Background that reaches the outside only through corners is enclosed: a 6 x 6
        // square with a 2 x 2 hole, a pixel (2, 2) diagonal to it, and the corner (1, 1) open.
        let mut square = Grid::filled(8, 8, false);
        for row in 1..7 {
            for col in 1..7 {
                set(&mut square, &[(row, col)], true);
            }
        }
        set(&mut square, &[(3, 3), (3, 4), (4, 3), (4, 4), (2, 2), (1, 1)], false);
        let (filled, changes) = clean(&square, 0.0, 0.5);
        assert_eq!(changes.holes_filled, 2);
        assert_eq!(changes.pixels_filled, 5);
        assert_eq!(count(&filled), 35, "the open corner stays background");
    }

    #[test]
    fn zero_thresholds_change_nothing() {
        let mut m = disc(50, 50, 12.0);
        set(&mut m, &[(0, 0), (25, 25)], true);
        set(&mut m, &[(25, 24)], false);
        let (cleaned, changes) = clean(&m, 0.0, 0.0);
        assert_eq!(cleaned, m);
        assert_eq!(changes, Changes::default());
    }

    #[test]
    fn every_change_is_a_warning_and_a_clean_matte_has_none() {
        use crate::io::testutil::run_warned;
        let mut m = disc(50, 50, 12.0);
        set(&mut m, &[(0, 0), (49, 49)], true);
        set(&mut m, &[(25, 24)], false);
        let (out, warnings) = run_warned(&CleanMatte, &[], vec![("matte", Value::Mask(MaskValue(m)))]).unwrap();
        assert_eq!(out["matte"], Value::Mask(MaskValue(disc(50, 50, 12.0))));
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        assert!(
            warnings[0].starts_with("removed 2 stray parts of the input `matte` (2 pixels in all)"),
            "{warnings:?}"
        );
        assert!(warnings[0].contains("`min_part` = 0.01"), "{warnings:?}");
        assert!(
            warnings[1].starts_with("filled 1 enclosed hole of the input `matte` (1 pixel in all)"),
            "{warnings:?}"
        );
        assert!(warnings[1].contains("`max_hole` = 0.02"), "{warnings:?}");
        let (_, none) =
            run_warned(&CleanMatte, &[], vec![("matte", Value::Mask(MaskValue(disc(50, 50, 12.0))))]).unwrap();
        assert!(none.is_empty(), "{none:?}");
    }

    #[test]
    fn bad_input_and_parameters_are_named() {
        use crate::io::testutil::run;
        let empty = Value::Mask(MaskValue(Grid::filled(10, 10, false)));
        let err = run(&CleanMatte, &[], vec![("matte", empty)]).unwrap_err().to_string();
        assert!(err.contains("matte") && err.contains("empty"), "{err}");
        let m = Value::Mask(MaskValue(disc(20, 20, 5.0)));
        let err = run(&CleanMatte, &[("max_hole", ron::Value::Number((-0.5).into()))], vec![("matte", m.clone())])
            .unwrap_err()
            .to_string();
        assert!(err.contains("max_hole"), "{err}");
        let err = run(&CleanMatte, &[("min_part", ron::Value::Number(2.0.into()))], vec![("matte", m)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("min_part"), "{err}");
    }
}
