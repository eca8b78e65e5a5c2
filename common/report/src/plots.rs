//! Plots of a run and of the benchmarks, with `plotters`, needing no system library.
//!
//! * `.svg` files: plotters' SVG backend; text is SVG `<text>`, the viewer picks the font.
//! * `.png` files: plotters' bitmap backend. Its text rendering would need the `ttf` feature
//!   (font-kit, which needs fontconfig and freetype) or `ab_glyph` plus a font file; neither is on
//!   a bare Debian machine. So the PNG backend here is wrapped in [`LabelledBitmap`], which draws
//!   every label with the public-domain 8x8 bitmap font of the `font8x8` crate (ASCII only:
//!   labels say `us`, not `µs`). Labels are blocky but readable, and nothing is loaded at run time.
//!
//! The format follows the extension of the path given.
//!
//! * [`percentile_plot`]: percentile distributions, HdrHistogram style: x is the percentile on
//!   the log `1/(1-p)` axis (labels 0 %, 90 %, 99 %, 99.9 %, ...), y the value in µs (log axis, so
//!   that sub-microsecond and millisecond curves fit on one chart); one curve per histogram.
//! * [`flight_plot`]: position x, y, z, tilt and thrust against time from a `truth.csv`.
//! * [`deviation_plot`]: a run's deviation from its nominal flight (position and thrust axis)
//!   against simulated time, each kill marked.
//! * [`run_plots`]: every plot of a run directory (a percentile chart per metric with every
//!   process's curve, and the flight).

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters_backend::{
    BackendColor, BackendCoord, BackendTextStyle, DrawingBackend, DrawingErrorKind, FontTransform,
    text_anchor::{HPos, VPos},
};

use crate::{latency, run_files};

/// Size of every plot (px).
pub const PLOT_SIZE: (u32, u32) = (1000, 640);

fn err(e: impl std::fmt::Display) -> io::Error {
    io::Error::other(e.to_string())
}

/// plotters' bitmap backend with text drawn from the `font8x8` bitmap font (see the module
/// documentation). Every other primitive is the bitmap backend's own.
pub struct LabelledBitmap<'a> {
    inner: BitMapBackend<'a>,
}

impl<'a> LabelledBitmap<'a> {
    pub fn new(path: &'a Path, size: (u32, u32)) -> Self {
        LabelledBitmap {
            inner: BitMapBackend::new(path, size),
        }
    }

    /// Glyph scale for a font size in px: 8 px glyphs, at least 1.
    fn scale(size: f64) -> i32 {
        ((size / 11.0).round() as i32).max(1)
    }
}

impl DrawingBackend for LabelledBitmap<'_> {
    type ErrorType = <BitMapBackend<'static> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }
    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.ensure_prepared()
    }
    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.present()
    }
    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_pixel(point, color)
    }
    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_line(from, to, style)
    }
    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }
    fn draw_path<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_path(path, style)
    }
    fn draw_circle<S: plotters_backend::BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_circle(center, radius, style, fill)
    }
    fn fill_polygon<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.fill_polygon(vert, style)
    }
    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.blit_bitmap(pos, size, src)
    }

    fn estimate_text_size<TStyle: BackendTextStyle>(
        &self,
        text: &str,
        style: &TStyle,
    ) -> Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
        let s = Self::scale(style.size()) as u32;
        Ok((text.chars().count() as u32 * 8 * s, 8 * s))
    }

    fn draw_text<TStyle: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &TStyle,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let s = Self::scale(style.size());
        let (w, h) = (text.chars().count() as i32 * 8 * s, 8 * s);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0,
            HPos::Right => -w,
            HPos::Center => -w / 2,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0,
            VPos::Center => -h / 2,
            VPos::Bottom => -h,
        };
        let t: FontTransform = style.transform();
        for (i, ch) in text.chars().enumerate() {
            let glyph = font8x8::legacy::BASIC_LEGACY
                .get(ch as usize)
                .copied()
                .unwrap_or(font8x8::legacy::BASIC_LEGACY[b'?' as usize]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) == 0 {
                        continue;
                    }
                    for sy in 0..s {
                        for sx in 0..s {
                            let x = dx + (i as i32 * 8 + col) * s + sx;
                            let y = dy + row as i32 * s + sy;
                            let (tx, ty) = t.transform(x, y);
                            self.inner.draw_pixel((pos.0 + tx, pos.1 + ty), color)?;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

fn is_svg(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("svg"))
}

/// A chart renderer generic over the backend.
trait Render {
    fn render<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> io::Result<()>
    where
        DB::ErrorType: 'static;
}

fn render_to(path: &Path, r: &impl Render) -> io::Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    if is_svg(path) {
        let area = SVGBackend::new(path, PLOT_SIZE).into_drawing_area();
        r.render(&area)?;
        area.present().map_err(err)
    } else {
        let area = LabelledBitmap::new(path, PLOT_SIZE).into_drawing_area();
        r.render(&area)?;
        area.present().map_err(err)
    }
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// One curve of a percentile plot: `(1/(1-p), value µs)` points.
fn percentile_points(h: &Histogram<u64>) -> Vec<(f64, f64)> {
    if h.is_empty() {
        return Vec::new();
    }
    let mut pts: Vec<(f64, f64)> = h
        .iter_quantiles(latency::HGRM_TICKS_PER_HALF)
        .filter(|v| v.quantile_iterated_to() < 1.0)
        .map(|v| {
            (
                1.0 / (1.0 - v.quantile_iterated_to()),
                (v.value_iterated_to() as f64 / 1000.0).max(1e-3),
            )
        })
        .collect();
    // the maximum, at the percentile of one sample in n
    let n = h.len() as f64;
    pts.push((n.max(2.0), (h.max() as f64 / 1000.0).max(1e-3)));
    pts
}

struct PercentileChart<'a> {
    title: &'a str,
    curves: &'a [(String, &'a Histogram<u64>)],
}

fn percentile_label(x: f64) -> String {
    let p = 100.0 * (1.0 - 1.0 / x);
    let nines = x.log10().round() as i32;
    if nines <= 0 {
        "0%".into()
    } else if nines <= 2 {
        format!("{p:.0}%")
    } else {
        format!("{:.*}%", (nines - 2) as usize, p)
    }
}

impl Render for PercentileChart<'_> {
    fn render<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> io::Result<()>
    where
        DB::ErrorType: 'static,
    {
        area.fill(&WHITE).map_err(err)?;
        let all: Vec<Vec<(f64, f64)>> = self
            .curves
            .iter()
            .map(|(_, h)| percentile_points(h))
            .collect();
        let xmax = all
            .iter()
            .flatten()
            .map(|p| p.0)
            .fold(10.0f64, f64::max)
            .log10()
            .ceil();
        let (ymin, ymax) = all
            .iter()
            .flatten()
            .fold((f64::MAX, 1e-3f64), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let ymin = if ymin == f64::MAX { 1e-3 } else { ymin };
        let ylo = 10f64.powf(ymin.log10().floor());
        let yhi = 10f64.powf(ymax.log10().ceil()).max(ylo * 10.0);
        let mut chart = ChartBuilder::on(area)
            .caption(self.title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(80)
            .build_cartesian_2d((1f64..10f64.powf(xmax)).log_scale(), (ylo..yhi).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("percentile")
            .y_desc("latency (us)")
            .x_label_formatter(&|x| percentile_label(*x))
            .y_label_formatter(&|y| {
                if *y >= 1.0 {
                    format!("{y:.0}")
                } else {
                    format!("{y}")
                }
            })
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(err)?;
        for (i, ((label, _), pts)) in self.curves.iter().zip(&all).enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(err)?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(err)?;
        Ok(())
    }
}

/// Writes a percentile-distribution chart of `curves` (label, histogram in ns) to `path`
/// (`.png` or `.svg`).
pub fn percentile_plot(
    path: &Path,
    title: &str,
    curves: &[(String, &Histogram<u64>)],
) -> io::Result<()> {
    render_to(path, &PercentileChart { title, curves })
}

/// Columns of a flight plot read from `truth.csv`.
#[derive(Debug, Clone, Default)]
pub struct Flight {
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub z: Vec<f64>,
    pub tilt_deg: Vec<f64>,
    pub thrust_n: Vec<f64>,
}

/// Reads columns `t,x,y,z,T,tilt_deg` (by header name) of a CSV flight log
/// ([`run_files::read_truth`]).
pub fn read_flight(csv: &Path) -> io::Result<Flight> {
    let mut f = Flight::default();
    for p in run_files::read_truth(csv)? {
        f.t.push(p.t_s);
        f.x.push(p.pos_m[0]);
        f.y.push(p.pos_m[1]);
        f.z.push(p.pos_m[2]);
        f.tilt_deg.push(p.tilt_deg);
        f.thrust_n.push(p.thrust_n);
    }
    Ok(f)
}

struct FlightChart<'a>(&'a Flight);

/// A panel of the flight plot: its y label and its (label, values) curves.
type Panel<'a> = (&'a str, Vec<(&'a str, &'a [f64])>);

fn range(vals: &[&[f64]]) -> (f64, f64) {
    let (lo, hi) = vals
        .iter()
        .flat_map(|v| v.iter())
        .filter(|v| v.is_finite())
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    if lo > hi {
        (0.0, 1.0)
    } else if hi - lo < 1e-9 {
        (lo - 0.5, hi + 0.5)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

impl Render for FlightChart<'_> {
    fn render<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> io::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let f = self.0;
        area.fill(&WHITE).map_err(err)?;
        let area = area.titled("flight", ("sans-serif", 22)).map_err(err)?;
        let panels = area.split_evenly((3, 1));
        let (t0, t1) = range(&[&f.t]);
        let series: [Panel<'_>; 3] = [
            (
                "position (m)",
                vec![("x", &f.x[..]), ("y", &f.y[..]), ("z (down)", &f.z[..])],
            ),
            ("tilt (deg)", vec![("tilt", &f.tilt_deg[..])]),
            ("thrust (N)", vec![("T", &f.thrust_n[..])]),
        ];
        for (panel, (ylabel, curves)) in panels.iter().zip(series) {
            let slices: Vec<&[f64]> = curves.iter().map(|c| c.1).collect();
            let (y0, y1) = range(&slices);
            let mut chart = ChartBuilder::on(panel)
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(70)
                .build_cartesian_2d(t0..t1, y0..y1)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("t (s)")
                .y_desc(ylabel)
                .label_style(("sans-serif", 12))
                .draw()
                .map_err(err)?;
            for (i, (label, ys)) in curves.iter().enumerate() {
                let c = PALETTE[i % PALETTE.len()];
                chart
                    .draw_series(LineSeries::new(
                        f.t.iter().copied().zip(ys.iter().copied()),
                        c.stroke_width(1),
                    ))
                    .map_err(err)?
                    .label(*label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 12))
                .draw()
                .map_err(err)?;
        }
        Ok(())
    }
}

/// Writes the flight plot (position, tilt, thrust against time) of CSV `truth_csv` to `out`
/// (`.png` or `.svg`).
pub fn flight_plot(truth_csv: &Path, out: &Path) -> io::Result<()> {
    let f = read_flight(truth_csv)?;
    render_to(out, &FlightChart(&f))
}

/// A run's deviation from the nominal and its kills (simulated time, process).
struct DeviationChart<'a> {
    rows: &'a [run_files::DeviationRow],
    kills: &'a [(f64, String)],
}

impl Render for DeviationChart<'_> {
    fn render<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> io::Result<()>
    where
        DB::ErrorType: 'static,
    {
        area.fill(&WHITE).map_err(err)?;
        let area = area
            .titled("deviation from the nominal flight", ("sans-serif", 22))
            .map_err(err)?;
        let t: Vec<f64> = self.rows.iter().map(|r| r.t_s).collect();
        let (t0, t1) = range(&[&t]);
        let mm: Vec<f64> = self.rows.iter().map(|r| r.deviation_m * 1e3).collect();
        let deg: Vec<f64> = self.rows.iter().map(|r| r.tilt_deviation_deg).collect();
        for (panel, (ylabel, ys)) in area
            .split_evenly((2, 1))
            .iter()
            .zip([("position (mm)", &mm), ("thrust axis (deg)", &deg)])
        {
            let (_, y1) = range(&[ys]);
            let mut chart = ChartBuilder::on(panel)
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(70)
                .build_cartesian_2d(t0..t1, 0.0..y1.max(1e-6))
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("simulated t (s)")
                .y_desc(ylabel)
                .label_style(("sans-serif", 12))
                .draw()
                .map_err(err)?;
            chart
                .draw_series(LineSeries::new(
                    t.iter().copied().zip(ys.iter().copied()),
                    PALETTE[0].stroke_width(1),
                ))
                .map_err(err)?;
            for (at, process) in self.kills {
                let c = PALETTE[1];
                chart
                    .draw_series(LineSeries::new([(*at, 0.0), (*at, y1)], c.stroke_width(1)))
                    .map_err(err)?;
                chart
                    .draw_series([Text::new(
                        format!("kill {process}"),
                        (*at, y1 * 0.95),
                        ("sans-serif", 12),
                    )])
                    .map_err(err)?;
            }
        }
        Ok(())
    }
}

/// Writes the deviation plot of `deviation_csv` ([`run_files::DEVIATION_COLUMNS`]) to `out`
/// (`.png` or `.svg`), each kill (simulated time, process) marked by a vertical line.
pub fn deviation_plot(deviation_csv: &Path, kills: &[(f64, String)], out: &Path) -> io::Result<()> {
    let rows = run_files::DeviationRow::read_all(deviation_csv)?;
    render_to(out, &DeviationChart { rows: &rows, kills })
}

/// Every plot of a run directory, as PNG and SVG: `latency.<metric>.png|svg` for each metric
/// with one curve per process (read from the `.hlog` files listed in the `*.latency.json`
/// reports), and `flight.png|svg` if `truth.csv` is there. Returns the files written.
pub fn run_plots(dir: &Path) -> io::Result<Vec<PathBuf>> {
    let rows = latency::read_run_histograms(dir)?;
    let mut by_metric: BTreeMap<&str, Vec<(String, &Histogram<u64>)>> = BTreeMap::new();
    for (process, loop_name, metric, h) in &rows {
        let label = if process == loop_name {
            process.clone()
        } else {
            format!("{process}.{loop_name}")
        };
        by_metric.entry(metric).or_default().push((label, h));
    }
    let mut out = Vec::new();
    for (metric, curves) in by_metric {
        for ext in ["png", "svg"] {
            let p = dir.join(format!("latency.{metric}.{ext}"));
            percentile_plot(&p, metric, &curves)?;
            out.push(p);
        }
    }
    let truth = dir.join("truth.csv");
    if truth.is_file() {
        let f = read_flight(&truth)?;
        for ext in ["png", "svg"] {
            let p = dir.join(format!("flight.{ext}"));
            render_to(&p, &FlightChart(&f))?;
            out.push(p);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = uav_runtime::scratch_path(&format!("plots-{name}"));
        let _ = std::fs::remove_dir_all(&d);
        uav_runtime::make_dir(&d).unwrap();
        d
    }

    fn nonempty(p: &Path) -> bool {
        std::fs::metadata(p).map(|m| m.len() > 100).unwrap_or(false)
    }

    #[test]
    fn percentile_plots_are_written_as_png_and_svg() {
        let d = tmp("pct");
        let mut a = uav_runtime::latency::new_histogram();
        let mut b = uav_runtime::latency::new_histogram();
        for i in 1..5000u64 {
            a.record(200 + i % 300).unwrap();
            b.record(30_000 + (i * i) % 90_000).unwrap();
        }
        let empty = uav_runtime::latency::new_histogram();
        let curves = vec![
            ("iceoryx2".to_string(), &a),
            ("udp".to_string(), &b),
            ("none".to_string(), &empty),
        ];
        for f in ["p.png", "p.svg"] {
            percentile_plot(&d.join(f), "one-way latency", &curves).unwrap();
            assert!(nonempty(&d.join(f)), "{f}");
        }
        let png = std::fs::read(d.join("p.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let svg = std::fs::read_to_string(d.join("p.svg")).unwrap();
        assert!(svg.contains("iceoryx2") && svg.contains("99.9%"));
        if std::env::var_os("UAV_KEEP_PLOTS").is_none() {
            std::fs::remove_dir_all(&d).unwrap();
        }
    }

    #[test]
    fn a_run_directory_gets_latency_and_flight_plots() {
        let d = tmp("run");
        let mut t =
            uav_runtime::latency::LoopTimer::new("attitude", 1_000_000, None, &["imu"], &[]);
        for k in 0..200u64 {
            let r = 1_000_000 * k;
            t.on_release(r, r + 3_000 + k, 0);
            t.on_publish(r + 50_000);
            t.record_input_age(0, 80_000 + k);
        }
        latency::write_process_report(&d, "attitude", &[&t], std::time::Duration::from_secs(1))
            .unwrap();
        let mut csv = String::from(
            "t,x,y,z,vx,vy,vz,r11,r12,r13,r21,r22,r23,r31,r32,r33,ox,oy,oz,T,tilt_deg,taux,tauy,tauz,tick,seq,sample_ns\n",
        );
        for k in 0..500 {
            let t = k as f64 * 0.01;
            csv.push_str(&format!(
                "{t},{},{},{},0,0,0,1,0,0,0,1,0,0,0,1,0,0,0,{},{},0,0,0,{k},{k},0\n",
                (-t).exp(),
                0.5 * (-t).exp(),
                -1.0 + (-t).exp(),
                9.81 + (3.0 * t).sin(),
                10.0 * (-t).exp()
            ));
        }
        std::fs::write(d.join("truth.csv"), csv).unwrap();
        let files = run_plots(&d).unwrap();
        for f in [
            "latency.response.png",
            "latency.input_age_imu.svg",
            "flight.png",
            "flight.svg",
        ] {
            assert!(files.contains(&d.join(f)), "{f}");
            assert!(nonempty(&d.join(f)), "{f}");
        }
        assert_eq!(read_flight(&d.join("truth.csv")).unwrap().t.len(), 500);
        if std::env::var_os("UAV_KEEP_PLOTS").is_none() {
            std::fs::remove_dir_all(&d).unwrap();
        }
    }
}
