//! The exact area of a union of equal discs (not a plugin), for the `modes` region.
//!
//! Green's theorem: the area of a union is ½∮(x dy − y dx) over its boundary, and the
//! boundary of a union of discs is made of the arcs of each circle that no other disc
//! covers. For a circle (c, r) and an uncovered arc from angle t1 to t2 (counter-
//! clockwise) the integral is r²(t2 − t1) + r·c_x(sin t2 − sin t1) − r·c_y(cos t2 −
//! cos t1). Summing over all uncovered arcs is exact: the only error is rounding
//! (the tests compare against Monte Carlo and closed forms).
//!
//! Why equal discs are enough: at one future step, every kept mode of `modes` has the
//! same sigma_j (tubes) or the same ellipse translated (ellipses share S_j and the
//! heading frame), and an ellipse union becomes a disc union under the affine map that
//! whitens the ellipse (areas scale by its determinant). With equal radii no disc lies
//! strictly inside another; coincident discs (modes that agree) are counted once.
//!
//! Speed: the arcs are found without trigonometry — the ends of the arc of circle i
//! covered by circle k are the unit vectors u rotated by ±α with cos α = d/2r — and
//! sorted by a pseudo-angle (a monotone, division-free stand-in for atan2). Only each
//! uncovered arc needs one atan2, for its length.
use std::f64::consts::PI;

/// One arc, as the pseudo-angles of its ends (start ≤ end) and its end unit vectors.
#[derive(Debug, Clone, Copy)]
struct Arc {
    s: f64,
    e: f64,
    sv: [f64; 2],
    ev: [f64; 2],
}

/// Scratch space reused across the steps of one sample.
#[derive(Debug, Default)]
pub struct UnionScratch {
    centres: Vec<[f64; 2]>,
    arcs: Vec<Arc>,
    pairs: Vec<(usize, usize, [f64; 2], [f64; 2])>,
}

/// A monotone stand-in for the angle of a *unit* vector, in [0, 4): the quadrant plus
/// a coordinate that grows with the angle inside it (sin, −cos, −sin, cos), so 0, 1, 2,
/// 3 at 0, π/2, π, 3π/2 and no division. A key difference below 2 means an angle
/// difference below π.
#[inline]
fn pseudo_angle(x: f64, y: f64) -> f64 {
    if y >= 0.0 {
        if x >= 0.0 {
            y
        } else {
            1.0 - x
        }
    } else if x < 0.0 {
        2.0 - y
    } else {
        3.0 + x
    }
}

/// Counter-clockwise angle from unit vector `a` to `b`, given their pseudo-angle gap
/// `dk` in [0, 4) (which settles the half-turn that rounding could blur in atan2).
#[inline]
fn ccw_angle(a: [f64; 2], b: [f64; 2], dk: f64) -> f64 {
    let t = (a[0] * b[1] - a[1] * b[0]).atan2(a[0] * b[0] + a[1] * b[1]);
    if dk >= 2.0 {
        // True angle in [π, 2π): atan2 gives it minus 2π (or ±π, or ~0 from rounding).
        if t < PI / 2.0 {
            t + 2.0 * PI
        } else {
            t
        }
    } else if t < -PI / 2.0 {
        // True angle in [0, π): a rounding flip of π.
        t + 2.0 * PI
    } else {
        t.max(0.0)
    }
}

/// Green's integral ½∮ over the arc of circle (c, r) from unit vector a to b (ccw).
#[inline]
fn arc_term(c: [f64; 2], r: f64, a: [f64; 2], b: [f64; 2], angle: f64) -> f64 {
    0.5 * (r * r * angle + r * (c[0] * (b[1] - a[1]) - c[1] * (b[0] - a[0])))
}

/// Area of the union of the discs of radius `r` at `centres`. r <= 0 (or NaN) gives 0,
/// r = +inf gives +inf.
pub fn union_area(centres: &[[f64; 2]], r: f64, scratch: &mut UnionScratch) -> f64 {
    if centres.is_empty() || r.is_nan() || r <= 0.0 {
        return 0.0;
    }
    if r.is_infinite() {
        return f64::INFINITY;
    }
    let disc = PI * r * r;
    if centres.len() == 1 {
        return disc;
    }
    // Relative to the first centre, so that the c·r terms of far-away samples do not
    // cancel in rounding; coincident centres (closer than 1e-12 r) count once.
    let o = centres[0];
    scratch.centres.clear();
    let tiny = (1e-12 * r) * (1e-12 * r);
    for c in centres {
        let p = [c[0] - o[0], c[1] - o[1]];
        let dup = scratch
            .centres
            .iter()
            .any(|q| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) <= tiny);
        if !dup {
            scratch.centres.push(p);
        }
    }
    let n = scratch.centres.len();
    // The arc of circle i covered by circle k, for every overlapping pair (i < k); the
    // arc of k covered by i is its point reflection (−start .. −end: a half turn).
    scratch.pairs.clear();
    let four_r2 = 4.0 * r * r;
    let half_inv_r = 0.5 / r;
    for i in 0..n {
        for k in i + 1..n {
            let (ci, ck) = (scratch.centres[i], scratch.centres[k]);
            let (dx, dy) = (ck[0] - ci[0], ck[1] - ci[1]);
            let d2 = dx * dx + dy * dy;
            if d2 >= four_r2 {
                continue;
            }
            let d = d2.sqrt();
            let inv = 1.0 / d;
            let (ux, uy) = (dx * inv, dy * inv);
            let ca = d * half_inv_r;
            let sa = (1.0 - ca * ca).max(0.0).sqrt();
            let start = [ux * ca + uy * sa, uy * ca - ux * sa];
            let end = [ux * ca - uy * sa, uy * ca + ux * sa];
            scratch.pairs.push((i, k, start, end));
        }
    }
    if scratch.pairs.is_empty() {
        return n as f64 * disc;
    }
    let mut total = 0.0;
    for i in 0..n {
        total += uncovered_boundary(i, r, scratch);
    }
    total
}

/// Green's integral over the arcs of circle `i` that no other disc covers.
fn uncovered_boundary(i: usize, r: f64, scratch: &mut UnionScratch) -> f64 {
    let c = scratch.centres[i];
    scratch.arcs.clear();
    for &(a, b, start, end) in &scratch.pairs {
        let (sv, ev) = if a == i {
            (start, end)
        } else if b == i {
            ([-start[0], -start[1]], [-end[0], -end[1]])
        } else {
            continue;
        };
        let (s, e) = (pseudo_angle(sv[0], sv[1]), pseudo_angle(ev[0], ev[1]));
        if s <= e {
            scratch.arcs.push(Arc { s, e, sv, ev });
        } else {
            // Wraps through angle 0: split at (1, 0).
            let x = [1.0, 0.0];
            scratch.arcs.push(Arc {
                s,
                e: 4.0,
                sv,
                ev: x,
            });
            scratch.arcs.push(Arc {
                s: 0.0,
                e,
                sv: x,
                ev,
            });
        }
    }
    if scratch.arcs.is_empty() {
        return PI * r * r;
    }
    scratch.arcs.sort_unstable_by(|a, b| a.s.total_cmp(&b.s));
    let first = scratch.arcs[0];
    let (mut end, mut end_v) = (first.e, first.ev);
    let mut sum = 0.0;
    for a in &scratch.arcs[1..] {
        if a.s > end {
            // An uncovered gap from `end` to `a.s`.
            let angle = ccw_angle(end_v, a.sv, a.s - end);
            sum += arc_term(c, r, end_v, a.sv, angle);
        }
        if a.e > end {
            end = a.e;
            end_v = a.ev;
        }
    }
    // The gap that wraps from the last covered end round to the first start.
    let dk = first.s + 4.0 - end;
    if dk > 0.0 {
        let angle = ccw_angle(end_v, first.sv, dk);
        sum += arc_term(c, r, end_v, first.sv, angle);
    }
    sum
}

#[cfg(test)]
mod tests {
    use super::*;

    fn area(c: &[[f64; 2]], r: f64) -> f64 {
        union_area(c, r, &mut UnionScratch::default())
    }

    /// The lens of two unit discs at distance d: 2 acos(d/2) − (d/2)·sqrt(4 − d²).
    fn lens(d: f64) -> f64 {
        2.0 * (d / 2.0).acos() - d / 2.0 * (4.0 - d * d).sqrt()
    }

    #[test]
    fn closed_forms() {
        let tol = 1e-12;
        assert!((area(&[[3.0, 4.0]], 2.0) - 4.0 * PI).abs() < tol);
        // Two discs at every distance, both orders, shifted far from the origin.
        for &d in &[1e-9, 0.3, 1.0, 1.7, 1.999999, 2.0, 5.0] {
            let want = 2.0 * PI - if d < 2.0 { lens(d) } else { 0.0 };
            for (a, b) in [([1e3, -7.0], [1e3 + d, -7.0]), ([0.0, d], [0.0, 0.0])] {
                let got = area(&[a, b], 1.0);
                assert!((got - want).abs() < 1e-9, "d {d}: {got} vs {want}");
            }
        }
        // Coincident discs count once; three discs through a common point.
        assert!((area(&[[1.0, 1.0]; 6], 1.0) - PI).abs() < tol);
        let s = 3f64.sqrt() / 2.0;
        let tri = [[0.0, 1.0], [-s, -0.5], [s, -0.5]];
        // Union of three unit discs whose centres are a unit equilateral triangle's
        // circumcircle (radius 1): each pair's centres are √3 apart.
        let pair = lens(3f64.sqrt());
        // Inclusion–exclusion: the triple intersection is the single point 0.
        let want = 3.0 * PI - 3.0 * pair;
        assert!((area(&tri, 1.0) - want).abs() < 1e-9);
        assert_eq!(area(&tri, 0.0), 0.0);
        assert_eq!(area(&tri, f64::INFINITY), f64::INFINITY);
    }
}
