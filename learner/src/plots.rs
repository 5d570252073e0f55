//! Plots of a results folder, as PNG and SVG (the thesis figures' kinds): learning curves with
//! shaded 95% intervals, final performance against the coupling, rover paths.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::runner::PathRecord;

/// Where a TrueType font is looked for (Debian's fonts-dejavu-core first).
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Registers a font for plot text once; an error names what to install.
fn ensure_font() -> Result<(), String> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates = std::env::var("STEPSTONE_FONT").into_iter().chain(FONT_PATHS.iter().map(|s| s.to_string()));
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err("no TrueType font found for plots: install fonts-dejavu-core or set STEPSTONE_FONT".to_string())
    })
    .clone()
}

/// One line of a chart: a mean and its 95% band.
#[derive(Clone, Debug)]
pub struct Line {
    pub label: String,
    pub color: RGBColor,
    pub x: Vec<f64>,
    pub mean: Vec<f64>,
    pub low: Vec<f64>,
    pub high: Vec<f64>,
}

/// The colour of a reward's line, the same in every figure.
pub fn reward_color(name: &str) -> RGBColor {
    match name {
        "G" => RGBColor(214, 39, 40),
        "D" => RGBColor(31, 119, 180),
        "Dpp" => RGBColor(44, 160, 44),
        _ => RGBColor(80, 80, 80),
    }
}

/// A series colour by index.
pub fn series_color(k: usize) -> RGBColor {
    const C: [RGBColor; 6] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
    ];
    C[k % C.len()]
}

type PlotResult = Result<(), Box<dyn std::error::Error>>;

/// A figure that can be drawn on any backend.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> PlotResult
    where
        DB::ErrorType: 'static;
}

/// Writes `stem.png` and `stem.svg`; returns the file names written.
fn both(dir: &Path, stem: &str, size: (u32, u32), figure: &impl Figure) -> Result<Vec<String>, String> {
    ensure_font()?;
    let png = dir.join(format!("{stem}.png"));
    let svg = dir.join(format!("{stem}.svg"));
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        figure.draw(&root).map_err(|e| format!("{}: {e}", png.display()))?;
        root.present().map_err(|e| format!("{}: {e}", png.display()))?;
    }
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        figure.draw(&root).map_err(|e| format!("{}: {e}", svg.display()))?;
        root.present().map_err(|e| format!("{}: {e}", svg.display()))?;
    }
    Ok(vec![format!("{stem}.png"), format!("{stem}.svg")])
}

struct LineChart<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    lines: &'a [Line],
    points: bool,
}

impl Figure for LineChart<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let all_x = self.lines.iter().flat_map(|l| l.x.iter().copied());
        let (x0, x1) = all_x.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        let all_y = self.lines.iter().flat_map(|l| l.low.iter().chain(&l.high).copied());
        let (y0, y1) = all_y.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (0.0, 1.0) };
        let (y0, y1) = if y0.is_finite() && y1 > y0 { (y0.min(0.0), y1 * 1.05) } else { (0.0, 1.0) };
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .label_style(("sans-serif", 14))
            .x_label_formatter(&|v| short_number(*v))
            .draw()?;
        for line in self.lines {
            let band: Vec<(f64, f64)> = line
                .x
                .iter()
                .zip(&line.high)
                .map(|(&x, &y)| (x, y))
                .chain(line.x.iter().zip(&line.low).rev().map(|(&x, &y)| (x, y)))
                .collect();
            chart.draw_series(std::iter::once(Polygon::new(band, line.color.mix(0.18).filled())))?;
            let color = line.color;
            chart
                .draw_series(LineSeries::new(
                    line.x.iter().copied().zip(line.mean.iter().copied()),
                    color.stroke_width(2),
                ))?
                .label(line.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            if self.points {
                chart.draw_series(
                    line.x.iter().zip(&line.mean).map(|(&x, &y)| Circle::new((x, y), 4, color.filled())),
                )?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 15))
            .position(SeriesLabelPosition::LowerRight)
            .draw()?;
        Ok(())
    }
}

fn short_number(v: f64) -> String {
    let a = v.abs();
    if a >= 1e9 {
        format!("{:.1}G", v / 1e9)
    } else if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", v / 1e3)
    } else if a.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

/// A chart of mean lines with shaded 95% bands.
pub fn line_chart(
    dir: &Path,
    stem: &str,
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[Line],
    points: bool,
) -> Result<Vec<String>, String> {
    let chart = LineChart { title, x_label, y_label, lines, points };
    both(dir, stem, (900, 600), &chart)
}

struct PathChart<'a> {
    title: &'a str,
    record: &'a PathRecord,
    radius: f64,
    width: f64,
    height: f64,
}

impl Figure for PathChart<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let r = self.record;
        let xs = r.pois.iter().map(|p| p[0] as f64).chain(r.states.iter().flatten().map(|p| p[0] as f64));
        let ys = r.pois.iter().map(|p| p[1] as f64).chain(r.states.iter().flatten().map(|p| p[1] as f64));
        let (x0, x1) = xs.fold((0.0f64, self.width), |(a, b), v| (a.min(v), b.max(v)));
        let (y0, y1) = ys.fold((0.0f64, self.height), |(a, b), v| (a.min(v), b.max(v)));
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 20))
            .margin(16)
            .x_label_area_size(36)
            .y_label_area_size(44)
            .build_cartesian_2d((x0 - 1.0)..(x1 + 1.0), (y0 - 1.0)..(y1 + 1.0))?;
        chart.configure_mesh().label_style(("sans-serif", 13)).draw()?;
        // Observation radius (scaled to the plot), then POIs sized by value.
        let px_per_unit = root.dim_in_pixel().0 as f64 / (x1 - x0 + 2.0) * 0.85;
        for p in &r.pois {
            let at = (p[0] as f64, p[1] as f64);
            chart.draw_series(std::iter::once(Circle::new(
                at,
                (self.radius * px_per_unit) as i32,
                RGBColor(200, 200, 200).stroke_width(1),
            )))?;
            chart.draw_series(std::iter::once(Circle::new(
                at,
                (4.0 + 1.5 * p[2]) as i32,
                RGBColor(60, 60, 60).mix(0.7).filled(),
            )))?;
        }
        let n_types = r.rover_types.iter().copied().max().map_or(1, |t| t as usize + 1);
        for (j, &ty) in r.rover_types.iter().enumerate() {
            let color = series_color(ty as usize);
            let path: Vec<(f64, f64)> = r.states.iter().map(|s| (s[j][0] as f64, s[j][1] as f64)).collect();
            let series = chart.draw_series(LineSeries::new(path.clone(), color.stroke_width(2)))?;
            if j == r.rover_types.iter().position(|&t| t == ty).unwrap_or(0) && n_types > 1 {
                series
                    .label(format!("type {ty}"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            }
            if let Some(&end) = path.last() {
                chart.draw_series(std::iter::once(TriangleMarker::new(end, 6, color.filled())))?;
            }
            if let Some(&start) = path.first() {
                chart.draw_series(std::iter::once(Circle::new(start, 3, color.filled())))?;
            }
        }
        if n_types > 1 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()?;
        }
        Ok(())
    }
}

/// Rover paths: POIs as grey discs sized by value (with their observation radius), rovers
/// coloured by type, a dot at the start and a triangle at the end.
pub fn paths_chart(
    dir: &Path,
    stem: &str,
    title: &str,
    record: &PathRecord,
    radius: f64,
    width: f64,
    height: f64,
) -> Result<Vec<String>, String> {
    let chart = PathChart { title, record, radius, width, height };
    both(dir, stem, (800, 800), &chart)
}
