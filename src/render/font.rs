//! A built-in 3×5 bitmap font for the step counter: digits, `t` and `=`.

use super::raster::Tile;

const GLYPH_WIDTH: u32 = 3;

/// `GLYPH_WIDTH × 5`: five rows of three bits each, most significant bit on the left.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b011, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        't' => [0b010, 0b111, 0b010, 0b010, 0b011],
        '=' => [0b000, 0b111, 0b000, 0b111, 0b000],
        _ => return None,
    })
}

/// Draws `text` with its top-left corner at `(left, top)`, each font pixel `scale` pixels
/// square, in palette colour `color`. Characters outside the font leave a gap; anything past
/// the tile's edge is clipped.
pub(crate) fn draw_text(
    tile: &mut Tile<'_>,
    color: u8,
    text: &str,
    left: u32,
    top: u32,
    scale: u32,
) {
    let advance = (GLYPH_WIDTH + 1) * scale;
    for (n, c) in text.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let gx = left.saturating_add((n as u32).saturating_mul(advance));
        for (row, bits) in rows.iter().enumerate() {
            for col in 0..GLYPH_WIDTH {
                if bits & (0b100 >> col) == 0 {
                    continue;
                }
                let x0 = gx.saturating_add(col * scale);
                let y0 = top.saturating_add(row as u32 * scale);
                for y in y0..y0.saturating_add(scale).min(tile.height) {
                    for x in x0..x0.saturating_add(scale).min(tile.width) {
                        tile.pixels[y as usize * tile.stride + x as usize] = color;
                    }
                }
            }
        }
    }
}

/// Width in pixels of `text` drawn at `scale`.
#[cfg(test)]
pub(crate) fn text_width(text: &str, scale: u32) -> u32 {
    let n = text.chars().count() as u32;
    (n * (GLYPH_WIDTH + 1)).saturating_sub(1) * scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digits_are_drawn_at_the_given_scale() {
        let (w, h) = (20u32, 12u32);
        let mut pixels = vec![0u8; (w * h) as usize];
        let mut tile = Tile {
            pixels: &mut pixels,
            stride: w as usize,
            width: w,
            height: h,
        };
        draw_text(&mut tile, 1, "t=1", 1, 1, 2);
        // '1' starts at x = 1 + 2 glyph advances of 8 px; its top row is the middle bit only.
        let at = |x: usize, y: usize| pixels[y * w as usize + x];
        assert_eq!(at(17 + 2, 1), 1);
        assert_eq!(at(17, 1), 0);
        assert_eq!(text_width("t=1", 2), 22);
    }

    #[test]
    fn text_past_the_edge_is_clipped() {
        let mut pixels = vec![0u8; 4 * 4];
        let mut tile = Tile {
            pixels: &mut pixels,
            stride: 4,
            width: 4,
            height: 4,
        };
        draw_text(&mut tile, 1, "888", 2, 2, 3);
        assert_eq!(pixels[15], 1);
    }
}
