//! `trainer plot RUN`: training curves from metrics.jsonl to SVG.

use std::path::Path;

use plotters::coord::Shift;
use plotters::coord::types::{RangedCoordf64, RangedCoordu64};
use plotters::prelude::*;

use crate::metrics_log::UpdateMetrics;

/// Why a plot could not be drawn.
#[derive(Debug)]
pub enum PlotError {
    /// The metrics log has no updates.
    Empty,
    /// The output path's extension is not `.svg` (the extension given).
    UnsupportedFormat(String),
    /// The plotting backend failed (its message).
    Draw(String),
}

impl std::fmt::Display for PlotError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PlotError::Empty => write!(f, "the metrics log has no updates to plot"),
            PlotError::UnsupportedFormat(ext) => {
                write!(f, "cannot write {ext:?} plots: use an .svg output path")
            }
            PlotError::Draw(message) => write!(f, "drawing failed: {message}"),
        }
    }
}

impl std::error::Error for PlotError {}

/// Longest series drawn: longer ones are averaged over consecutive buckets of updates, so
/// a 20,000-update run stays a small, readable SVG.
const MAX_POINTS: usize = 1000;

/// Means of consecutive buckets of `points`, at most `max_points` of them (each at its
/// bucket's last update).
pub fn bucket_means(points: &[(u64, f64)], max_points: usize) -> Vec<(u64, f64)> {
    let size = points.len().div_ceil(max_points.max(1)).max(1);
    points
        .chunks(size)
        .map(|chunk| {
            let mean = chunk.iter().map(|p| p.1).sum::<f64>() / chunk.len() as f64;
            (chunk[chunk.len() - 1].0, mean)
        })
        .collect()
}

fn draw(e: &dyn std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

type Panel<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordu64, RangedCoordf64>>;

/// One panel of the figure against updates, with its caption and grid drawn.
fn panel<'a, 'b>(
    area: &'a DrawingArea<SVGBackend<'b>, Shift>,
    caption: &str,
    updates: std::ops::Range<u64>,
    y: std::ops::Range<f64>,
) -> Result<Panel<'a, 'b>, PlotError> {
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(updates, y)
        .map_err(|e| draw(&e))?;
    chart
        .configure_mesh()
        .x_desc("update")
        .draw()
        .map_err(|e| draw(&e))?;
    Ok(chart)
}

/// Two panels: mean training return, and success/hit rates (training rollouts and, where
/// present, the periodic unperturbed check) against updates.
pub fn plot_curves(metrics: &[UpdateMetrics], output: &Path) -> Result<(), PlotError> {
    let extension = output
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if extension != "svg" {
        return Err(PlotError::UnsupportedFormat(extension));
    }
    if metrics.is_empty() {
        return Err(PlotError::Empty);
    }
    let root = SVGBackend::new(output, (1000, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw(&e))?;
    let (top, bottom) = root.split_vertically(400);
    let last = metrics.last().map_or(1, |m| m.update).max(1);
    let first = metrics.first().map_or(0, |m| m.update.saturating_sub(1));

    let (low, high) = metrics
        .iter()
        .map(|m| m.mean_return)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), r| {
            (l.min(r), h.max(r))
        });
    let pad = ((high - low) * 0.05).max(1e-3);
    let mut chart = panel(
        &top,
        "mean training return",
        first..last,
        (low - pad)..(high + pad),
    )?;
    chart
        .draw_series(LineSeries::new(
            bucket_means(
                &metrics
                    .iter()
                    .map(|m| (m.update, m.mean_return))
                    .collect::<Vec<_>>(),
                MAX_POINTS,
            ),
            &BLUE,
        ))
        .map_err(|e| draw(&e))?;

    let mut chart = panel(&bottom, "success and hit rate", first..last, 0.0..1.0)?;
    type Series = (&'static str, RGBColor, fn(&UpdateMetrics) -> Option<f64>);
    let series: [Series; 4] = [
        ("success (training)", RED, |m| Some(m.success)),
        ("hit (training)", GREEN, |m| Some(m.hit)),
        ("success (check)", BLACK, |m| m.check_success),
        ("hit (check)", MAGENTA, |m| m.check_hit),
    ];
    for (label, color, value) in series {
        let points: Vec<(u64, f64)> = metrics
            .iter()
            .filter_map(|m| value(m).map(|v| (m.update, v)))
            .collect();
        if points.is_empty() {
            continue;
        }
        chart
            .draw_series(LineSeries::new(bucket_means(&points, MAX_POINTS), &color))
            .map_err(|e| draw(&e))?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(|e| draw(&e))?;
    root.present().map_err(|e| draw(&e))?;
    Ok(())
}

/// One line per row of a suite table: the mean check success (%) of the row's runs against
/// training episodes (millions), for docs/RESULTS.md.
pub fn plot_table_curves(
    title: &str,
    curves: &[(String, Vec<(f64, f64)>)],
    output: &Path,
) -> Result<(), PlotError> {
    let longest = curves
        .iter()
        .flat_map(|(_, points)| points.iter().map(|p| p.0))
        .fold(0.0f64, f64::max);
    if curves.is_empty() || longest <= 0.0 {
        return Err(PlotError::Empty);
    }
    let root = SVGBackend::new(output, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..longest, 0.0..100.0)
        .map_err(|e| draw(&e))?;
    chart
        .configure_mesh()
        .x_desc("training episodes (millions)")
        .y_desc("check success (%)")
        .draw()
        .map_err(|e| draw(&e))?;
    for (index, (row, points)) in curves.iter().enumerate() {
        let color = Palette99::pick(index).to_rgba();
        chart
            .draw_series(LineSeries::new(points.iter().copied(), color))
            .map_err(|e| draw(&e))?
            .label(row.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| draw(&e))?;
    root.present().map_err(|e| draw(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_series_are_bucket_averaged() {
        let points: Vec<(u64, f64)> = (1..=10).map(|u| (u, u as f64)).collect();
        assert_eq!(bucket_means(&points, 20), points);
        assert_eq!(
            bucket_means(&points, 3),
            vec![(4, 2.5), (8, 6.5), (10, 9.5)]
        );
        assert_eq!(bucket_means(&points, 5).len(), 5);
    }

    #[test]
    fn curves_are_written_as_svg_and_other_formats_are_refused() {
        let metrics: Vec<_> = (1..=20)
            .map(|u| UpdateMetrics {
                update: u,
                stage: 0,
                episodes: u * 100,
                wall_s: u as f64,
                episodes_per_s: 100.0,
                mean_return: u as f64 * 0.1,
                success: u as f64 / 40.0,
                hit: u as f64 / 20.0,
                invalid_episodes: 0,
                check_success: (u % 5 == 0).then_some(u as f64 / 30.0),
                check_hit: (u % 5 == 0).then_some(u as f64 / 25.0),
                best_hash: None,
                replayed: None,
                replay_seeds: None,
                ppo: None,
            })
            .collect();
        let path = std::env::temp_dir().join(format!("rally-plot-{}.svg", std::process::id()));
        plot_curves(&metrics, &path).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.starts_with("<svg"));
        assert!(svg.contains("success (check)"));
        assert!(svg.matches("<polyline").count() >= 5, "one line per series");
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(
            plot_curves(&metrics, Path::new("x.gif")),
            Err(PlotError::UnsupportedFormat(_))
        ));
        assert!(matches!(plot_curves(&[], &path), Err(PlotError::Empty)));
    }
}
