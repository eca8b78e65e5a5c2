//! Plots of a run and of the benchmarks, with `plotters`, needing no system library.
//!
//! * `.svg` files: plotters' SVG backend; text is SVG `<text>`, the viewer picks the font.
//! * `.png` files: plotters' bitmap backend, wrapped in [`LabelledBitmap`], which draws every
//!   label itself: with a TrueType font found at run time ([`label_font`]: `$UAV_RT_PLOT_FONT`,
//!   else DejaVu Sans of Debian's `fonts-dejavu-core`), rasterised by `ab_glyph` (pure Rust,
//!   anti-aliased, any character the font has: `µs`, `ε`, `°`); and where no font file is there,
//!   with the public-domain 8x8 bitmap font of the `font8x8` crate (ASCII and Latin-1, so `µs`
//!   and `°` draw, `ε` does not). (plotters' own `ab_glyph` feature is not used: it replaces the
//!   text layout of every backend, the SVG one included, with a font that must be registered,
//!   so without a font file every plot would fail.) plotters sizes legend boxes and label areas
//!   with its own estimate of a font's width (0.455 px per px of font size and character): the
//!   bitmap glyphs are scaled to that (font size 18 draws 8 px glyphs, 36 draws 16 px; every plot
//!   here uses those two sizes), and DejaVu Sans at a pixel height of the font size is about as
//!   wide (0.47 px per px on average).
//!
//! The format follows the extension of the path given.
//!
//! * [`percentile_plot`], [`PercentilePlot`]: percentile distributions, HdrHistogram style: x is
//!   the percentile on the log `1/(1-p)` axis (labels 0 %, 90 %, 99 %, 99.9 %, ...), y the value in
//!   µs (log axis, so that sub-microsecond and millisecond curves fit on one chart); one curve per
//!   histogram, drawn pale where fewer than [`latency::FEW_SAMPLES_ABOVE`] samples lie above it,
//!   and optionally each loop's deadline as a dashed horizontal line.
//! * [`flight_plot`]: position x, y, z, tilt and thrust against simulated time from a
//!   `truth.csv`, each fault ([`FlightMark`]) marked by a vertical line.
//! * [`deviation_plot`]: a run's deviation from its nominal flight (position and thrust axis)
//!   against simulated time, each kill marked.
//! * [`marks_plot`]: labelled values on a log axis (`uav-stack certify --plot`).
//! * [`run_plots`]: every plot of a run directory (a percentile chart per metric with every
//!   process's curve, and the flight).

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ab_glyph::{Font, FontVec, PxScale, ScaleFont};
use hdrhistogram::Histogram;
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::Pos;
use plotters_backend::{
    BackendColor, BackendCoord, BackendTextStyle, DrawingBackend, DrawingErrorKind, FontTransform,
    text_anchor::{HPos, VPos},
};

use crate::{latency, run_files};

/// The environment variable that names the PNG labels' font file (TrueType or OpenType).
pub const FONT_ENV: &str = "UAV_RT_PLOT_FONT";

/// Where Debian's `fonts-dejavu-core` puts DejaVu Sans, the labels' font when
/// [`FONT_ENV`] is not set.
pub const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// The font file `path` names (or [`DEFAULT_FONT`] without one), loaded; why not, if it cannot
/// be read or is not a font.
pub fn load_font(path: Option<&Path>) -> Result<FontVec, String> {
    let path = path.unwrap_or(Path::new(DEFAULT_FONT));
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    FontVec::try_from_vec(bytes).map_err(|e| format!("{}: not a font: {e}", path.display()))
}

/// The PNG labels' font, loaded once per process: the file `$UAV_RT_PLOT_FONT` names, else
/// [`DEFAULT_FONT`]; `None` (the bitmap font) if that file is not there. A font named by the
/// variable that cannot be loaded is said once on stderr.
pub fn label_font() -> Option<&'static FontVec> {
    static FONT: OnceLock<Option<FontVec>> = OnceLock::new();
    FONT.get_or_init(|| {
        let named = std::env::var_os(FONT_ENV).filter(|v| !v.is_empty());
        match load_font(named.as_deref().map(Path::new)) {
            Ok(font) => Some(font),
            Err(why) => {
                if named.is_some() {
                    eprintln!("{FONT_ENV}: {why}: the PNG labels use the 8x8 bitmap font");
                }
                None
            }
        }
    })
    .as_ref()
}

/// Size of every plot (px).
pub const PLOT_SIZE: (u32, u32) = (1000, 640);

fn err(e: impl std::fmt::Display) -> io::Error {
    io::Error::other(e.to_string())
}

/// plotters' bitmap backend with text drawn from a TrueType font, or from the `font8x8` bitmap
/// font without one (see the module documentation). Every other primitive is the bitmap
/// backend's own.
pub struct LabelledBitmap<'a> {
    inner: BitMapBackend<'a>,
    font: Option<&'a FontVec>,
}

impl<'a> LabelledBitmap<'a> {
    /// With the [`label_font`], if there is one.
    pub fn new(path: &'a Path, size: (u32, u32)) -> Self {
        Self::with_font(path, size, label_font())
    }

    /// With `font`, or the bitmap font for `None`.
    pub fn with_font(path: &'a Path, size: (u32, u32), font: Option<&'a FontVec>) -> Self {
        LabelledBitmap {
            inner: BitMapBackend::new(path, size),
            font,
        }
    }

    /// Into an RGB buffer of `size` (3 bytes a pixel) instead of a file.
    pub fn with_buffer(buf: &'a mut [u8], size: (u32, u32), font: Option<&'a FontVec>) -> Self {
        LabelledBitmap {
            inner: BitMapBackend::with_buffer(buf, size),
            font,
        }
    }

    /// Glyph scale for a font size in px: as wide as plotters' estimate, at least 1.
    fn scale(size: f64) -> i32 {
        ((size * NAIVE_CHAR_WIDTH / 8.0).round() as i32).max(1)
    }
}

/// plotters' width estimate of a character, per px of font size (its `naive` font:
/// `0.7 * size / 1.24^2`).
const NAIVE_CHAR_WIDTH: f64 = 0.7 / (1.24 * 1.24);

/// The 8x8 glyph of `ch`: ASCII and Latin-1, `?` for anything else.
fn glyph(ch: char) -> [u8; 8] {
    use font8x8::legacy::{BASIC_LEGACY, LATIN_LEGACY};
    match ch as usize {
        c @ 0..=0x7f => BASIC_LEGACY[c],
        c @ 0xa0..=0xff => LATIN_LEGACY[c - 0xa0],
        _ => BASIC_LEGACY[b'?' as usize],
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
        if let Some(font) = self.font {
            let (w, h, _) = outline_layout(font, style.size(), text);
            return Ok((w.ceil() as u32, h.ceil() as u32));
        }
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
        if let Some(font) = self.font {
            return self.draw_outlined(font, text, style, pos);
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
            for (row, bits) in glyph(ch).iter().enumerate() {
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

/// Width, height (ascent minus descent) and ascent in px of `text` in `font` at a pixel height
/// of `size`.
fn outline_layout(font: &FontVec, size: f64, text: &str) -> (f32, f32, f32) {
    let f = font.as_scaled(PxScale::from(size as f32));
    let mut width = 0.0;
    let mut prev = None;
    for ch in text.chars() {
        let id = f.glyph_id(ch);
        if let Some(p) = prev {
            width += f.kern(p, id);
        }
        width += f.h_advance(id);
        prev = Some(id);
    }
    (width, f.ascent() - f.descent(), f.ascent())
}

impl LabelledBitmap<'_> {
    /// `text` in `font`, anti-aliased (each pixel's coverage scales the colour's alpha), placed
    /// by the style's anchor and turned by its transform as the bitmap font is.
    fn draw_outlined<TStyle: BackendTextStyle>(
        &mut self,
        font: &FontVec,
        text: &str,
        style: &TStyle,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<<Self as DrawingBackend>::ErrorType>> {
        let color = style.color();
        let (w, h, ascent) = outline_layout(font, style.size(), text);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0.0,
            HPos::Right => -w,
            HPos::Center => -w / 2.0,
        };
        let top = match style.anchor().v_pos {
            VPos::Top => 0.0,
            VPos::Center => -h / 2.0,
            VPos::Bottom => -h,
        };
        let t: FontTransform = style.transform();
        let scale = PxScale::from(style.size() as f32);
        let f = font.as_scaled(scale);
        let mut x = dx;
        let mut prev = None;
        for ch in text.chars() {
            let id = f.glyph_id(ch);
            if let Some(p) = prev {
                x += f.kern(p, id);
            }
            prev = Some(id);
            let glyph = id.with_scale_and_position(scale, ab_glyph::point(x, top + ascent));
            x += f.h_advance(id);
            let Some(outlined) = font.outline_glyph(glyph) else {
                continue; // a space
            };
            let min = outlined.px_bounds().min;
            let mut pixels = Vec::new();
            outlined.draw(|gx, gy, coverage| {
                if coverage > 0.0 {
                    pixels.push((min.x as i32 + gx as i32, min.y as i32 + gy as i32, coverage));
                }
            });
            for (px, py, coverage) in pixels {
                let (tx, ty) = t.transform(px, py);
                let c = BackendColor {
                    alpha: color.alpha * f64::from(coverage.min(1.0)),
                    rgb: color.rgb,
                };
                self.inner.draw_pixel((pos.0 + tx, pos.1 + ty), c)?;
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
    render_sized(path, PLOT_SIZE, r)
}

fn render_sized(path: &Path, size: (u32, u32), r: &impl Render) -> io::Result<()> {
    render_with_font(path, size, label_font(), r)
}

/// As [`render_sized`], a PNG's labels in `font` (the bitmap font for `None`).
fn render_with_font(
    path: &Path,
    size: (u32, u32),
    font: Option<&FontVec>,
    r: &impl Render,
) -> io::Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d)?;
    }
    if is_svg(path) {
        let area = SVGBackend::new(path, size).into_drawing_area();
        r.render(&area)?;
        area.present().map_err(err)
    } else {
        let area = LabelledBitmap::with_font(path, size, font).into_drawing_area();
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

/// Font sizes of every plot (see the module documentation): titles and everything else.
const TITLE: u32 = 36;
const TEXT: u32 = 18;

fn text_font() -> TextStyle<'static> {
    ("sans-serif", TEXT).into_font().into()
}

/// The words and unit of a run metric's plot: `(title, y axis)`.
pub fn metric_words(metric: &str) -> (String, String) {
    let (title, y) = match metric {
        "wakeup_lateness" => ("Wake-up lateness: start minus release", "Wake-up lateness"),
        "execution" => ("Execution time: start to publish", "Execution time"),
        "response" => ("Response time: release to publish", "Response time"),
        "end_to_end_imu" => (
            "End to end: IMU sample to command applied",
            "IMU to command",
        ),
        "end_to_end_camera" => (
            "End to end: camera sample to command applied",
            "Camera to command",
        ),
        m => match m.strip_prefix("input_age_") {
            Some(input) => {
                return (
                    format!("Input age: {input} sample to publish"),
                    format!("Age of {input} (µs)"),
                );
            }
            None => return (m.to_string(), format!("{m} (µs)")),
        },
    };
    (title.to_string(), format!("{y} (µs)"))
}

/// One point of a percentile curve: `1/(1-p)`, the value (µs), and the samples above it.
type PercentilePoint = (f64, f64, u64);

/// One curve of a percentile plot, HdrHistogram's ticks, then the maximum at one sample in n.
fn percentile_points(h: &Histogram<u64>) -> Vec<PercentilePoint> {
    if h.is_empty() {
        return Vec::new();
    }
    let n = h.len();
    let mut below = 0;
    let mut pts: Vec<PercentilePoint> = h
        .iter_quantiles(latency::HGRM_TICKS_PER_HALF)
        .filter_map(|v| {
            below += v.count_since_last_iteration();
            let q = v.quantile_iterated_to();
            (q < 1.0).then(|| {
                let us = (v.value_iterated_to() as f64 / 1000.0).max(1e-3);
                (1.0 / (1.0 - q), us, n - below)
            })
        })
        .collect();
    pts.push(((n as f64).max(2.0), (h.max() as f64 / 1000.0).max(1e-3), 0));
    pts
}

/// A percentile-distribution chart (see the module documentation).
pub struct PercentilePlot<'a> {
    pub title: &'a str,
    /// The y axis, in words with the unit: `Response time (µs)`.
    pub y_desc: &'a str,
    /// `(label, histogram in ns)`.
    pub curves: &'a [(String, &'a Histogram<u64>)],
    /// `(curve label, deadline in µs)`: a dashed line in the curve's colour, labelled.
    pub deadlines: &'a [(String, f64)],
}

impl PercentilePlot<'_> {
    /// Writes the chart to `path` (`.png` or `.svg`).
    pub fn write(&self, path: &Path) -> io::Result<()> {
        render_to(path, self)
    }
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

impl Render for PercentilePlot<'_> {
    fn render<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> io::Result<()>
    where
        DB::ErrorType: 'static,
    {
        area.fill(&WHITE).map_err(err)?;
        let all: Vec<Vec<PercentilePoint>> = self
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
        let xhi = 10f64.powf(xmax);
        let ys = all
            .iter()
            .flatten()
            .map(|p| p.1)
            .chain(self.deadlines.iter().map(|d| d.1.max(1e-3)));
        let (ymin, ymax) = ys.fold((f64::MAX, 1e-3f64), |(a, b), y| (a.min(y), b.max(y)));
        let ymin = if ymin == f64::MAX { 1e-3 } else { ymin };
        let ylo = 10f64.powf(ymin.log10().floor());
        let yhi = 10f64.powf(ymax.log10().ceil()).max(ylo * 10.0);
        let mut chart = ChartBuilder::on(area)
            .caption(self.title, ("sans-serif", TITLE))
            .margin(16)
            // room for half of the right-most percentile label
            .margin_right(48)
            .x_label_area_size(56)
            .y_label_area_size(90)
            .build_cartesian_2d((1f64..xhi).log_scale(), (ylo..yhi).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("Percentile")
            .y_desc(self.y_desc)
            .x_label_formatter(&|x| percentile_label(*x))
            .y_label_formatter(&|y| {
                if *y >= 1.0 {
                    format!("{y:.0}")
                } else {
                    format!("{y}")
                }
            })
            .label_style(text_font())
            .axis_desc_style(text_font())
            .draw()
            .map_err(err)?;
        let colour_of = |label: &str| {
            let i = self.curves.iter().position(|(l, _)| l == label);
            i.map_or(BLACK, |i| PALETTE[i % PALETTE.len()])
        };
        let mut pale = false;
        for (i, ((label, _), pts)) in self.curves.iter().zip(&all).enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            // solid while 10 or more samples lie above, pale from the last such point on
            let split = pts
                .iter()
                .rposition(|p| p.2 >= latency::FEW_SAMPLES_ABOVE)
                .unwrap_or(0);
            let xy = |p: &PercentilePoint| (p.0, p.1);
            chart
                .draw_series(LineSeries::new(
                    pts[..(split + 1).min(pts.len())].iter().map(xy),
                    c.stroke_width(2),
                ))
                .map_err(err)?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
            if split + 1 < pts.len() {
                pale = true;
                chart
                    .draw_series(LineSeries::new(
                        pts[split..].iter().map(xy),
                        c.mix(0.35).stroke_width(2),
                    ))
                    .map_err(err)?;
            }
        }
        if pale {
            let grey = RGBColor(90, 90, 90).mix(0.35);
            chart
                .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
                .map_err(err)?
                .label("pale: fewer than 10 samples above")
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], grey.stroke_width(2))
                });
        }
        // One dashed line per deadline value, labelled with every loop that has it.
        let mut by_value: BTreeMap<u64, Vec<&str>> = BTreeMap::new();
        for (label, us) in self.deadlines {
            by_value
                .entry((us * 1000.0) as u64)
                .or_default()
                .push(label);
        }
        for (ns, labels) in by_value {
            let d = ns as f64 / 1000.0;
            let c = colour_of(labels[0]);
            chart
                .draw_series(DashedLineSeries::new(
                    [(1.0, d), (xhi, d)],
                    10,
                    6,
                    c.stroke_width(2),
                ))
                .map_err(err)?;
            let text = format!("deadline {}: {d} µs", labels.join(", "));
            let style = text_font()
                .color(&c)
                .pos(Pos::new(HPos::Right, VPos::Bottom));
            chart
                .draw_series([Text::new(text, (xhi / 1.3, d * 1.1), style)])
                .map_err(err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(text_font())
            .draw()
            .map_err(err)?;
        Ok(())
    }
}

/// Writes a percentile-distribution chart of `curves` (label, histogram in ns) to `path`
/// (`.png` or `.svg`), the y axis "Latency (µs)", no deadline.
pub fn percentile_plot(
    path: &Path,
    title: &str,
    curves: &[(String, &Histogram<u64>)],
) -> io::Result<()> {
    PercentilePlot {
        title,
        y_desc: "Latency (µs)",
        curves,
        deadlines: &[],
    }
    .write(path)
}

/// Columns of a flight plot read from `truth.csv`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Flight {
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub z: Vec<f64>,
    pub tilt_deg: Vec<f64>,
    pub thrust_n: Vec<f64>,
}

impl Flight {
    /// The curves of the truth rows read already.
    pub fn of_truth(rows: &[run_files::TruthRow]) -> Flight {
        Flight {
            t: rows.iter().map(|r| r.t_s).collect(),
            x: rows.iter().map(|r| r.pos_m[0]).collect(),
            y: rows.iter().map(|r| r.pos_m[1]).collect(),
            z: rows.iter().map(|r| r.pos_m[2]).collect(),
            tilt_deg: rows.iter().map(|r| r.tilt_deg).collect(),
            thrust_n: rows.iter().map(|r| r.thrust_n).collect(),
        }
    }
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

/// A fault marked on the flight plot: a vertical line at `t_s` (simulated seconds, the
/// flight log's `t`) and a short label (`kill attitude`, `freeze plant`).
#[derive(Debug, Clone, PartialEq)]
pub struct FlightMark {
    pub t_s: f64,
    pub label: String,
}

struct FlightChart<'a> {
    flight: &'a Flight,
    marks: &'a [FlightMark],
}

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

/// Draws each mark as a vertical line over `y0..y1`, its label at the top beside it; labels of
/// marks closer than a tenth of the time axis go one line lower each, not on top of each other.
fn draw_marks<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    marks: &[FlightMark],
    (t0, t1): (f64, f64),
    (y0, y1): (f64, f64),
    labelled: bool,
) -> io::Result<()>
where
    DB::ErrorType: 'static,
{
    let c = PALETTE[1];
    let mut placed: Vec<f64> = Vec::new();
    for m in marks {
        chart
            .draw_series(LineSeries::new(
                [(m.t_s, y0), (m.t_s, y1)],
                c.stroke_width(1),
            ))
            .map_err(err)?;
        if !labelled {
            continue;
        }
        let line = placed
            .iter()
            .filter(|t| (m.t_s - **t).abs() < 0.1 * (t1 - t0))
            .count();
        placed.push(m.t_s);
        let y = y1 - (y1 - y0) * (0.02 + 0.12 * line as f64);
        // right of the line, or left of it near the right edge
        let h = if m.t_s > t0 + 0.8 * (t1 - t0) {
            HPos::Right
        } else {
            HPos::Left
        };
        let style = text_font().color(&c).pos(Pos::new(h, VPos::Top));
        chart
            .draw_series([Text::new(format!(" {} ", m.label), (m.t_s, y), style)])
            .map_err(err)?;
    }
    Ok(())
}

impl Render for FlightChart<'_> {
    fn render<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> io::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let f = self.flight;
        area.fill(&WHITE).map_err(err)?;
        let area = area
            .titled("Flight: position, tilt and thrust", ("sans-serif", TITLE))
            .map_err(err)?;
        let panels = area.split_evenly((3, 1));
        let (t0, t1) = range(&[&f.t]);
        let series: [Panel<'_>; 3] = [
            (
                "Position (m)",
                vec![("x", &f.x[..]), ("y", &f.y[..]), ("z (down)", &f.z[..])],
            ),
            ("Tilt (°)", vec![("tilt", &f.tilt_deg[..])]),
            ("Thrust (N)", vec![("thrust", &f.thrust_n[..])]),
        ];
        for (k, (panel, (ylabel, curves))) in panels.iter().zip(series).enumerate() {
            let slices: Vec<&[f64]> = curves.iter().map(|c| c.1).collect();
            let (y0, y1) = range(&slices);
            let mut chart = ChartBuilder::on(panel)
                .margin(8)
                .margin_right(24)
                .x_label_area_size(if k == 2 { 50 } else { 26 })
                .y_label_area_size(90)
                .build_cartesian_2d(t0..t1, y0..y1)
                .map_err(err)?;
            let mut mesh = chart.configure_mesh();
            mesh.y_desc(ylabel)
                .label_style(text_font())
                .axis_desc_style(text_font());
            // the time axis is the same for the three: named once, under the last
            if k == 2 {
                mesh.x_desc("Simulated time (s)");
            }
            mesh.draw().map_err(err)?;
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
            draw_marks(&mut chart, self.marks, (t0, t1), (y0, y1), k == 0)?;
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(text_font())
                .draw()
                .map_err(err)?;
        }
        Ok(())
    }
}

/// Writes the flight plot (position, tilt, thrust against time) of CSV `truth_csv` to `out`
/// (`.png` or `.svg`), each of `marks` a labelled vertical line.
pub fn flight_plot(truth_csv: &Path, marks: &[FlightMark], out: &Path) -> io::Result<()> {
    let f = read_flight(truth_csv)?;
    render_to(out, &FlightChart { flight: &f, marks })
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
            .titled("Deviation from the nominal flight", ("sans-serif", TITLE))
            .map_err(err)?;
        let t: Vec<f64> = self.rows.iter().map(|r| r.t_s).collect();
        let (t0, t1) = range(&[&t]);
        let mm: Vec<f64> = self.rows.iter().map(|r| r.deviation_m * 1e3).collect();
        let deg: Vec<f64> = self.rows.iter().map(|r| r.tilt_deviation_deg).collect();
        let marks: Vec<FlightMark> = self
            .kills
            .iter()
            .map(|(t_s, process)| FlightMark {
                t_s: *t_s,
                label: format!("kill {process}"),
            })
            .collect();
        for (k, (panel, (ylabel, ys))) in area
            .split_evenly((2, 1))
            .iter()
            .zip([("Position (mm)", &mm), ("Thrust axis (°)", &deg)])
            .enumerate()
        {
            let (_, y1) = range(&[ys]);
            let y1 = y1.max(1e-6);
            let mut chart = ChartBuilder::on(panel)
                .margin(8)
                .margin_right(24)
                .x_label_area_size(if k == 1 { 50 } else { 26 })
                .y_label_area_size(90)
                .build_cartesian_2d(t0..t1, 0.0..y1)
                .map_err(err)?;
            let mut mesh = chart.configure_mesh();
            mesh.y_desc(ylabel)
                .label_style(text_font())
                .axis_desc_style(text_font());
            if k == 1 {
                mesh.x_desc("Simulated time (s)");
            }
            mesh.draw().map_err(err)?;
            chart
                .draw_series(LineSeries::new(
                    t.iter().copied().zip(ys.iter().copied()),
                    PALETTE[0].stroke_width(1),
                ))
                .map_err(err)?;
            draw_marks(&mut chart, &marks, (t0, t1), (0.0, y1), true)?;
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

/// A labelled value of a [`marks_plot`].
#[derive(Debug, Clone, PartialEq)]
pub struct Mark {
    pub label: String,
    pub x: f64,
    pub color: RGBColor,
}

/// A shaded range of a [`marks_plot`], labelled inside at the bottom.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub label: String,
    pub lo: f64,
    pub hi: f64,
}

/// Size of a [`marks_plot`] (px).
pub const MARKS_PLOT_SIZE: (u32, u32) = (1000, 480);

struct MarksChart<'a> {
    title: &'a str,
    x_desc: &'a str,
    marks: &'a [Mark],
    band: Option<&'a Band>,
}

impl Render for MarksChart<'_> {
    fn render<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> io::Result<()>
    where
        DB::ErrorType: 'static,
    {
        area.fill(&WHITE).map_err(err)?;
        let xs = self
            .marks
            .iter()
            .map(|m| m.x)
            .chain(self.band.iter().flat_map(|b| [b.lo, b.hi]))
            .filter(|x| x.is_finite() && *x > 0.0);
        let (lo, hi) = xs.fold((f64::MAX, 0.0f64), |(a, b), x| (a.min(x), b.max(x)));
        let (lo, hi) = if hi > 0.0 {
            (lo / 3.0, hi * 3.0)
        } else {
            (0.1, 10.0)
        };
        // A row per mark, from the top in order of x, and the band's label in the bottom row:
        // no two labels share a row.
        let mut marks: Vec<&Mark> = self.marks.iter().collect();
        marks.sort_by(|a, b| a.x.total_cmp(&b.x));
        let rows = marks.len() as f64 + 1.0;
        let mut chart = ChartBuilder::on(area)
            .caption(self.title, ("sans-serif", TITLE))
            .margin(16)
            .margin_right(32)
            .x_label_area_size(56)
            .build_cartesian_2d((lo..hi).log_scale(), 0.0..rows)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .disable_y_axis()
            .x_desc(self.x_desc)
            .x_label_formatter(&|x| format!("{x:.0e}"))
            .label_style(text_font())
            .axis_desc_style(text_font())
            .draw()
            .map_err(err)?;
        if let Some(b) = self.band {
            let c = PALETTE[0];
            chart
                .draw_series([Rectangle::new(
                    [(b.lo, 0.0), (b.hi, rows)],
                    c.mix(0.2).filled(),
                )])
                .map_err(err)?;
            let style = text_font()
                .color(&c)
                .pos(Pos::new(HPos::Center, VPos::Center));
            chart
                .draw_series([Text::new(
                    b.label.clone(),
                    ((b.lo * b.hi).sqrt(), 0.5),
                    style,
                )])
                .map_err(err)?;
        }
        for m in &marks {
            chart
                .draw_series(LineSeries::new(
                    [(m.x, 0.0), (m.x, rows)],
                    m.color.stroke_width(2),
                ))
                .map_err(err)?;
        }
        // Labels last, on white, so that no line runs through one; right of the line unless
        // the label would leave the chart.
        let (px, _) = chart.plotting_area().get_pixel_range();
        let glyph = 8 * LabelledBitmap::scale(TEXT as f64);
        for (i, m) in marks.iter().enumerate() {
            let y = rows - 0.5 - i as f64;
            let text = format!(" {} {:.3e} ", m.label, m.x);
            let w = text.chars().count() as i32 * glyph;
            let (x_px, y_px) = chart.backend_coord(&(m.x, y));
            let right = x_px + w <= px.end;
            let x0 = if right { x_px } else { x_px - w };
            let root = chart.plotting_area().strip_coord_spec();
            let base = root.get_base_pixel();
            let (rx, ry) = (x0 - base.0, y_px - base.1);
            root.draw(&Rectangle::new(
                [(rx, ry - glyph), (rx + w, ry + glyph)],
                WHITE.filled(),
            ))
            .map_err(err)?;
            let style = text_font()
                .color(&m.color)
                .pos(Pos::new(HPos::Left, VPos::Center));
            root.draw(&Text::new(text, (rx, ry), style)).map_err(err)?;
        }
        Ok(())
    }
}

/// Writes labelled values on a log axis to `path` (`.png` or `.svg`, [`MARKS_PLOT_SIZE`]): each
/// mark a vertical line with its label and value on a row of its own, the band shaded.
pub fn marks_plot(
    path: &Path,
    title: &str,
    x_desc: &str,
    marks: &[Mark],
    band: Option<&Band>,
) -> io::Result<()> {
    let chart = MarksChart {
        title,
        x_desc,
        marks,
        band,
    };
    render_sized(path, MARKS_PLOT_SIZE, &chart)
}

/// Every plot of a run directory, as PNG and SVG: [`latency_plots`] and, with `flight` (the
/// run's `truth.csv`, which the caller has read), [`flight_plots`] with `marks`. Returns the
/// files written.
pub fn run_plots(
    dir: &Path,
    flight: Option<&Flight>,
    marks: &[FlightMark],
) -> io::Result<Vec<PathBuf>> {
    let mut files = latency_plots(dir)?;
    if let Some(flight) = flight {
        files.extend(flight_plots(dir, flight, marks)?);
    }
    Ok(files)
}

/// `latency.<metric>.png|svg` of a run directory for each metric with one curve per process
/// (read from the `.hlog` files listed in the `*.latency.json` reports; the response and
/// wake-up lateness charts with each loop's deadline). Returns the files written.
pub fn latency_plots(dir: &Path) -> io::Result<Vec<PathBuf>> {
    let rows = latency::read_run_histograms(dir)?;
    let label = |process: &str, loop_name: &str| {
        if process == loop_name {
            process.to_string()
        } else {
            format!("{process}.{loop_name}")
        }
    };
    let mut by_metric: BTreeMap<&str, Vec<(String, &Histogram<u64>)>> = BTreeMap::new();
    for (process, loop_name, metric, h) in &rows {
        by_metric
            .entry(metric)
            .or_default()
            .push((label(process, loop_name), h));
    }
    let deadlines: Vec<(String, f64)> = latency::read_deadlines(dir)?
        .iter()
        .map(|l| {
            (
                label(&l.process, &l.loop_name),
                l.deadline_ns as f64 / 1000.0,
            )
        })
        .collect();
    let words: Vec<(&str, (String, String))> = by_metric
        .keys()
        .map(|&metric| (metric, metric_words(metric)))
        .collect();
    let mut charts: Vec<(PathBuf, PercentilePlot)> = Vec::new();
    for (metric, (title, y_desc)) in &words {
        let with_deadline = matches!(*metric, "response" | "wakeup_lateness");
        for ext in ["png", "svg"] {
            let plot = PercentilePlot {
                title,
                y_desc,
                curves: &by_metric[metric],
                deadlines: if with_deadline { &deadlines } else { &[] },
            };
            charts.push((dir.join(format!("latency.{metric}.{ext}")), plot));
        }
    }
    draw_side_by_side(charts, |p, plot| plot.write(p))
}

/// `flight.png|svg` of a run directory: `flight` (the run's `truth.csv`) with `marks`.
/// Returns the files written.
pub fn flight_plots(dir: &Path, flight: &Flight, marks: &[FlightMark]) -> io::Result<Vec<PathBuf>> {
    let charts = ["png", "svg"]
        .map(|ext| {
            let chart = FlightChart { flight, marks };
            (dir.join(format!("flight.{ext}")), chart)
        })
        .into();
    draw_side_by_side(charts, render_to)
}

/// Draws every chart on its own, side by side on the machine's cores (a lockstep run waits
/// for its plots); returns their files.
fn draw_side_by_side<C: Sync>(
    charts: Vec<(PathBuf, C)>,
    draw: impl Fn(&Path, &C) -> io::Result<()> + Sync,
) -> io::Result<Vec<PathBuf>> {
    let drawn =
        uav_runtime::parallel::map(&charts, uav_runtime::parallel::cores(), |(p, c)| draw(p, c));
    drawn.into_iter().collect::<io::Result<Vec<()>>>()?;
    Ok(charts.into_iter().map(|(p, _)| p).collect())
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
        assert!(svg.contains("Latency (µs)") && !svg.contains("deadline"));
        if std::env::var_os("UAV_KEEP_PLOTS").is_none() {
            std::fs::remove_dir_all(&d).unwrap();
        }
    }

    #[test]
    fn the_bitmap_font_is_as_wide_as_plotters_lays_text_out() {
        // the sizes the plots use: 8 px and 16 px glyphs, within a pixel of plotters' estimate
        for (size, glyph) in [(TEXT, 8), (TITLE, 16)] {
            assert_eq!(8 * LabelledBitmap::scale(size as f64), glyph);
            assert!((NAIVE_CHAR_WIDTH * size as f64 - glyph as f64).abs() < 1.0);
        }
        assert_ne!(glyph('µ'), glyph('?'));
        assert_ne!(glyph('°'), glyph('?'));
    }

    /// DejaVu Sans, which `.ci/run` installs (`fonts-dejavu-core`); without it the test says
    /// so and passes, unless `CI` is set.
    fn dejavu(test: &str) -> Option<FontVec> {
        match load_font(None) {
            Ok(f) => Some(f),
            Err(why) => {
                assert!(std::env::var_os("CI").is_none(), "{test}: under CI: {why}");
                eprintln!("SKIPPED {test}: {why} (apt-get install fonts-dejavu-core)");
                None
            }
        }
    }

    /// `text` drawn at (20, 10), anchored top left, into a white 400x60 image: its RGB bytes.
    fn drawn(font: Option<&FontVec>, text: &str) -> Vec<u8> {
        let (w, h) = (400, 60);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let mut b = LabelledBitmap::with_buffer(&mut buf, (w, h), font);
            let style = TextStyle::from(("sans-serif", TITLE).into_font()).color(&BLACK);
            b.draw_text(text, &style, (20, 10)).unwrap();
            b.present().unwrap();
        }
        buf
    }

    fn inked(buf: &[u8], w: usize) -> Vec<(usize, usize)> {
        buf.chunks(3)
            .enumerate()
            .filter(|(_, px)| px.iter().any(|c| *c < 250))
            .map(|(i, _)| (i % w, i / w))
            .collect()
    }

    #[test]
    fn a_real_font_draws_mu_and_epsilon_where_the_bitmap_font_draws_a_question_mark() {
        let Some(font) = dejavu("a_real_font_draws_mu_and_epsilon") else {
            return;
        };
        for ch in ['µ', 'ε', '°'] {
            assert_ne!(font.glyph_id(ch).0, 0, "DejaVu Sans has no {ch}");
        }
        // In the real font, `ε` and `µ` are glyphs of their own; in the bitmap one `ε` is `?`.
        let q = drawn(Some(&font), "?");
        assert_ne!(drawn(Some(&font), "ε"), q);
        assert_ne!(drawn(Some(&font), "µ"), q);
        assert_eq!(drawn(None, "ε"), drawn(None, "?"));
        // A label is drawn where its box says, anti-aliased (grey edges), not in the bitmap's
        // blocks.
        let text = "eps ε = 0.1, response (µs)";
        let buf = drawn(Some(&font), text);
        let ink = inked(&buf, 400);
        assert!(ink.len() > 200, "{} pixels drawn", ink.len());
        let mut one = [0; 3];
        let b = LabelledBitmap::with_buffer(&mut one, (1, 1), Some(&font));
        let style = TextStyle::from(("sans-serif", TITLE).into_font());
        let (tw, th) = b.estimate_text_size(text, &style).unwrap();
        for (x, y) in &ink {
            assert!(
                (19..=21 + tw as usize).contains(x) && (9..=11 + th as usize).contains(y),
                "({x}, {y}) outside the {tw}x{th} box"
            );
        }
        assert!(
            buf.chunks(3).any(|px| px[0] > 30 && px[0] < 220),
            "no grey edge"
        );
        assert_ne!(buf, drawn(None, text));
    }

    #[test]
    fn without_its_font_file_a_plot_falls_back_to_the_bitmap_font_and_is_still_written() {
        let missing = Path::new("/nonexistent/uav-rt/NoSuchFont.ttf");
        let why = load_font(Some(missing))
            .map(|_| ())
            .expect_err("a missing file is no font");
        assert!(why.contains("NoSuchFont.ttf"), "{why}");
        let not_a_font = tmp("notafont").join("font.ttf");
        std::fs::write(&not_a_font, b"not a font").unwrap();
        assert!(
            load_font(Some(&not_a_font))
                .unwrap_err()
                .contains("not a font")
        );
        let d = tmp("fallback");
        let mut h = uav_runtime::latency::new_histogram();
        for i in 1..2000u64 {
            h.record(1000 + i * 7).unwrap();
        }
        let curves = vec![("attitude".to_string(), &h)];
        let plot = PercentilePlot {
            title: "Response time at ε = 0.1",
            y_desc: "Response time (µs)",
            curves: &curves,
            deadlines: &[("attitude".to_string(), 1000.0)],
        };
        render_with_font(&d.join("bitmap.png"), PLOT_SIZE, None, &plot).unwrap();
        let png = std::fs::read(d.join("bitmap.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        if let Some(font) = dejavu("without_its_font_file_a_plot_falls_back") {
            render_with_font(&d.join("font.png"), PLOT_SIZE, Some(&font), &plot).unwrap();
            assert_ne!(std::fs::read(d.join("font.png")).unwrap(), png);
        }
        if std::env::var_os("UAV_KEEP_PLOTS").is_none() {
            std::fs::remove_dir_all(&d).unwrap();
        }
    }

    #[test]
    fn a_marks_plot_labels_every_mark_once() {
        let d = tmp("marks");
        let marks: Vec<Mark> = [("eps*", 5e-4), ("configured eps", 0.1), ("boundary", 1.7)]
            .iter()
            .enumerate()
            .map(|(i, (l, x))| Mark {
                label: l.to_string(),
                x: *x,
                color: PALETTE[i],
            })
            .collect();
        let band = Band {
            label: "sampled window".into(),
            lo: 1e-2,
            hi: 1.6,
        };
        for f in ["m.png", "m.svg"] {
            marks_plot(&d.join(f), "eps", "eps (log)", &marks, Some(&band)).unwrap();
            assert!(nonempty(&d.join(f)), "{f}");
        }
        let svg = std::fs::read_to_string(d.join("m.svg")).unwrap();
        for m in &marks {
            assert_eq!(svg.matches(&format!(" {} ", m.label)).count(), 1, "{svg}");
        }
        assert!(svg.contains("sampled window"));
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
        let kill = FlightMark {
            t_s: 2.0,
            label: "kill attitude".into(),
        };
        let flight = read_flight(&d.join("truth.csv")).unwrap();
        let of_rows =
            Flight::of_truth(&run_files::TruthRow::read_all(&d.join("truth.csv")).unwrap());
        assert_eq!(of_rows, flight, "the truth rows' curves are the file's");
        let files = run_plots(&d, Some(&flight), &[kill]).unwrap();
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
        // in words, with units; the deadline on the response chart only; the kill on the flight
        let svg = |f: &str| std::fs::read_to_string(d.join(f)).unwrap();
        let response = svg("latency.response.svg");
        assert!(
            response.contains("Response time: release to publish"),
            "{response}"
        );
        assert!(response.contains("Response time (µs)"));
        assert!(response.contains("deadline attitude: 1000 µs"));
        assert!(svg("latency.wakeup_lateness.svg").contains("deadline attitude"));
        assert!(!svg("latency.execution.svg").contains("deadline"));
        assert!(svg("latency.input_age_imu.svg").contains("Age of imu (µs)"));
        // 200 samples: the top percentiles rest on fewer than 10
        assert!(response.contains("pale: fewer than 10 samples above"));
        let flight = svg("flight.svg");
        assert!(flight.contains("kill attitude") && flight.contains("Simulated time (s)"));
        if std::env::var_os("UAV_KEEP_PLOTS").is_none() {
            std::fs::remove_dir_all(&d).unwrap();
        }
    }
}
