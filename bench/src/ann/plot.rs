//! Recall-vs-QPS plot (SVG via plotters; SVG text needs no font files).

use super::AnnError;
use super::RecallReport;
use plotters::prelude::*;
use std::path::Path;

fn err(e: impl std::fmt::Display) -> AnnError {
    AnnError::Bench {
        detail: format!("plot: {e}"),
    }
}

/// Writes QPS (log scale) against recall@k for our sweep and every peer to `path_svg`.
pub fn plot_recall_qps(report: &RecallReport, path_svg: &Path) -> Result<(), AnnError> {
    let mut series: Vec<(String, Vec<(f64, f64)>)> = vec![(
        "safeauto-index".into(),
        report.sweep.iter().map(|p| (p.recall, p.qps)).collect(),
    )];
    if let Some(peers) = &report.peers {
        for lib in peers.libraries() {
            let pts = peers
                .points
                .iter()
                .filter(|p| p.library == lib)
                .map(|p| (p.recall, p.qps))
                .collect();
            series.push((lib, pts));
        }
    }
    let all = series.iter().flat_map(|s| s.1.iter());
    let (mut rmin, mut qmin, mut qmax) = (1.0f64, f64::INFINITY, 0.0f64);
    for &(r, q) in all {
        rmin = rmin.min(r);
        qmin = qmin.min(q);
        qmax = qmax.max(q);
    }
    if !qmin.is_finite() {
        return Err(err("no points to plot"));
    }
    let root = SVGBackend::new(path_svg, (800, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "recall@{} vs QPS, {} x {}, 1 search thread",
                report.k, report.n, report.dim
            ),
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(
            (rmin - 0.01).max(0.0)..1.0f64,
            (qmin * 0.8..qmax * 1.25).log_scale(),
        )
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(format!("recall@{}", report.k))
        .y_desc("queries per second")
        .draw()
        .map_err(err)?;
    let colors = [RED, BLUE, GREEN, MAGENTA, BLACK];
    for (i, (name, pts)) in series.iter().enumerate() {
        let c = colors[i % colors.len()];
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
            .map_err(err)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}
