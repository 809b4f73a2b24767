//! Text for the plots without system fonts: a plotters backend wrapper that sets every string
//! with the embedded DejaVu Sans — rasterised pixel by pixel for PNG, written as glyph
//! outlines (plus an invisible searchable `<text>` copy) for SVG.

use std::cell::RefCell;
use std::fmt::Write as _;
use std::rc::Rc;

use ab_glyph::{point, Font, FontRef, GlyphId, OutlineCurve, PxScale, ScaleFont};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters_backend::{BackendColor, BackendCoord, BackendTextStyle, DrawingErrorKind, FontTransform};

use super::xml_escape;

/// A backend wrapper that sets all text itself with the embedded font: rasterised through
/// `draw_pixel` for bitmaps, or collected as SVG glyph outlines into `svg`.
pub(super) struct Typeset<B> {
    /// The backend that draws everything but text.
    pub(super) inner: B,
    /// The embedded font.
    pub(super) font: &'static FontRef<'static>,
    /// SVG output: glyph outlines collected here; `None` rasterises into `inner`.
    pub(super) svg: Option<Rc<RefCell<String>>>,
}

/// A line of text laid out at the origin: glyphs with their pen x, in px.
struct Layout {
    scale: PxScale,
    glyphs: Vec<(GlyphId, f32)>,
    width: f32,
    ascent: f32,
    descent: f32,
}

impl Layout {
    /// `size` is plotters' font size: the line height (ascent − descent), px.
    fn new(font: &FontRef<'static>, size: f64, text: &str) -> Self {
        let scale = PxScale::from(size as f32);
        let f = font.as_scaled(scale);
        let mut glyphs = Vec::with_capacity(text.len());
        let (mut x, mut prev) = (0.0f32, None);
        for c in text.chars() {
            let id = f.glyph_id(c);
            if let Some(p) = prev {
                x += f.kern(p, id);
            }
            glyphs.push((id, x));
            x += f.h_advance(id);
            prev = Some(id);
        }
        Self { scale, glyphs, width: x, ascent: f.ascent(), descent: f.descent() }
    }

    fn height(&self) -> f32 {
        self.ascent - self.descent
    }

    /// Where the text starts (x) and its baseline (y), relative to the anchor point.
    fn origin(&self, anchor: Pos) -> (f32, f32) {
        let x = match anchor.h_pos {
            HPos::Left => 0.0,
            HPos::Center => -self.width / 2.0,
            HPos::Right => -self.width,
        };
        let top = match anchor.v_pos {
            VPos::Top => 0.0,
            VPos::Center => -self.height() / 2.0,
            VPos::Bottom => -self.height(),
        };
        (x, top + self.ascent)
    }
}

fn rotate(t: &FontTransform, (x, y): (f32, f32)) -> (f32, f32) {
    match t {
        FontTransform::None => (x, y),
        FontTransform::Rotate90 => (-y, x),
        FontTransform::Rotate180 => (-x, -y),
        FontTransform::Rotate270 => (y, -x),
    }
}

fn degrees(t: &FontTransform) -> u32 {
    match t {
        FontTransform::None => 0,
        FontTransform::Rotate90 => 90,
        FontTransform::Rotate180 => 180,
        FontTransform::Rotate270 => 270,
    }
}

fn svg_color(c: BackendColor) -> String {
    format!("#{:02X}{:02X}{:02X}", c.rgb.0, c.rgb.1, c.rgb.2)
}

impl<B: DrawingBackend> Typeset<B> {
    fn raster_text(
        &mut self,
        layout: &Layout,
        color: BackendColor,
        anchor: Pos,
        t: &FontTransform,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        let (ox, baseline) = layout.origin(anchor);
        for &(id, gx) in &layout.glyphs {
            let glyph = id.with_scale_and_position(layout.scale, point(ox + gx, baseline));
            let Some(outlined) = self.font.outline_glyph(glyph) else { continue };
            let min = outlined.px_bounds().min;
            let mut pixels = Vec::new();
            outlined.draw(|x, y, c| pixels.push((x, y, c)));
            for (x, y, coverage) in pixels {
                let (rx, ry) = rotate(t, (min.x + x as f32 + 0.5, min.y + y as f32 + 0.5));
                let p = (pos.0 + rx.floor() as i32, pos.1 + ry.floor() as i32);
                let alpha = f64::from(coverage.min(1.0)) * color.alpha;
                if alpha > 0.0 {
                    self.inner.draw_pixel(p, BackendColor { alpha, rgb: color.rgb })?;
                }
            }
        }
        Ok(())
    }

    fn svg_text(
        &self,
        text: &str,
        layout: &Layout,
        color: BackendColor,
        anchor: Pos,
        t: &FontTransform,
        pos: BackendCoord,
    ) -> String {
        let (ox, baseline) = layout.origin(anchor);
        let f = self.font.as_scaled(layout.scale);
        let (hs, vs) = (f.h_scale_factor(), f.v_scale_factor());
        let mut d = String::new();
        for &(id, gx) in &layout.glyphs {
            let Some(outline) = self.font.outline(id) else { continue };
            let map = |p: ab_glyph::Point| (ox + gx + p.x * hs, baseline - p.y * vs);
            outline_path(&mut d, &outline.curves, map);
        }
        let mut s = format!("<g transform=\"translate({},{}) rotate({})\">", pos.0, pos.1, degrees(t));
        let fill = svg_color(color);
        let _ = write!(s, "<path d=\"{d}\" fill=\"{fill}\" fill-opacity=\"{}\"/>", color.alpha);
        let _ = writeln!(
            s,
            "<text x=\"{ox:.2}\" y=\"{baseline:.2}\" font-family=\"DejaVu Sans, sans-serif\" font-size=\"{:.2}\" \
             textLength=\"{:.2}\" lengthAdjust=\"spacingAndGlyphs\" fill=\"{fill}\" fill-opacity=\"0\">{}</text></g>",
            layout.height() * EM_PER_LINE_HEIGHT,
            layout.width.max(0.01),
            xml_escape(text)
        );
        s
    }
}

/// DejaVu Sans' em over its line height (ascent − descent = 2384 of 2048 units per em).
const EM_PER_LINE_HEIGHT: f32 = 2048.0 / 2384.0;

/// Appends the SVG path data of outline curves, starting a new sub-path wherever a curve does
/// not begin where the previous one ended.
fn outline_path(d: &mut String, curves: &[OutlineCurve], map: impl Fn(ab_glyph::Point) -> (f32, f32)) {
    let mut last: Option<ab_glyph::Point> = None;
    for c in curves {
        let start = match c {
            OutlineCurve::Line(a, _) | OutlineCurve::Quad(a, _, _) | OutlineCurve::Cubic(a, _, _, _) => *a,
        };
        if last.is_none_or(|l| (l.x - start.x).abs() > 1e-3 || (l.y - start.y).abs() > 1e-3) {
            if last.is_some() {
                d.push('Z');
            }
            let (x, y) = map(start);
            let _ = write!(d, "M{x:.2} {y:.2}");
        }
        let end = match c {
            OutlineCurve::Line(_, b) => {
                let (x, y) = map(*b);
                let _ = write!(d, "L{x:.2} {y:.2}");
                *b
            }
            OutlineCurve::Quad(_, b, e) => {
                let ((bx, by), (x, y)) = (map(*b), map(*e));
                let _ = write!(d, "Q{bx:.2} {by:.2} {x:.2} {y:.2}");
                *e
            }
            OutlineCurve::Cubic(_, b, c2, e) => {
                let ((bx, by), (cx, cy), (x, y)) = (map(*b), map(*c2), map(*e));
                let _ = write!(d, "C{bx:.2} {by:.2} {cx:.2} {cy:.2} {x:.2} {y:.2}");
                *e
            }
        };
        last = Some(end);
    }
    if last.is_some() {
        d.push('Z');
    }
}

impl<B: DrawingBackend> DrawingBackend for Typeset<B> {
    type ErrorType = B::ErrorType;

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

    /// Bitmaps get wide lines segment by segment: plotters joins the segments of a wide
    /// polyline with unbounded miters, which shoot spikes across the figure at sharp turns.
    fn draw_path<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        if self.svg.is_some() || style.stroke_width() <= 1 {
            return self.inner.draw_path(path, style);
        }
        let mut prev: Option<BackendCoord> = None;
        for p in path {
            if let Some(q) = prev {
                self.inner.draw_path([q, p], style)?;
            }
            prev = Some(p);
        }
        Ok(())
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

    fn draw_text<TStyle: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &TStyle,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let color = style.color();
        if color.alpha == 0.0 || text.is_empty() {
            return Ok(());
        }
        let layout = Layout::new(self.font, style.size(), text);
        let t = style.transform();
        match &self.svg {
            Some(buf) => {
                let s = self.svg_text(text, &layout, color, style.anchor(), &t, pos);
                buf.borrow_mut().push_str(&s);
                Ok(())
            }
            None => self.raster_text(&layout, color, style.anchor(), &t, pos),
        }
    }

    fn estimate_text_size<TStyle: BackendTextStyle>(
        &self,
        text: &str,
        style: &TStyle,
    ) -> Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
        let layout = Layout::new(self.font, style.size(), text);
        Ok((layout.width.ceil() as u32, layout.height().ceil() as u32))
    }

    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.blit_bitmap(pos, size, src)
    }
}
