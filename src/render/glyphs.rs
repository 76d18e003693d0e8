//! Text on bitmap figures, each glyph at its own left side bearing. plotters' `ab_glyph` text
//! places every glyph's outline at the pen position, ignoring where the outline starts, so a
//! glyph that starts left of the pen (DejaVu Sans' `J`) leaves a gap before it ("MP JPE"). A
//! bitmap figure is drawn through [`Glyphs`], which lays the text out itself; everything else
//! goes to the wrapped backend unchanged. SVG figures carry their text as text and need none.

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use plotters::prelude::*;
use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind,
};

use super::FONT;

/// A drawing backend that draws text with [`FONT`], glyph by glyph at their bearings.
pub(crate) struct Glyphs<B>(pub B);

impl<B: DrawingBackend> DrawingBackend for Glyphs<B> {
    type ErrorType = B::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.0.get_size()
    }

    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.ensure_prepared()
    }

    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.present()
    }

    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_pixel(point, color)
    }

    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_line(from, to, style)
    }

    fn draw_rect<S: BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_rect(upper_left, bottom_right, style, fill)
    }

    fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_path(path, style)
    }

    fn draw_circle<S: BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.draw_circle(center, radius, style, fill)
    }

    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.fill_polygon(vert, style)
    }

    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.0.blit_bitmap(pos, size, src)
    }

    /// As plotters' own `draw_text` (the same layout box, anchor and rotation), but each glyph
    /// drawn where its outline starts.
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
        let font_error = |e: &dyn std::fmt::Display| {
            DrawingErrorKind::FontError(Box::new(std::io::Error::other(e.to_string())))
        };
        let ((min_x, min_y), (max_x, max_y)) =
            style.layout_box(text).map_err(|e| font_error(&e))?;
        let (width, height) = (max_x - min_x, max_y - min_y);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0,
            HPos::Right => -width,
            HPos::Center => -width / 2,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0,
            VPos::Center => -height / 2,
            VPos::Bottom => -height,
        };
        let transform = style.transform();
        let (w, h) = self.get_size();
        let font = FontRef::try_from_slice(FONT).map_err(|e| font_error(&e))?;
        let size = style.size() as f32;
        let scaled = font.as_scaled(PxScale::from(size));
        let mut pen = 0f32;
        let mut previous = None;
        for c in text.chars() {
            let id = scaled.glyph_id(c);
            if let Some(p) = previous {
                pen += scaled.kern(p, id);
            }
            previous = Some(id);
            let glyph = id.with_scale_and_position(size, ab_glyph::point(pen, 0.0));
            pen += scaled.h_advance(id);
            let Some(outline) = font.outline_glyph(glyph) else {
                continue;
            };
            let bounds = outline.px_bounds();
            // plotters' vertical placement: the baseline half the size below the top.
            let (left, top) = (bounds.min.x as i32, (size / 2.0 + bounds.min.y) as i32);
            let mut coverage = Vec::new();
            outline.draw(|x, y, c| coverage.push((x as i32 + left, y as i32 + top, c)));
            for (x, y, c) in coverage {
                let (x, y) = transform.transform(x + dx - min_x, y + dy - min_y);
                let (x, y) = (pos.0 + x, pos.1 + y);
                if x >= 0 && x < w as i32 && y >= 0 && y < h as i32 {
                    let alpha = color.alpha * f64::from(c);
                    self.draw_pixel((x, y), BackendColor { alpha, ..color })?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The first inked column of `text` drawn at 20 px from x = 10 on a white bitmap,
    /// through [`Glyphs`] or plotters' own text.
    fn first_ink(text: &str, glyphs: bool) -> usize {
        super::super::register_font().unwrap();
        let (w, h) = (200u32, 40u32);
        let mut rgb = vec![255u8; (w * h * 3) as usize];
        let style = (super::super::FAMILY, 20).into_font().color(&BLACK);
        let bitmap = BitMapBackend::with_buffer(&mut rgb, (w, h));
        if glyphs {
            let root = Glyphs(bitmap).into_drawing_area();
            root.draw_text(text, &style, (10, 10)).unwrap();
            root.present().unwrap();
        } else {
            let root = bitmap.into_drawing_area();
            root.draw_text(text, &style, (10, 10)).unwrap();
            root.present().unwrap();
        }
        (0..w as usize)
            .position(|x| (0..h as usize).any(|y| rgb[3 * (y * w as usize + x)] < 128))
            .unwrap()
    }

    /// "MPJPE" rendered as "MP JPE": DejaVu Sans' `J` starts left of the pen (a negative left
    /// side bearing) and plotters drew every glyph from the pen, so `J` stood apart from `P`.
    /// Drawn here, each glyph starts where the font says.
    #[test]
    fn glyphs_start_at_their_side_bearing() {
        let font = FontRef::try_from_slice(FONT).unwrap();
        let scaled = font.as_scaled(PxScale::from(20.0));
        for c in ['J', 'M', 'P'] {
            let bearing = scaled.h_side_bearing(scaled.glyph_id(c));
            let want = (10.0 + bearing).floor() as usize;
            let got = first_ink(&c.to_string(), true);
            assert!(
                got.abs_diff(want) <= 1,
                "{c}: ink from {got}, the font says {want}"
            );
        }
        let bearing = scaled.h_side_bearing(scaled.glyph_id('J'));
        assert!(bearing < 0.0, "J starts left of the pen: {bearing}");
        assert!(first_ink("J", true) < first_ink("J", false));
    }
}
