//! The region gallery (issue 18): per group of cells that share every axis but the
//! region, one figure of six test samples (at fixed quantiles of sigma,
//! [`crate::pipeline::gallery`]) — each panel the observed history (grey), the truth
//! (black, dots at the drawn steps), the K modes (thin, the top mode solid) and every
//! region's calibrated set at a third, two thirds and all of the horizon, one colour
//! per region. Drawn from `cells/<id>/gallery.json`.
use super::{colour, titled, write_figure, Figure};
use crate::config::{Cell, Experiment};
use crate::pipeline::gallery::{Gallery, GallerySample, ShapeRecord};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// (the group's other axes, its cells with a gallery: (region label, gallery)).
type Group = (Vec<(String, String)>, Vec<(String, Gallery)>);

fn region_label(c: &Cell) -> String {
    c.axes
        .iter()
        .find(|(a, _)| a == "region" || a == "score")
        .map(|(_, v)| v.clone())
        .unwrap_or_else(|| c.config.region.name.clone())
}

fn groups(dir: &Path, exp: &Experiment) -> Result<Vec<Group>, String> {
    let mut out: Vec<Group> = Vec::new();
    for c in &exp.cells {
        let path = dir.join("cells").join(&c.id).join("gallery.json");
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let g: Gallery =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let key: Vec<(String, String)> = c
            .axes
            .iter()
            .filter(|(a, _)| a != "region" && a != "score")
            .cloned()
            .collect();
        let entry = (region_label(c), g);
        match out.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(entry),
            None => out.push((key, vec![entry])),
        }
    }
    Ok(out)
}

/// The outline of a shape as a closed polygon (`None` for the plane).
fn outline(s: &ShapeRecord) -> Option<Vec<(f64, f64)>> {
    let (centre, corners, angle): ([f64; 2], Vec<(f64, f64)>, f64) = match *s {
        ShapeRecord::Plane => return None,
        ShapeRecord::Ellipse {
            centre,
            semi,
            angle,
        } => {
            let pts = (0..=64)
                .map(|k| {
                    let t = k as f64 / 64.0 * std::f64::consts::TAU;
                    (semi[0] * t.cos(), semi[1] * t.sin())
                })
                .collect();
            (centre, pts, angle)
        }
        ShapeRecord::Rect {
            centre,
            half,
            angle,
        } => {
            let [a, b] = half;
            (
                centre,
                vec![(-a, -b), (a, -b), (a, b), (-a, b), (-a, -b)],
                angle,
            )
        }
    };
    let (s, c) = angle.sin_cos();
    Some(
        corners
            .into_iter()
            .map(|(u, v)| (centre[0] + c * u - s * v, centre[1] + s * u + c * v))
            .collect(),
    )
}

/// The panel's square extent: every trajectory point, and the regions up to three
/// times the trajectories' own span (a wide region is cut, not the agents shrunk).
fn extent(sample: &GallerySample, regions: &[(String, &GallerySample)]) -> [f64; 4] {
    let pts = sample
        .history
        .iter()
        .chain(&sample.truth)
        .chain(sample.modes.iter().flatten());
    let mut b = [f64::INFINITY, f64::INFINITY, -f64::INFINITY, -f64::INFINITY];
    for p in pts {
        b = [
            b[0].min(p[0]),
            b[1].min(p[1]),
            b[2].max(p[0]),
            b[3].max(p[1]),
        ];
    }
    let span = (b[2] - b[0]).max(b[3] - b[1]).max(2.0);
    let (cx, cy) = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
    let mut half = span / 2.0 * 1.1;
    for (_, s) in regions {
        for (_, shapes) in &s.regions {
            for p in shapes.iter().filter_map(outline).flatten() {
                let d = (p.0 - cx).abs().max((p.1 - cy).abs());
                half = half.max(d.min(1.5 * span));
            }
        }
    }
    [cx - half, cy - half, cx + half, cy + half]
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    n: usize,
    regions: &[(String, &GallerySample)],
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let s = regions[0].1;
    let [x0, y0, x1, y1] = extent(s, regions);
    let q = format!(
        "sample {n}: sigma quantile {:.2} (sigma {:.3})",
        s.sigma_quantile, s.sigma
    );
    let mut chart = ChartBuilder::on(area)
        .caption(q, ("sans-serif", 14))
        .margin(6)
        .x_label_area_size(28)
        .y_label_area_size(40)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("x (m, agent frame)")
        .y_desc("y (m)")
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    for (r, (label, g)) in regions.iter().enumerate() {
        let c = colour(r);
        for (_, shapes) in &g.regions {
            for poly in shapes.iter().filter_map(outline) {
                chart
                    .draw_series(std::iter::once(PathElement::new(poly, c.stroke_width(2))))
                    .map_err(err)?;
            }
        }
        // An invisible point carries the legend entry of the region.
        chart
            .draw_series(std::iter::once(Circle::new((x0, y0), 0, c.filled())))
            .map_err(err)?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], c.stroke_width(2)));
    }
    let xy = |v: &[[f64; 2]]| v.iter().map(|p| (p[0], p[1])).collect::<Vec<_>>();
    let top = s
        .probs
        .iter()
        .enumerate()
        .fold(0, |b, (k, p)| if *p > s.probs[b] { k } else { b });
    for (k, m) in s.modes.iter().enumerate() {
        let style = BLUE.mix(if k == top { 0.9 } else { 0.35 });
        chart
            .draw_series(LineSeries::new(xy(m), style.stroke_width(1)))
            .map_err(err)?;
    }
    chart
        .draw_series(LineSeries::new(
            xy(&s.history),
            RGBColor(150, 150, 150).stroke_width(2),
        ))
        .map_err(err)?;
    chart
        .draw_series(LineSeries::new(xy(&s.truth), BLACK.stroke_width(2)))
        .map_err(err)?;
    let marks = regions[0].1.regions.iter().map(|(j, _)| {
        let p = s.truth[*j];
        Circle::new((p[0], p[1]), 3, BLACK.filled())
    });
    chart.draw_series(marks).map_err(err)?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .label_font(("sans-serif", 11))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(err)?;
    Ok(())
}

fn figure<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    entries: &[(String, Gallery)],
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let root = root
        .titled(title, ("sans-serif", 18))
        .map_err(|e| e.to_string())?;
    let n = entries[0].1.samples.len();
    let panels = root.split_evenly((2, n.div_ceil(2).max(1)));
    for (i, area) in panels.iter().enumerate().take(n) {
        let regions: Vec<(String, &GallerySample)> = entries
            .iter()
            .filter_map(|(l, g)| g.samples.get(i).map(|s| (l.clone(), s)))
            .collect();
        panel(area, i + 1, &regions)?;
    }
    root.present().map_err(|e| e.to_string())
}

struct GalleryFigure<'a> {
    title: &'a str,
    entries: &'a [(String, Gallery)],
}

impl Figure for GalleryFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<(), String> {
        figure(root, self.title, self.entries)
    }
}

/// Write `plots/gallery-<n>.svg` (and `.png` with a font) per group; returns the files.
pub fn plot_gallery(dir: &Path, exp: &Experiment, png: bool) -> Result<Vec<PathBuf>, String> {
    let mut written = Vec::new();
    for (g, (key, entries)) in groups(dir, exp)?.iter().enumerate() {
        let what = "calibrated regions at 1/3, 2/3 and 3/3 of the horizon";
        let title = titled(&exp.name, what, key);
        let fig = GalleryFigure {
            title: &title,
            entries,
        };
        let stem = format!("gallery-{:02}", g + 1);
        written.extend(write_figure(dir, &stem, (1500, 1000), png, &fig)?);
    }
    Ok(written)
}
