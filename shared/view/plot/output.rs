//! One drawing, two files: plotters draws the figure once as SVG, usvg reads that SVG with the
//! embedded font as its only font and turns every label into glyph outlines, and both files
//! come from that one tree — the SVG through usvg's writer, the PNG through resvg. So the two
//! look the same, and neither depends on a font on the viewing machine.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use resvg::tiny_skia;
use usvg::fontdb::Database;
use usvg::roxmltree;

use super::{xml_escape, PlotError, FONT_TTF};

/// The family every label is set in: plotters measures text with it and writes it into the
/// SVG, where usvg finds it in [`fonts`] (the embedded DejaVu Sans, under its own name).
pub(super) const FONT_FAMILY: &str = "DejaVu Sans";

/// The embedded font as the only font usvg may use; also registered with plotters, which
/// measures legend and title text with it. `None` if the font does not parse (a corrupt build).
fn fonts() -> Result<Arc<Database>, PlotError> {
    static FONTS: OnceLock<Option<Arc<Database>>> = OnceLock::new();
    let db = FONTS.get_or_init(|| {
        plotters::style::register_font(FONT_FAMILY, plotters::style::FontStyle::Normal, FONT_TTF).ok()?;
        let mut db = Database::new();
        db.load_font_data(FONT_TTF.to_vec());
        let family = db.faces().next()?.families.first()?.0.clone();
        if family != FONT_FAMILY {
            return None;
        }
        // generic families ("sans-serif" of a hand-edited figure, say) resolve to it too
        db.set_sans_serif_family(family);
        Some(Arc::new(db))
    });
    db.clone().ok_or(PlotError::Font)
}

/// Makes sure plotters can measure text before anything is drawn (see [`fonts`]).
pub(super) fn prepare_fonts() -> Result<(), PlotError> {
    fonts().map(drop)
}

/// Writes the figure that `draw` puts on a plotters SVG backend of `size` px to `svg` and `png`.
pub(super) fn write_figure(
    title: &str,
    size: (u32, u32),
    svg: &Path,
    png: &Path,
    draw: impl FnOnce(&mut String) -> Result<(), String>,
) -> Result<(), PlotError> {
    let fontdb = fonts()?;
    let draw_err = |detail: String| PlotError::Draw { path: svg.to_path_buf(), detail };
    let mut drawn = String::new();
    draw(&mut drawn).map_err(draw_err)?;
    let doc = roxmltree::Document::parse(&drawn).map_err(|e| draw_err(e.to_string()))?;
    let options = usvg::Options { fontdb, font_family: FONT_FAMILY.into(), ..usvg::Options::default() };
    let tree = usvg::Tree::from_xmltree(&doc, &options).map_err(|e| draw_err(e.to_string()))?;
    let outlined = outlined_svg(&tree, svg);
    let page = finish_svg(&outlined, title, size, &searchable_text(&doc));
    std::fs::write(svg, page).map_err(|source| PlotError::Write { path: svg.to_path_buf(), source })?;
    write_png(png, &tree)
}

/// The tree as SVG with every label as glyph outlines. Element ids get the file's stem as
/// prefix, so that figures inlined into one page cannot refer to each other's ids.
fn outlined_svg(tree: &usvg::Tree, path: &Path) -> String {
    let stem = path.file_stem().map_or(String::new(), |s| s.to_string_lossy().into_owned());
    let options = usvg::WriteOptions {
        id_prefix: Some(format!("{stem}-")),
        preserve_text: false,
        ..usvg::WriteOptions::default()
    };
    tree.to_string(&options)
}

/// plotters' own `<text>` elements, unchanged: laid over the outlines invisibly, they make
/// the labels searchable and selectable (exactly over the outlines where the viewer has
/// DejaVu Sans, near them elsewhere).
fn searchable_text<'a>(doc: &roxmltree::Document<'a>) -> String {
    let texts = doc.descendants().filter(|n| n.has_tag_name("text")).map(|n| &doc.input_text()[n.range()]);
    let mut layer = String::from("<g fill-opacity=\"0\">\n");
    for t in texts {
        layer.push_str(t);
        layer.push('\n');
    }
    layer.push_str("</g>\n");
    layer
}

/// Adds to usvg's document what its writer leaves out: a `viewBox` (so that the figure scales
/// when a page sets its width), the `<title>` and the searchable text layer on top.
fn finish_svg(outlined: &str, title: &str, (w, h): (u32, u32), text_layer: &str) -> String {
    let mut doc = outlined.trim_end().to_string();
    if let Some(end) = doc.rfind("</svg>") {
        doc.insert_str(end, text_layer);
    }
    if let Some(open_end) = doc.find('>') {
        doc.insert_str(open_end + 1, &format!("\n<title>{}</title>", xml_escape(title)));
        doc.insert_str(open_end, &format!(" viewBox=\"0 0 {w} {h}\""));
    }
    doc.push('\n');
    doc
}

/// Renders the tree on white and writes it as an 8-bit RGB PNG (no alpha: figures are opaque,
/// and RGB keeps the files a quarter smaller).
fn write_png(path: &Path, tree: &usvg::Tree) -> Result<(), PlotError> {
    let size = tree.size().to_int_size();
    let write_err = |e: std::io::Error| PlotError::Write { path: path.to_path_buf(), source: e };
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| PlotError::Draw { path: path.to_path_buf(), detail: format!("cannot render {size:?} px") })?;
    pixmap.fill(tiny_skia::Color::WHITE);
    resvg::render(tree, tiny_skia::Transform::identity(), &mut pixmap.as_mut());
    // opaque everywhere, so the premultiplied channels are the colour itself
    let rgb: Vec<u8> = pixmap.data().chunks_exact(4).flat_map(|px| [px[0], px[1], px[2]]).collect();

    let encode_err = |e: png::EncodingError| write_err(std::io::Error::other(e));
    let file = std::fs::File::create(path).map_err(write_err)?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), size.width(), size.height());
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::High);
    enc.set_filter(png::Filter::Adaptive);
    let mut writer = enc.write_header().map_err(encode_err)?;
    writer.write_image_data(&rgb).map_err(encode_err)?;
    writer.finish().map_err(encode_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_font_covers_every_character_the_figures_use() {
        let font = ttf_parser::Face::parse(FONT_TTF, 0).expect("embedded font parses");
        for c in "µ±−ẑ₁₂ΔzuABCxyz0123456789%().,:/|–·≥ ".chars() {
            assert!(font.glyph_index(c).is_some_and(|g| g.0 != 0), "no glyph for {c:?}");
        }
    }
}
