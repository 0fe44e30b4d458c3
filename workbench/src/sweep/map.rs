//! The sweep map: two swept keys as axes, each run a cell coloured by its class, and the
//! linear analysis' rho = 1 line of each partition (the sampled, delayed loop of the
//! design report) drawn over it from a finer grid of design reports.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use rayon::prelude::*;

use super::{Axis, Point, Row, radii_at};
use crate::analyze::Class;

/// Why no map was drawn.
pub(crate) enum NoMap {
    /// Not two numeric axes: nothing to draw, not an error.
    Skipped(String),
    /// Drawing failed.
    Failed(String),
}

/// Points per side of the grid of design reports the rho = 1 lines come from.
const FINE: usize = 41;

fn colour(class: &str) -> RGBColor {
    match class {
        "settled" => RGBColor(46, 160, 67),
        "stick_slip" => RGBColor(230, 159, 0),
        "chatter" => RGBColor(86, 180, 233),
        "saturated" => RGBColor(204, 121, 167),
        "diverged" => RGBColor(213, 94, 0),
        "not_settled" => RGBColor(240, 228, 66),
        "overbooked" => RGBColor(60, 60, 60),
        _ => RGBColor(128, 128, 128),
    }
}

fn partition_colour(i: usize) -> RGBColor {
    [
        RGBColor(0, 0, 0),
        RGBColor(200, 0, 0),
        RGBColor(0, 70, 160),
        RGBColor(130, 0, 130),
    ][i % 4]
}

/// Cell edges around sorted values: midpoints, the outer ones mirrored.
fn edges(v: &[f64]) -> Vec<f64> {
    if v.len() == 1 {
        let w = v[0].abs().max(1.0) * 0.1;
        return vec![v[0] - w, v[0] + w];
    }
    let mut e = Vec::with_capacity(v.len() + 1);
    e.push(v[0] - (v[1] - v[0]) / 2.0);
    for w in v.windows(2) {
        e.push((w[0] + w[1]) / 2.0);
    }
    e.push(v[v.len() - 1] + (v[v.len() - 1] - v[v.len() - 2]) / 2.0);
    e
}

/// Segments where `f - 1` changes sign on a grid (marching squares, linear interpolation
/// on the cell edges).
fn contour(xs: &[f64], ys: &[f64], f: &[Vec<f64>]) -> Vec<[(f64, f64); 2]> {
    let mut out = Vec::new();
    for i in 0..xs.len() - 1 {
        for j in 0..ys.len() - 1 {
            let c = [
                (xs[i], ys[j], f[i][j] - 1.0),
                (xs[i + 1], ys[j], f[i + 1][j] - 1.0),
                (xs[i + 1], ys[j + 1], f[i + 1][j + 1] - 1.0),
                (xs[i], ys[j + 1], f[i][j + 1] - 1.0),
            ];
            let mut cross = Vec::new();
            for k in 0..4 {
                let (a, b) = (c[k], c[(k + 1) % 4]);
                if a.2.is_finite() && b.2.is_finite() && (a.2 < 0.0) != (b.2 < 0.0) {
                    let s = a.2 / (a.2 - b.2);
                    cross.push((a.0 + s * (b.0 - a.0), a.1 + s * (b.1 - a.1)));
                }
            }
            if cross.len() >= 2 {
                out.push([cross[0], cross[1]]);
            }
            if cross.len() == 4 {
                out.push([cross[2], cross[3]]);
            }
        }
    }
    out
}

/// Draws the map of the first two axes into `png`.
pub(crate) fn draw(
    png: &Path,
    config: &Path,
    base: &toml::Table,
    axes: &[Axis],
    rows: &[Row],
) -> Result<PathBuf, NoMap> {
    let (xv, yv) = grid(axes)?;
    crate::plot::font().map_err(|e| NoMap::Failed(e.to_string()))?;
    let fail = |e: &dyn std::fmt::Display| NoMap::Failed(e.to_string());
    let (xe, ye) = (edges(&xv), edges(&yv));
    let (x0, x1) = (xe[0].min(xe[xe.len() - 1]), xe[0].max(xe[xe.len() - 1]));
    let (y0, y1) = (ye[0].min(ye[ye.len() - 1]), ye[0].max(ye[ye.len() - 1]));

    let (fx, fy, fields) = rho_fields(config, base, axes, (x0, x1), (y0, y1));

    let root = BitMapBackend::new(png, (1000, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (plot, legend) = root.split_horizontally(760);
    let mut chart = ChartBuilder::on(&plot)
        .caption(
            format!(
                "{}: {} x {}",
                config
                    .file_name()
                    .map(|f| f.to_string_lossy())
                    .unwrap_or_default(),
                axes[0].key,
                axes[1].key
            ),
            ("sans-serif", 18),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| fail(&e))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(axes[0].key.as_str())
        .y_desc(axes[1].key.as_str())
        .draw()
        .map_err(|e| fail(&e))?;
    cells(&mut chart, rows, (&xe, &ye)).map_err(|e| fail(&e))?;
    rho_lines(&mut chart, (&fx, &fy), &fields).map_err(|e| fail(&e))?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| fail(&e))?;
    class_legend(&legend).map_err(|e| fail(&e))?;
    root.present().map_err(|e| fail(&e))?;
    Ok(png.to_owned())
}

/// The two axes' values: numeric and increasing, else no map (said why).
fn grid(axes: &[Axis]) -> Result<(Vec<f64>, Vec<f64>), NoMap> {
    if axes.len() != 2 {
        return Err(NoMap::Skipped(format!(
            "no map: it needs exactly two swept keys, not {}",
            axes.len()
        )));
    }
    let numbers = |a: &Axis| -> Option<Vec<f64>> {
        a.values
            .iter()
            .map(|v| v.as_float().or_else(|| v.as_integer().map(|i| i as f64)))
            .collect()
    };
    let (Some(xv), Some(yv)) = (numbers(&axes[0]), numbers(&axes[1])) else {
        return Err(NoMap::Skipped("no map: a swept key is not numeric".into()));
    };
    if [&xv, &yv]
        .iter()
        .any(|v| v.windows(2).any(|w| w[1] <= w[0]))
    {
        return Err(NoMap::Skipped(
            "no map: a swept key's values are not increasing".into(),
        ));
    }
    Ok((xv, yv))
}

/// The map's chart: the PNG's, in the axes' values.
type Chart<'a> = ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A drawing error of the PNG.
type DrawError = DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>;

/// Each run a cell between its grid `edges`, coloured by its class.
fn cells(chart: &mut Chart<'_>, rows: &[Row], (xe, ye): (&[f64], &[f64])) -> Result<(), DrawError> {
    let ny = ye.len() - 1;
    for r in rows {
        let (i, j) = (r.index / ny, r.index % ny);
        chart.draw_series(std::iter::once(Rectangle::new(
            [(xe[i], ye[j]), (xe[i + 1], ye[j + 1])],
            colour(&r.class).filled(),
        )))?;
    }
    Ok(())
}

/// Each partition's rho = 1 line over the fine grid, labelled (or, where it does not
/// cross the map, which side of 1 the map is on).
fn rho_lines(
    chart: &mut Chart<'_>,
    (fx, fy): (&[f64], &[f64]),
    fields: &Fields,
) -> Result<(), DrawError> {
    for (k, (name, f)) in fields.iter().enumerate() {
        let style = ShapeStyle::from(partition_colour(k)).stroke_width(2);
        let segments = contour(fx, fy, f);
        // A partition whose loop is on one side of rho = 1 over the whole map says which.
        let label = if segments.is_empty() {
            let above = f
                .iter()
                .flatten()
                .filter(|v| v.is_finite())
                .all(|v| *v >= 1.0);
            format!("{name}: rho {} 1 throughout", if above { ">" } else { "<" })
        } else {
            format!("rho = 1, {name}")
        };
        chart
            .draw_series(
                segments
                    .into_iter()
                    .map(|s| PathElement::new(s.to_vec(), style)),
            )?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    Ok(())
}

/// Each partition's spectral radius over the fine grid, `[x][y]`.
type Fields = BTreeMap<String, Vec<Vec<f64>>>;

/// The design reports on a finer grid than the sweep's, for the rho = 1 lines: the grid's
/// x and y values, and each partition's spectral radius over it.
fn rho_fields(
    config: &Path,
    base: &toml::Table,
    axes: &[Axis],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> (Vec<f64>, Vec<f64>, Fields) {
    let fine = |lo: f64, hi: f64| -> Vec<f64> {
        (0..FINE)
            .map(|i| lo + (hi - lo) * i as f64 / (FINE - 1) as f64)
            .collect()
    };
    let integer = |a: &Axis| a.values.iter().all(toml::Value::is_integer);
    let (fx, fy) = (fine(x0, x1), fine(y0, y1));
    let as_value = |v: f64, int: bool| {
        if int {
            toml::Value::Integer(v.round() as i64)
        } else {
            toml::Value::Float(v)
        }
    };
    // Each point's design on the sweep's thread pool (the caller's `install`).
    let radii: Vec<_> = (0..FINE * FINE)
        .into_par_iter()
        .map(|n| {
            let (x, y) = (fx[n / FINE], fy[n % FINE]);
            let p: Point = vec![
                (axes[0].key.clone(), as_value(x, integer(&axes[0]))),
                (axes[1].key.clone(), as_value(y, integer(&axes[1]))),
            ];
            radii_at(config, base, &p).unwrap_or_default()
        })
        .collect();
    let mut fields: BTreeMap<String, Vec<Vec<f64>>> = BTreeMap::new();
    for (n, point) in radii.into_iter().enumerate() {
        for (name, rho) in point {
            fields
                .entry(name)
                .or_insert_with(|| vec![vec![f64::NAN; FINE]; FINE])[n / FINE][n % FINE] = rho;
        }
    }
    (fx, fy, fields)
}

/// The classes' colours, beside the map.
fn class_legend(
    legend: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
) -> Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>> {
    for (k, c) in Class::ALL
        .iter()
        .map(|c| c.name())
        .chain(["failed"])
        .enumerate()
    {
        let y = 60 + 28 * k as i32;
        legend.draw(&Rectangle::new([(10, y), (30, y + 18)], colour(c).filled()))?;
        legend.draw(&Text::new(c, (38, y + 2), ("sans-serif", 15)))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every class, and `failed`, has a colour of its own on the map.
    #[test]
    fn each_class_has_its_own_colour() {
        let names: Vec<&str> = Class::ALL
            .iter()
            .map(|c| c.name())
            .chain(["failed"])
            .collect();
        let mut colours: Vec<(u8, u8, u8)> = names
            .iter()
            .map(|n| {
                let RGBColor(r, g, b) = colour(n);
                (r, g, b)
            })
            .collect();
        colours.sort_unstable();
        colours.dedup();
        assert_eq!(colours.len(), names.len(), "{names:?}");
    }
}
