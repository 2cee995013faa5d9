//! A small SVG writer for the report's plots: line charts, error bars and the paper's Fig. 5
//! circles. Text only; no fonts or rendering libraries needed.

use std::fmt::Write;

/// Colours for series, in order.
pub const PALETTE: [&str; 8] =
    ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// A plot area with linear axes.
struct Frame {
    width: f64,
    height: f64,
    left: f64,
    right: f64,
    top: f64,
    bottom: f64,
    x_range: (f64, f64),
    y_range: (f64, f64),
}

impl Frame {
    /// The 720 × 400 plot of a chart whose legend takes `right` pixels, its ranges fitting
    /// `points` (the finite ones; y from 0 or below, 5% of headroom; a unit square when none).
    fn around(points: impl Iterator<Item = (f64, f64)>, right: f64) -> Frame {
        let (mut x_low, mut x_high, mut y_low, mut y_high) =
            (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, f64::NEG_INFINITY);
        for (x, y) in points.filter(|(x, y)| x.is_finite() && y.is_finite()) {
            x_low = x_low.min(x);
            x_high = x_high.max(x);
            y_low = y_low.min(y);
            y_high = y_high.max(y);
        }
        if !x_low.is_finite() {
            (x_low, x_high, y_high) = (0.0, 1.0, 1.0);
        }
        Frame {
            width: 720.0,
            height: 400.0,
            left: 60.0,
            right,
            top: 30.0,
            bottom: 40.0,
            x_range: (x_low, x_high.max(x_low + 1.0)),
            y_range: (y_low, y_high.max(y_low + 1e-9) * 1.05),
        }
    }

    fn x(&self, value: f64) -> f64 {
        let (low, high) = self.x_range;
        self.left + (value - low) / (high - low).max(1e-12) * (self.width - self.left - self.right)
    }

    fn y(&self, value: f64) -> f64 {
        let (low, high) = self.y_range;
        self.height
            - self.bottom
            - (value - low) / (high - low).max(1e-12) * (self.height - self.top - self.bottom)
    }

    fn axes(&self, out: &mut String, title: &str, x_label: &str, y_label: &str) {
        let (x0, x1) = (self.left, self.width - self.right);
        let (y0, y1) = (self.height - self.bottom, self.top);
        let _ = write!(
            out,
            r##"<text x="{:.1}" y="18" font-size="14" text-anchor="middle" font-family="sans-serif">{}</text>"##,
            self.width / 2.0,
            escape(title)
        );
        let _ = write!(
            out,
            r##"<line x1="{x0:.1}" y1="{y0:.1}" x2="{x1:.1}" y2="{y0:.1}" stroke="#333"/>"##
        );
        let _ = write!(
            out,
            r##"<line x1="{x0:.1}" y1="{y0:.1}" x2="{x0:.1}" y2="{y1:.1}" stroke="#333"/>"##
        );
        for tick in 0..=4 {
            let fraction = tick as f64 / 4.0;
            let xv = self.x_range.0 + fraction * (self.x_range.1 - self.x_range.0);
            let yv = self.y_range.0 + fraction * (self.y_range.1 - self.y_range.0);
            let _ = write!(
                out,
                r##"<text x="{:.1}" y="{:.1}" font-size="10" text-anchor="middle" font-family="sans-serif">{}</text>"##,
                self.x(xv),
                y0 + 14.0,
                format_tick(xv)
            );
            let _ = write!(
                out,
                r##"<text x="{:.1}" y="{:.1}" font-size="10" text-anchor="end" font-family="sans-serif">{}</text>"##,
                x0 - 4.0,
                self.y(yv) + 3.0,
                format_tick(yv)
            );
        }
        let _ = write!(
            out,
            r##"<text x="{:.1}" y="{:.1}" font-size="11" text-anchor="middle" font-family="sans-serif">{}</text>"##,
            (x0 + x1) / 2.0,
            self.height - 6.0,
            escape(x_label)
        );
        let _ = write!(
            out,
            r##"<text x="14" y="{:.1}" font-size="11" text-anchor="middle" font-family="sans-serif" transform="rotate(-90 14 {:.1})">{}</text>"##,
            (y0 + y1) / 2.0,
            (y0 + y1) / 2.0,
            escape(y_label)
        );
    }
}

impl Frame {
    /// The legend's `index`th entry, right of the plot: a line in `colour` and the name.
    fn legend_line(&self, out: &mut String, index: usize, colour: &str, name: &str) {
        let legend_y = self.top + 16.0 * index as f64 + 10.0;
        let legend_x = self.width - self.right + 12.0;
        let _ = write!(
            out,
            r##"<line x1="{legend_x:.1}" y1="{legend_y:.1}" x2="{:.1}" y2="{legend_y:.1}" stroke="{colour}" stroke-width="3"/><text x="{:.1}" y="{:.1}" font-size="11" font-family="sans-serif">{}</text>"##,
            legend_x + 18.0,
            legend_x + 24.0,
            legend_y + 4.0,
            escape(name)
        );
    }
}

fn format_tick(value: f64) -> String {
    if value.abs() >= 100.0 || value == value.round() {
        format!("{value:.0}")
    } else {
        format!("{value:.2}")
    }
}

fn document(width: f64, height: f64, body: &str) -> String {
    format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}"><rect width="100%" height="100%" fill="white"/>{body}</svg>"##
    )
}

/// A line chart of named series of (x, y) points.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> String {
    let frame = Frame::around(series.iter().flat_map(|(_, points)| points.iter().copied()), 170.0);
    let mut body = String::new();
    frame.axes(&mut body, title, x_label, y_label);
    for (index, (name, points)) in series.iter().enumerate() {
        let colour = PALETTE[index % PALETTE.len()];
        let path: Vec<String> =
            points.iter().map(|(x, y)| format!("{:.1},{:.1}", frame.x(*x), frame.y(*y))).collect();
        let _ = write!(
            body,
            r##"<polyline fill="none" stroke="{colour}" stroke-width="1.5" points="{}"/>"##,
            path.join(" ")
        );
        frame.legend_line(&mut body, index, colour, name);
    }
    document(frame.width, frame.height, &body)
}

/// One series of a band chart: its mean line, the band around it (x, low, high) and each
/// member's own line, drawn thin beneath.
pub struct Band {
    /// The series' name.
    pub name: String,
    /// (x, mean).
    pub mean: Vec<(f64, f64)>,
    /// (x, low, high): mean ± sd.
    pub band: Vec<(f64, f64, f64)>,
    /// Each member's (x, y) line.
    pub members: Vec<Vec<(f64, f64)>>,
}

/// Mean lines with a shaded band and every member's line, one colour per series.
pub fn band_chart(title: &str, x_label: &str, y_label: &str, series: &[Band]) -> String {
    let points = series.iter().flat_map(|band| {
        let edges = band.band.iter().flat_map(|&(x, low, high)| [(x, low), (x, high)]);
        edges.chain(band.members.iter().flatten().chain(&band.mean).copied())
    });
    let frame = Frame::around(points, 200.0);
    let mut body = String::new();
    frame.axes(&mut body, title, x_label, y_label);
    let line = |points: &[(f64, f64)]| -> String {
        points
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, y)| format!("{:.1},{:.1}", frame.x(*x), frame.y(*y)))
            .collect::<Vec<_>>()
            .join(" ")
    };
    for (index, band) in series.iter().enumerate() {
        let colour = PALETTE[index % PALETTE.len()];
        let upper: Vec<(f64, f64)> = band.band.iter().map(|(x, _, h)| (*x, *h)).collect();
        let mut lower: Vec<(f64, f64)> = band.band.iter().map(|(x, l, _)| (*x, *l)).collect();
        lower.reverse();
        if !upper.is_empty() {
            let _ = write!(
                body,
                r##"<polygon class="band" fill="{colour}" opacity="0.15" stroke="none" points="{} {}"/>"##,
                line(&upper),
                line(&lower)
            );
        }
        for member in &band.members {
            let _ = write!(
                body,
                r##"<polyline class="member" fill="none" stroke="{colour}" stroke-width="0.7" opacity="0.5" points="{}"/>"##,
                line(member)
            );
        }
        let _ = write!(
            body,
            r##"<polyline class="mean" fill="none" stroke="{colour}" stroke-width="2" points="{}"/>"##,
            line(&band.mean)
        );
        frame.legend_line(&mut body, index, colour, &band.name);
    }
    document(frame.width, frame.height, &body)
}

/// A named series of a panel: (value index, mean, sd) points.
pub type PanelSeries = (String, Vec<(usize, f64, f64)>);

/// One panel of small multiples: an axis's values along x and, per series, (value index,
/// mean, sd) points of the chosen figure.
pub struct Panel {
    /// The axis (its path).
    pub axis: String,
    /// Its values, as labels.
    pub values: Vec<String>,
    /// Per series: its name and the (value index, mean, sd) of each grid point.
    pub series: Vec<PanelSeries>,
}

/// Small multiples: one panel per axis, the figure of every grid point as a dot with ±sd over
/// seeds at that point's value of the axis, one colour per series.
pub fn small_multiples(title: &str, y_label: &str, panels: &[Panel]) -> String {
    let width_each = 300.0;
    let width = (width_each * panels.len().max(1) as f64) + 170.0;
    let height = 320.0;
    let y_high = panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|(_, pts)| pts.iter().map(|(_, m, s)| m + s)))
        .filter(|v| v.is_finite())
        .fold(1e-9, f64::max);
    let mut body = String::new();
    let _ = write!(
        body,
        r##"<text x="{:.1}" y="18" font-size="14" text-anchor="middle" font-family="sans-serif">{}</text>"##,
        width / 2.0,
        escape(title)
    );
    let names: Vec<&String> = {
        let mut names: Vec<&String> =
            panels.iter().flat_map(|p| p.series.iter().map(|(n, _)| n)).collect();
        names.sort();
        names.dedup();
        names
    };
    for (index, panel) in panels.iter().enumerate() {
        let frame = Frame {
            width: width_each,
            height,
            left: 55.0,
            right: 15.0,
            top: 40.0,
            bottom: 50.0,
            x_range: (-0.5, panel.values.len().max(1) as f64 - 0.5),
            y_range: (0.0, y_high * 1.1),
        };
        let mut inner = String::new();
        let (x0, x1, y0) = (frame.left, frame.width - frame.right, frame.height - frame.bottom);
        let _ = write!(
            inner,
            r##"<text x="{:.1}" y="32" font-size="12" text-anchor="middle" font-family="sans-serif">{}</text><line x1="{x0:.1}" y1="{y0:.1}" x2="{x1:.1}" y2="{y0:.1}" stroke="#333"/><line x1="{x0:.1}" y1="{y0:.1}" x2="{x0:.1}" y2="{:.1}" stroke="#333"/>"##,
            width_each / 2.0,
            escape(&panel.axis),
            frame.top
        );
        for tick in 0..=4 {
            let value = frame.y_range.1 * tick as f64 / 4.0;
            let _ = write!(
                inner,
                r##"<text x="{:.1}" y="{:.1}" font-size="10" text-anchor="end" font-family="sans-serif">{}</text>"##,
                x0 - 4.0,
                frame.y(value) + 3.0,
                format_tick(value)
            );
        }
        for (value_index, label) in panel.values.iter().enumerate() {
            let _ = write!(
                inner,
                r##"<text x="{:.1}" y="{:.1}" font-size="10" text-anchor="middle" font-family="sans-serif">{}</text>"##,
                frame.x(value_index as f64),
                y0 + 14.0,
                escape(&label.chars().take(24).collect::<String>())
            );
        }
        if index == 0 {
            let _ = write!(
                inner,
                r##"<text x="12" y="{:.1}" font-size="11" text-anchor="middle" font-family="sans-serif" transform="rotate(-90 12 {:.1})">{}</text>"##,
                height / 2.0,
                height / 2.0,
                escape(y_label)
            );
        }
        for (name, points) in &panel.series {
            let colour_index = names.iter().position(|n| *n == name).unwrap_or(0);
            let colour = PALETTE[colour_index % PALETTE.len()];
            let spread = names.len().max(1) as f64;
            let offset = (colour_index as f64 - (spread - 1.0) / 2.0) * 0.08;
            for (value_index, mean, sd) in points {
                if !mean.is_finite() {
                    continue;
                }
                let x = frame.x(*value_index as f64 + offset);
                let sd = if sd.is_finite() { *sd } else { 0.0 };
                let _ = write!(
                    inner,
                    r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="{colour}" opacity="0.6"/><circle class="point" cx="{x:.1}" cy="{:.1}" r="3.5" fill="{colour}"/>"##,
                    frame.y(mean + sd),
                    frame.y((mean - sd).max(0.0)),
                    frame.y(*mean)
                );
            }
        }
        let _ = write!(
            body,
            r##"<g transform="translate({:.1},0)">{inner}</g>"##,
            width_each * index as f64
        );
    }
    for (index, name) in names.iter().enumerate() {
        let colour = PALETTE[index % PALETTE.len()];
        let y = 50.0 + 16.0 * index as f64;
        let x = width - 160.0;
        let _ = write!(
            body,
            r##"<circle cx="{:.1}" cy="{:.1}" r="4" fill="{colour}"/><text x="{:.1}" y="{:.1}" font-size="11" font-family="sans-serif">{}</text>"##,
            x + 5.0,
            y - 1.0,
            x + 14.0,
            y + 3.0,
            escape(name)
        );
    }
    document(width, height, &body)
}

/// Bars with ±σ error bars, one group per category, one bar per series.
pub fn error_bars(
    title: &str,
    y_label: &str,
    categories: &[String],
    series: &[(String, Vec<(f64, f64)>)],
) -> String {
    let y_high = series
        .iter()
        .flat_map(|(_, values)| values.iter().map(|(mean, std)| mean + std))
        .fold(1e-9, f64::max);
    let frame = Frame {
        width: 720.0,
        height: 360.0,
        left: 60.0,
        right: 170.0,
        top: 30.0,
        bottom: 40.0,
        x_range: (0.0, categories.len().max(1) as f64),
        y_range: (0.0, y_high * 1.1),
    };
    let mut body = String::new();
    let _ = write!(
        body,
        r##"<text x="{:.1}" y="18" font-size="14" text-anchor="middle" font-family="sans-serif">{}</text>"##,
        frame.width / 2.0,
        escape(title)
    );
    let base = frame.y(0.0);
    let _ = write!(
        body,
        r##"<line x1="{:.1}" y1="{base:.1}" x2="{:.1}" y2="{base:.1}" stroke="#333"/>"##,
        frame.left,
        frame.width - frame.right
    );
    let group_width = frame.x(1.0) - frame.x(0.0);
    let bar_width = group_width * 0.8 / series.len().max(1) as f64;
    for (category_index, category) in categories.iter().enumerate() {
        let _ = write!(
            body,
            r##"<text x="{:.1}" y="{:.1}" font-size="11" text-anchor="middle" font-family="sans-serif">{}</text>"##,
            frame.x(category_index as f64 + 0.5),
            base + 16.0,
            escape(category)
        );
        for (series_index, (_, values)) in series.iter().enumerate() {
            let Some(&(mean, std)) = values.get(category_index) else { continue };
            if !mean.is_finite() {
                continue;
            }
            let colour = PALETTE[series_index % PALETTE.len()];
            let x = frame.x(category_index as f64)
                + group_width * 0.1
                + bar_width * series_index as f64;
            let top = frame.y(mean);
            let _ = write!(
                body,
                r##"<rect x="{x:.1}" y="{top:.1}" width="{:.1}" height="{:.1}" fill="{colour}" opacity="0.8"/>"##,
                bar_width * 0.9,
                (base - top).max(0.0)
            );
            let centre = x + bar_width * 0.45;
            let (high, low) = (frame.y(mean + std), frame.y((mean - std).max(0.0)));
            let _ = write!(
                body,
                r##"<line x1="{centre:.1}" y1="{high:.1}" x2="{centre:.1}" y2="{low:.1}" stroke="#000"/>"##
            );
        }
    }
    for (index, (name, _)) in series.iter().enumerate() {
        let colour = PALETTE[index % PALETTE.len()];
        let y = frame.top + 16.0 * index as f64 + 10.0;
        let x = frame.width - frame.right + 12.0;
        let _ = write!(
            body,
            r##"<rect x="{x:.1}" y="{:.1}" width="12" height="10" fill="{colour}"/><text x="{:.1}" y="{:.1}" font-size="11" font-family="sans-serif">{}</text>"##,
            y - 6.0,
            x + 18.0,
            y + 4.0,
            escape(name)
        );
    }
    let _ = write!(
        body,
        r##"<text x="14" y="{:.1}" font-size="11" text-anchor="middle" font-family="sans-serif" transform="rotate(-90 14 {:.1})">{}</text>"##,
        frame.height / 2.0,
        frame.height / 2.0,
        escape(y_label)
    );
    document(frame.width, frame.height, &body)
}

/// One panel per agent: the camera image with the ideal circle (image centre, `ra_i`) and the
/// actual circle (UGV centre of mass, `ra_a`) drawn every few steps, darker as time goes on.
pub struct CirclePanel {
    /// The agent's name.
    pub name: String,
    /// Per step: (ugv_x, ugv_y, ra_a, ra_i).
    pub circles: Vec<(f64, f64, f64, f64)>,
}

/// The paper's Fig. 5: ideal vs actual circles over time, panels side by side.
pub fn circles(title: &str, image: (f64, f64), panels: &[CirclePanel], every: usize) -> String {
    let scale = 0.5;
    let (panel_width, panel_height) = (image.0 * scale, image.1 * scale);
    let gap = 16.0;
    let width = panels.len().max(1) as f64 * (panel_width + gap) + gap;
    let height = panel_height + 70.0;
    let mut body = String::new();
    let _ = write!(
        body,
        r##"<text x="{:.1}" y="18" font-size="14" text-anchor="middle" font-family="sans-serif">{}</text>"##,
        width / 2.0,
        escape(title)
    );
    for (index, panel) in panels.iter().enumerate() {
        let left = gap + index as f64 * (panel_width + gap);
        let top = 40.0;
        let _ = write!(
            body,
            r##"<rect x="{left:.1}" y="{top:.1}" width="{panel_width:.1}" height="{panel_height:.1}" fill="#f4f4f4" stroke="#999"/>"##
        );
        let _ = write!(
            body,
            r##"<text x="{:.1}" y="{:.1}" font-size="12" text-anchor="middle" font-family="sans-serif">{}</text>"##,
            left + panel_width / 2.0,
            top - 6.0,
            escape(&panel.name)
        );
        let steps = panel.circles.len().max(1);
        if let Some(&(_, _, _, ideal)) = panel.circles.first() {
            let _ = write!(
                body,
                r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="none" stroke="#2ca02c" stroke-width="2" stroke-dasharray="4 2"/>"##,
                left + image.0 / 2.0 * scale,
                top + image.1 / 2.0 * scale,
                ideal * scale
            );
        }
        for (step, &(x, y, radius, _)) in panel.circles.iter().enumerate().step_by(every.max(1)) {
            let opacity = 0.15 + 0.85 * step as f64 / steps as f64;
            let _ = write!(
                body,
                r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="none" stroke="#d62728" stroke-opacity="{opacity:.2}"/>"##,
                left + x.clamp(0.0, image.0) * scale,
                top + y.clamp(0.0, image.1) * scale,
                radius * scale
            );
        }
    }
    let _ = write!(
        body,
        r##"<text x="{gap:.1}" y="{:.1}" font-size="11" font-family="sans-serif">green dashed: ideal circle (image centre, ra_i); red: actual circle (UGV centre of mass, ra_a), every {every} steps, darker later</text>"##,
        height - 10.0
    );
    document(width, height, &body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_fits_its_finite_points_and_draws_a_unit_square_without_any() {
        let points = [(1.0, 2.0), (f64::NAN, 50.0), (3.0, 1.0), (4.0, f64::INFINITY)];
        let frame = Frame::around(points.into_iter(), 170.0);
        assert_eq!(frame.x_range, (1.0, 3.0));
        assert_eq!(frame.y_range, (0.0, 2.0 * 1.05));
        let empty = Frame::around(std::iter::empty(), 200.0);
        assert_eq!((empty.x_range, empty.y_range, empty.right), ((0.0, 1.0), (0.0, 1.05), 200.0));
        // A band's edges count: the chart's top is the band's, not the mean's.
        let band = Band {
            name: "abs".into(),
            mean: vec![(0.0, 1.0), (1.0, 1.0)],
            band: vec![(0.0, 0.5, 4.0), (1.0, 0.5, 1.5)],
            members: vec![],
        };
        let svg = band_chart("t", "iteration", "t", &[band]);
        let top = Frame::around([(0.0, 4.0)].into_iter(), 200.0);
        assert!(svg.contains(&format!("{:.1}", top.y(4.0))), "{svg}");
    }
}
