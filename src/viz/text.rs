//! The embedded font and text drawing ([`ab_glyph`] outlines through [`imageproc`]).

use crate::{Error, Result};
use ab_glyph::{FontRef, PxScale};
use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_text_mut, text_size};
use std::sync::OnceLock;

/// DejaVu Sans (`assets/fonts/DejaVuSans.ttf`, Bitstream Vera licence with public-domain DejaVu changes:
/// `assets/fonts/LICENSE-DejaVu.txt`), the font of every picture and plot of the crate.
pub const FONT_TTF: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// The embedded font, parsed once.
pub fn font() -> Result<&'static FontRef<'static>> {
    static FONT: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(FONT_TTF).ok())
        .as_ref()
        .ok_or_else(|| {
            Error::invalid("the embedded font (assets/fonts/DejaVuSans.ttf) does not parse")
        })
}

/// Draws `text` with its top-left corner at `(x, y)`, `px` pixels high, cut with "…" to at most `max_w` pixels.
pub fn draw_label(
    img: &mut RgbImage,
    (x, y): (i32, i32),
    px: f32,
    color: [u8; 3],
    text: &str,
    max_w: u32,
) -> Result<()> {
    let f = font()?;
    let scale = PxScale::from(px);
    let mut s = text.to_string();
    if text_size(scale, f, &s).0 > max_w {
        let mut chars: Vec<char> = text.chars().collect();
        loop {
            chars.pop();
            let cut = chars.iter().collect::<String>().trim_end().to_string() + "…";
            if chars.is_empty() || text_size(scale, f, &cut).0 <= max_w {
                s = cut;
                break;
            }
        }
    }
    draw_text_mut(img, Rgb(color), x, y, scale, f, &s);
    Ok(())
}

/// Width (px) of `text` drawn `px` pixels high in the embedded font.
pub fn label_width(px: f32, text: &str) -> Result<u32> {
    Ok(text_size(PxScale::from(px), font()?, text).0)
}
