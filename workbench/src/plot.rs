//! `analyze --plot`: a figure like the seed paper's Figs. 2 and 3: motor position and
//! K_G q_L against the reference, velocity, torque, and the backlash gap with contact mode
//! shaded (the last two from the emulator's truth, when its MCAP is given).

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::analyze::Sample;

/// Where the text font is looked for (Debian's `fonts-dejavu-core`); `HIL_PLOT_FONT`
/// overrides it.
pub const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Why the figure could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// No TTF font for the labels.
    #[error(
        "no font for the plot labels: install fonts-dejavu-core, or set HIL_PLOT_FONT to a .ttf file"
    )]
    NoFont,
    /// Drawing or writing the PNG failed.
    #[error("plot {path}: {message}")]
    Draw {
        /// The output file.
        path: String,
        /// What failed.
        message: String,
    },
}

/// Registers the label font once (see [`FONT_PATHS`]); for any figure drawn with plotters.
pub fn font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        let candidates = std::env::var("HIL_PLOT_FONT")
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| (*s).to_owned()));
        for p in candidates {
            if let Ok(bytes) = std::fs::read(&p) {
                // Registered once for the process; plotters keeps a 'static reference.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    });
    if ok { Ok(()) } else { Err(PlotError::NoFont) }
}

/// Min/max per time bin, like an oscilloscope: a trace far denser than the pixels (a
/// chatter at the sample rate) stays a readable band instead of a solid fill.
pub fn envelope(points: Vec<(f64, f64)>, bins: usize) -> Vec<(f64, f64)> {
    if points.len() <= 2 * bins {
        return points;
    }
    let (t0, t1) = (points[0].0, points[points.len() - 1].0);
    let width = (t1 - t0) / bins as f64;
    let mut out = Vec::with_capacity(2 * bins);
    let mut i = 0;
    for b in 0..bins {
        let end = t0 + width * (b + 1) as f64;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let (mut t_lo, mut t_hi) = (0.0, 0.0);
        while i < points.len() && (points[i].0 <= end || b == bins - 1) {
            let (t, v) = points[i];
            if v < lo {
                (lo, t_lo) = (v, t);
            }
            if v > hi {
                (hi, t_hi) = (v, t);
            }
            i += 1;
        }
        if lo.is_finite() {
            // Keep the time order of the extremes so the trace is drawn left to right.
            if t_lo <= t_hi {
                out.extend([(t_lo, lo), (t_hi, hi)]);
            } else {
                out.extend([(t_hi, hi), (t_lo, lo)]);
            }
        }
    }
    out
}

fn range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        return -1.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(1e-9);
    (lo - pad)..(hi + pad)
}

/// One line of a panel: legend, colour, points.
type Trace<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

/// Whether a figure can be written at `out`: its directory exists. Checked before the
/// logs are read, so that a mistyped path is said at once rather than after the analysis
/// (whose error from the PNG encoder would not name the cause plainly).
pub fn check_out(out: &Path) -> Result<(), PlotError> {
    let dir = match out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if dir.is_dir() {
        Ok(())
    } else {
        Err(PlotError::Draw {
            path: out.display().to_string(),
            message: format!("no such directory {}", dir.display()),
        })
    }
}

/// Draws the figure to `out` (PNG).
pub fn plot(
    out: &Path,
    title: &str,
    s: &[Sample],
    truth: &[(f64, f64, f64, f64, bool)],
) -> Result<(), PlotError> {
    font()?;
    let err = |e: String| PlotError::Draw {
        path: out.display().to_string(),
        message: e,
    };
    let root = BitMapBackend::new(out, (1400, 1500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (head, body) = root.split_vertically(50);
    head.titled(title, ("sans-serif", 26))
        .map_err(|e| err(e.to_string()))?;
    let panels = body.split_evenly((4, 1));
    let t = range(s.iter().map(|x| x.t_s));
    let draw = |area: &Area<'_>, caption: &str, y_label: &str, series, shade: &[(f64, f64)]| {
        panel(area, t.clone(), caption, y_label, series, shade)
    };
    let contact = contact_intervals(truth);
    let mut positions = vec![
        (
            "reference",
            BLACK,
            s.iter().map(|x| (x.t_s, x.reference_rad)).collect(),
        ),
        ("q_M", BLUE, s.iter().map(|x| (x.t_s, x.q_m)).collect()),
    ];
    if !truth.is_empty() {
        // K_G q_L = d + q_M, from the truth's own gap coordinate.
        positions.push((
            "K_G q_L",
            RED,
            truth.iter().map(|w| (w.0, w.3 + w.1)).collect(),
        ));
    }
    draw(
        &panels[0],
        "motor position and load position x K_G",
        "[rad]",
        positions,
        &[],
    )
    .map_err(err)?;
    draw(
        &panels[1],
        "motor velocity",
        "[rad/s]",
        vec![(
            "qdot_M",
            BLUE,
            s.iter().map(|x| (x.t_s, x.qdot_m)).collect(),
        )],
        &[],
    )
    .map_err(err)?;
    draw(
        &panels[2],
        "torque command",
        "[Nm]",
        vec![(
            "tau",
            RGBColor(0, 128, 0),
            s.iter().map(|x| (x.t_s, x.torque_nm)).collect(),
        )],
        &[],
    )
    .map_err(err)?;
    if truth.is_empty() {
        panels[3]
            .titled(
                "backlash gap: give the emulator's MCAP to draw it",
                ("sans-serif", 18),
            )
            .map_err(|e| err(e.to_string()))?;
    } else {
        let gap = vec![(
            "gap d = K_G q_L - q_M (contact shaded)",
            RGBColor(128, 0, 128),
            truth.iter().map(|w| (w.0, w.3)).collect(),
        )];
        draw(&panels[3], "backlash gap", "[rad]", gap, &contact).map_err(err)?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// A drawing area of the figure.
type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// One panel: `series` over `t`, each as its min/max envelope, with `shade`'s intervals
/// shaded behind them.
fn panel(
    area: &Area<'_>,
    t: std::ops::Range<f64>,
    caption: &str,
    y_label: &str,
    series: Vec<Trace<'_>>,
    shade: &[(f64, f64)],
) -> Result<(), String> {
    let y = range(series.iter().flat_map(|(_, _, v)| v.iter().map(|p| p.1)));
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(80)
        .build_cartesian_2d(t.clone(), y.clone())
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(y_label)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| e.to_string())?;
    let fill = RGBColor(255, 220, 160).mix(0.6);
    chart
        .draw_series(
            shade
                .iter()
                .map(|&(a, b)| Rectangle::new([(a, y.start), (b, y.end)], fill.filled())),
        )
        .map_err(|e| e.to_string())?;
    for (name, color, points) in series {
        chart
            .draw_series(LineSeries::new(
                envelope(points, 1200),
                color.stroke_width(1),
            ))
            .map_err(|e| e.to_string())?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// The intervals the truth shows the gear in contact (`w.4`), the last one to its end.
fn contact_intervals(truth: &[(f64, f64, f64, f64, bool)]) -> Vec<(f64, f64)> {
    let mut contact = Vec::new();
    let mut start = None;
    for w in truth {
        match (w.4, start) {
            (true, None) => start = Some(w.0),
            (false, Some(a)) => {
                contact.push((a, w.0));
                start = None;
            }
            _ => {}
        }
    }
    if let (Some(a), Some(last)) = (start, truth.last()) {
        contact.push((a, last.0));
    }
    contact
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn envelope_keeps_the_extremes_of_every_bin() {
        // A +-1 chatter at every sample over a slow ramp: 10 000 points into 100 bins.
        let pts: Vec<(f64, f64)> = (0..10_000)
            .map(|k| {
                (
                    k as f64,
                    k as f64 * 1e-4 + if k % 2 == 0 { 1.0 } else { -1.0 },
                )
            })
            .collect();
        let e = envelope(pts.clone(), 100);
        assert_eq!(e.len(), 200);
        let max = e.iter().map(|p| p.1).fold(f64::MIN, f64::max);
        let min = e.iter().map(|p| p.1).fold(f64::MAX, f64::min);
        assert_eq!(max, pts.iter().map(|p| p.1).fold(f64::MIN, f64::max));
        assert_eq!(min, pts.iter().map(|p| p.1).fold(f64::MAX, f64::min));
        assert!(e.windows(2).all(|w| w[0].0 <= w[1].0), "time order kept");
        // Short traces are drawn as they are.
        assert_eq!(envelope(pts[..50].to_vec(), 100), pts[..50]);
    }
}
