//! Pictures people look at: the feature histogram (log counts, labelled axes, fitted ellipses)
//! and small raster helpers (text from an 8×8 bitmap font, lines, ellipses) shared by contact
//! sheets and plots. GPU-free.

use font8x8::UnicodeFonts;

use crate::features::{Histogram2D, Normalization};

/// An RGB raster, row 0 at the top.
#[derive(Clone, Debug)]
pub struct Canvas {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Pixels, row-major.
    pub px: Vec<[u8; 3]>,
}

impl Canvas {
    /// A canvas filled with `bg`.
    pub fn new(width: usize, height: usize, bg: [u8; 3]) -> Self {
        Self {
            width,
            height,
            px: vec![bg; width * height],
        }
    }
    /// Sets one pixel (ignored outside).
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            self.px[y as usize * self.width + x as usize] = c;
        }
    }
    /// Fills a rectangle.
    pub fn rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: [u8; 3]) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.put(xx, yy, c);
            }
        }
    }
    /// Draws a line (Bresenham), `thick` pixels wide.
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3], thick: i64) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let x = (x0 + (x1 - x0) * t).round() as i64;
            let y = (y0 + (y1 - y0) * t).round() as i64;
            for dy in 0..thick {
                for dx in 0..thick {
                    self.put(x + dx - thick / 2, y + dy - thick / 2, c);
                }
            }
        }
    }
    /// Draws text with the 8×8 font scaled by `scale`; returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3], scale: i64) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::GREEK_FONTS.get(ch))
                .or_else(|| font8x8::LATIN_FONTS.get(ch))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        self.rect(cx + col * scale, y + row as i64 * scale, scale, scale, c);
                    }
                }
            }
            cx += 8 * scale;
        }
        cx - x
    }
    /// Width in pixels of `s` at `scale`.
    pub fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 8 * scale
    }
    /// Converts to an `image` buffer.
    pub fn to_image(&self) -> image::RgbImage {
        let mut img = image::RgbImage::new(self.width as u32, self.height as u32);
        for (i, p) in self.px.iter().enumerate() {
            img.put_pixel(
                (i % self.width) as u32,
                (i / self.width) as u32,
                image::Rgb(*p),
            );
        }
        img
    }
    /// Encodes as PNG and writes atomically.
    ///
    /// # Errors
    /// Encoding or I/O failures, naming the file.
    pub fn save_png(&self, path: &std::path::Path) -> std::io::Result<()> {
        let mut bytes = Vec::new();
        self.to_image()
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .map_err(|e| {
                std::io::Error::other(format!("{}: PNG encoding failed: {e}", path.display()))
            })?;
        crate::io::write_atomic(path, &bytes)
    }
}

/// The viridis colour map at t ∈ [0, 1] (9 anchors, linear in between).
pub fn viridis(t: f64) -> [u8; 3] {
    const A: [[f64; 3]; 9] = [
        [68.0, 1.0, 84.0],
        [71.0, 44.0, 122.0],
        [59.0, 81.0, 139.0],
        [44.0, 113.0, 142.0],
        [33.0, 144.0, 141.0],
        [39.0, 173.0, 129.0],
        [92.0, 200.0, 99.0],
        [170.0, 220.0, 50.0],
        [253.0, 231.0, 37.0],
    ];
    let t = t.clamp(0.0, 1.0) * 8.0;
    let i = (t.floor() as usize).min(7);
    let f = t - i as f64;
    let mut c = [0u8; 3];
    for a in 0..3 {
        c[a] = (A[i][a] * (1.0 - f) + A[i + 1][a] * f).round() as u8;
    }
    c
}

/// An ellipse to draw over the histogram: mean, covariance [xx, xy, yy] and colour.
#[derive(Clone, Debug)]
pub struct Ellipse {
    /// Centre in feature coordinates.
    pub mean: [f64; 2],
    /// Covariance in feature coordinates.
    pub cov: [f64; 3],
    /// Linear RGB colour in [0, 1].
    pub color: [f64; 3],
    /// Label drawn at the centre.
    pub label: String,
}

/// Renders a histogram as a picture: log10(1 + count) in viridis, axes with raw value and
/// gradient ranges, a colour bar, and 1σ/2σ ellipses of fitted components.
pub fn histogram_picture(
    h: &Histogram2D,
    norm: &Normalization,
    title: &str,
    ellipses: &[Ellipse],
) -> Canvas {
    histogram_picture_of(h, norm, title, ellipses, ["value", "gradient_magnitude"])
}

/// [`histogram_picture`] of a feature space with the model file's axis names `axes`: x is
/// `value` or another quantity (`q-criterion:velocity`, `value:B.nii.gz`); y is the gradient
/// magnitude of x, or in a two-variable space (`norm.y_range` set) a second quantity, whose
/// ticks are then its raw values.
pub fn histogram_picture_of(
    h: &Histogram2D,
    norm: &Normalization,
    title: &str,
    ellipses: &[Ellipse],
    axes: [&str; 2],
) -> Canvas {
    let x = axes[0];
    let [bx, by] = h.bins;
    // Each bin is at least 1 pixel; small histograms are magnified to ~512 px.
    let sx = (512 / bx).max(1);
    let sy = (512 / by).max(1);
    let (pw, ph) = (bx * sx, by * sy);
    let (left, top, right, bottom) = (90usize, 40usize, 120usize, 70usize);
    let mut c = Canvas::new(left + pw + right, top + ph + bottom, [255, 255, 255]);
    let maxc = h.count.iter().cloned().fold(0.0, f64::max);
    let lmax = (1.0 + maxc).log10().max(1e-12);
    for yb in 0..by {
        for xb in 0..bx {
            let n = h.count[xb + bx * yb];
            let col = if n > 0.0 {
                viridis((1.0 + n).log10() / lmax)
            } else {
                [20, 20, 20]
            };
            // Gradient' grows upwards: bin row yb is drawn at the bottom for yb = 0.
            let py = top + ph - (yb + 1) * sy;
            c.rect(
                (left + xb * sx) as i64,
                py as i64,
                sx as i64,
                sy as i64,
                col,
            );
        }
    }
    let black = [0, 0, 0];
    c.line(
        left as f64 - 1.0,
        top as f64,
        left as f64 - 1.0,
        (top + ph) as f64,
        black,
        1,
    );
    c.line(
        left as f64 - 1.0,
        (top + ph) as f64,
        (left + pw) as f64,
        (top + ph) as f64,
        black,
        1,
    );
    // Ticks at quarters with normalized and raw values.
    for q in 0..=4 {
        let t = q as f64 / 4.0;
        let x = left as f64 + t * pw as f64;
        c.line(x, (top + ph) as f64, x, (top + ph + 5) as f64, black, 1);
        let s = fmt_num(norm.raw_x(t));
        c.text(
            x as i64 - Canvas::text_width(&s, 1) / 2,
            (top + ph + 9) as i64,
            &s,
            black,
            1,
        );
        let y = (top + ph) as f64 - t * ph as f64;
        c.line(left as f64 - 6.0, y, left as f64 - 1.0, y, black, 1);
        let g = fmt_num(norm.raw_y(t));
        c.text(
            left as i64 - 8 - Canvas::text_width(&g, 1),
            y as i64 - 4,
            &g,
            black,
            1,
        );
    }
    let xl = format!("{} (raw units)", axis_label(x));
    let xl = xl.as_str();
    c.text(
        (left + pw / 2) as i64 - Canvas::text_width(xl, 1) / 2,
        (top + ph + 26) as i64,
        xl,
        black,
        1,
    );
    let short = x.split(':').next().unwrap_or(x);
    // A two-variable space's y label can be long: it gets its own line under the title.
    let title_y = if norm.y_range.is_some() {
        c.text(
            4,
            22,
            &format!("{} (raw units)", axis_label(axes[1])),
            black,
            1,
        );
        4
    } else {
        c.text(4, 8, &format!("|grad {short}'|"), black, 1);
        c.text(4, 20, "per unit length", black, 1);
        14
    };
    c.text(
        (left + pw / 2) as i64 - Canvas::text_width(title, 1) / 2,
        title_y,
        title,
        black,
        1,
    );
    let foot = format!(
        "{} voxels, {}x{} bins, log10(1+count)",
        h.total() as u64,
        bx,
        by
    );
    c.text(left as i64, (top + ph + 44) as i64, &foot, [80, 80, 80], 1);
    // Colour bar.
    let cbx = (left + pw + 20) as i64;
    for i in 0..ph {
        let t = 1.0 - i as f64 / ph as f64;
        c.rect(cbx, (top + i) as i64, 16, 1, viridis(t));
    }
    c.text(cbx + 20, top as i64, &fmt_num(maxc), black, 1);
    c.text(cbx + 20, (top + ph) as i64 - 8, "0", black, 1);
    // Ellipses at 1σ and 2σ.
    for e in ellipses {
        let col = [
            (e.color[0].clamp(0.0, 1.0) * 255.0) as u8,
            (e.color[1].clamp(0.0, 1.0) * 255.0) as u8,
            (e.color[2].clamp(0.0, 1.0) * 255.0) as u8,
        ];
        let to_px = |x: f64, y: f64| {
            (
                left as f64 + x * pw as f64,
                (top + ph) as f64 - y * ph as f64,
            )
        };
        let (a, b, d) = (e.cov[0], e.cov[1], e.cov[2]);
        // Principal axes of the covariance.
        let tr = 0.5 * (a + d);
        let disc = (0.25 * (a - d) * (a - d) + b * b).sqrt();
        let (l1, l2) = ((tr + disc).max(0.0), (tr - disc).max(0.0));
        let ang = 0.5 * (2.0 * b).atan2(a - d);
        for (k, thick) in [(1.0, 2), (2.0, 1)] {
            let n = 180;
            let mut prev: Option<(f64, f64)> = None;
            for i in 0..=n {
                let t = i as f64 / n as f64 * std::f64::consts::TAU;
                let (u, v) = (k * l1.sqrt() * t.cos(), k * l2.sqrt() * t.sin());
                let x = e.mean[0] + u * ang.cos() - v * ang.sin();
                let y = e.mean[1] + u * ang.sin() + v * ang.cos();
                let p = to_px(x, y);
                if let Some(q) = prev {
                    // A thin dark outline keeps the colour readable on bright and dark bins.
                    c.line(q.0, q.1, p.0, p.1, [0, 0, 0], thick + 1);
                    c.line(q.0, q.1, p.0, p.1, col, thick);
                }
                prev = Some(p);
            }
        }
        let p = to_px(e.mean[0], e.mean[1]);
        c.text(
            p.0 as i64 + 3,
            p.1 as i64 - 10,
            &e.label,
            [255, 255, 255],
            1,
        );
    }
    c
}

/// Ellipses of a model's components, for the histogram picture. Warns when the model's
/// normalization differs from the histogram's (the ellipses would then be misplaced).
pub fn model_ellipses(m: &crate::gmm::model::Model, norm: &Normalization) -> Vec<Ellipse> {
    let fs = &m.feature_space;
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-12);
    if !(close(fs.value_range[0], norm.vmin)
        && close(fs.value_range[1], norm.vmax)
        && close(fs.gradient_max, norm.gmax))
    {
        log::warn!(
            "the model's feature space (value range {:?}, gradient max {}) differs from this volume's ([{}, {}], {}): ellipses are drawn in the model's normalized coordinates",
            fs.value_range, fs.gradient_max, norm.vmin, norm.vmax, norm.gmax
        );
    }
    m.components
        .iter()
        .filter(|c| c.visible)
        .map(|c| Ellipse {
            mean: c.mean,
            cov: [c.covariance[0][0], c.covariance[0][1], c.covariance[1][1]],
            color: c.color,
            label: c.name.clone(),
        })
        .collect()
}

/// A model file's axis name as a label: file sources by their file name
/// (`value:/data/B.nii.gz` → `value:B.nii.gz`), the gradient axis as `|grad|`.
pub fn axis_label(name: &str) -> String {
    if name == "gradient_magnitude" {
        return "|grad|".into();
    }
    match name.split_once(':') {
        Some((q, src)) => {
            let file = std::path::Path::new(src)
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_else(|| src.to_string());
            format!("{q}:{file}")
        }
        None => name.to_string(),
    }
}

/// Compact number formatting for axis labels.
pub fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// A log–log line plot of `series` (name, points) as an SVG file, written atomically.
/// Points with a non-positive coordinate are left out; nothing is written when none remain.
///
/// # Errors
/// Drawing or I/O errors, with the path in the message.
pub fn log_log_svg(
    path: &std::path::Path,
    title: &str,
    xl: &str,
    yl: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> std::io::Result<()> {
    use plotters::prelude::*;
    let all: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.1.iter().cloned())
        .filter(|p| p.0 > 0.0 && p.1 > 0.0)
        .collect();
    if all.is_empty() {
        return Ok(());
    }
    let (x0, x1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (y0, y1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 600)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let mut c = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(70)
            .build_cartesian_2d(
                (x0 / 1.5..x1 * 1.5).log_scale(),
                (y0 / 2.0..y1 * 2.0).log_scale(),
            )
            .map_err(draw_err)?;
        c.configure_mesh()
            .x_desc(xl)
            .y_desc(yl)
            .draw()
            .map_err(draw_err)?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let col = Palette99::pick(i).to_rgba();
            let mut p = pts.clone();
            p.sort_by(|a, b| a.0.total_cmp(&b.0));
            c.draw_series(LineSeries::new(p.clone(), col.stroke_width(2)))
                .map_err(draw_err)?
                .label(name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(2))
                });
            c.draw_series(p.iter().map(|&q| Circle::new(q, 4, col.filled())))
                .map_err(draw_err)?;
        }
        c.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    crate::io::write_atomic(path, svg.as_bytes())
}

fn draw_err<E: std::fmt::Debug>(e: E) -> std::io::Error {
    std::io::Error::other(format!("SVG plot: {e:?}"))
}
