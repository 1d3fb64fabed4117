//! The rasteriser: a `Scene` drawn into an indexed-colour tile with coverage anti-aliasing.

use crate::sim::{Color, Scene, Shape, View};
use std::collections::HashMap;

/// Coverage steps per pixel: edge pixels get one half-way blend. Encoding time and size are
/// set by the palette, so anti-aliasing is kept cheap (see [`BLEND_BUDGET`]).
const COVERAGE_LEVELS: u32 = 2;
/// Blended edge colours are only added while the palette is this small: a clip of ≤ 16
/// colours packs into a 4-bit PNG, half the bytes to deflate. Past it, edges are hard.
const BLEND_BUDGET: usize = 16;
/// The step counter's colour (dark slate, readable on light backgrounds).
const LABEL_COLOR: Color = [60, 64, 76];
/// The step counter's colour on dark backgrounds.
const LABEL_COLOR_ON_DARK: Color = [225, 228, 235];

/// Up to 256 colours shared by every frame of one clip, so the filmstrip and GIF carry a
/// single palette.
#[derive(Debug, Default, Clone)]
pub(crate) struct Palette {
    colors: Vec<Color>,
    lookup: HashMap<Color, u8>,
}

impl Palette {
    /// The index of `color`, adding it while there is room, else the nearest entry.
    pub(crate) fn index(&mut self, color: Color) -> u8 {
        if let Some(&i) = self.lookup.get(&color) {
            return i;
        }
        if self.colors.len() < 256 {
            let i = self.colors.len() as u8;
            self.colors.push(color);
            self.lookup.insert(color, i);
            return i;
        }
        self.nearest(color)
    }

    fn nearest(&self, color: Color) -> u8 {
        let distance = |c: &Color| -> i32 {
            (0..3)
                .map(|k| {
                    let d = i32::from(c[k]) - i32::from(color[k]);
                    d * d
                })
                .sum()
        };
        let best = (0..self.colors.len()).min_by_key(|&i| distance(&self.colors[i]));
        best.map_or(0, |i| i as u8)
    }

    /// The index of a blended edge colour if the palette has room for blends.
    fn blend_index(&mut self, color: Color) -> Option<u8> {
        match self.lookup.get(&color) {
            Some(&i) => Some(i),
            None if self.colors.len() < BLEND_BUDGET => Some(self.index(color)),
            None => None,
        }
    }

    pub(crate) fn color(&self, index: u8) -> Color {
        self.colors
            .get(usize::from(index))
            .copied()
            .unwrap_or([0, 0, 0])
    }

    pub(crate) fn len(&self) -> usize {
        self.colors.len()
    }

    /// `r, g, b, r, g, b, …` as PNG's PLTE and GIF's colour table want it.
    pub(crate) fn to_rgb_bytes(&self) -> Vec<u8> {
        self.colors.iter().flatten().copied().collect()
    }
}

/// A `width × height` window onto a buffer of palette indices with row stride `stride`,
/// so frames can be drawn straight into their filmstrip tile.
pub(crate) struct Tile<'a> {
    pub(crate) pixels: &'a mut [u8],
    pub(crate) stride: usize,
    pub(crate) width: u32,
    pub(crate) height: u32,
}

/// One frame as packed RGB bytes, row-major, top row first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    pub width: u32,
    pub height: u32,
    /// `width * height * 3` bytes.
    pub pixels: Vec<u8>,
}

impl RgbFrame {
    /// The colour at pixel `(x, y)`, `(0, 0)` being the top-left corner.
    pub fn pixel(&self, x: u32, y: u32) -> Option<Color> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        Some([self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]])
    }
}

/// Draws `scene` at `width × height`, with the step counter `t=<step>` when `step` is given.
pub fn rasterize(scene: &Scene, width: u32, height: u32, step: Option<u32>) -> RgbFrame {
    let (w, h) = (width as usize, height as usize);
    let mut indices = vec![0u8; w * h];
    let mut palette = Palette::default();
    let mut tile = Tile {
        pixels: &mut indices,
        stride: w,
        width,
        height,
    };
    draw_frame(&mut tile, &mut palette, scene, step);
    let pixels = indices.iter().flat_map(|&i| palette.color(i)).collect();
    RgbFrame {
        width,
        height,
        pixels,
    }
}

/// Maps world metres to pixel coordinates: the whole view fits the frame, centred, with one
/// scale for both axes; spare room on either side shows more of the world.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Camera {
    scale: f32,
    center: [f32; 2],
    half_frame: [f32; 2],
}

impl Camera {
    pub(crate) fn new(view: &View, width: u32, height: u32) -> Camera {
        let span_x = view.x_max - view.x_min;
        let span_y = view.y_max - view.y_min;
        let scale = (width as f32 / span_x).min(height as f32 / span_y);
        Camera {
            // A degenerate view draws nothing rather than garbage.
            scale: if scale.is_finite() && scale > 0.0 {
                scale
            } else {
                0.0
            },
            center: [
                (view.x_min + view.x_max) * 0.5,
                (view.y_min + view.y_max) * 0.5,
            ],
            half_frame: [width as f32 * 0.5, height as f32 * 0.5],
        }
    }

    /// World point → pixel coordinates (x right, y down; pixel centres at `i + 0.5`).
    pub(crate) fn project(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.half_frame[0] + (p[0] - self.center[0]) * self.scale,
            self.half_frame[1] - (p[1] - self.center[1]) * self.scale,
        ]
    }

    pub(crate) fn length(&self, metres: f32) -> f32 {
        metres * self.scale
    }
}

/// Fills the tile with the scene's background, draws its shapes back to front, then the
/// step counter in the top-left corner.
pub(crate) fn draw_frame(
    tile: &mut Tile<'_>,
    palette: &mut Palette,
    scene: &Scene,
    step: Option<u32>,
) {
    let background = palette.index(scene.background);
    for y in 0..tile.height as usize {
        let row = y * tile.stride;
        tile.pixels[row..row + tile.width as usize].fill(background);
    }
    let camera = Camera::new(&scene.view, tile.width, tile.height);
    for shape in &scene.shapes {
        draw_shape(tile, palette, &camera, shape);
    }
    if let Some(step) = step {
        let color = label_color(scene.background);
        let scale = (tile.height / 120).max(1);
        let text = format!("t={step}");
        super::font::draw_text(
            tile,
            palette.index(color),
            &text,
            3 * scale,
            3 * scale,
            scale,
        );
    }
}

/// The step counter's colour on `background`.
fn label_color(background: Color) -> Color {
    let luma =
        u32::from(background[0]) * 3 + u32::from(background[1]) * 6 + u32::from(background[2]);
    if luma > 1280 {
        LABEL_COLOR
    } else {
        LABEL_COLOR_ON_DARK
    }
}

/// Enters every solid colour of `scenes` (backgrounds, shapes, step counters) in the palette
/// before any frame is drawn, so edge blends of the first frames cannot use up the room of
/// the 4-bit palette before a colour that only appears later (a trail, a target) arrives.
pub(crate) fn reserve_colors<'a>(
    palette: &mut Palette,
    scenes: impl IntoIterator<Item = &'a Scene>,
) {
    for scene in scenes {
        palette.index(scene.background);
        palette.index(label_color(scene.background));
        for shape in &scene.shapes {
            let (Shape::Rect { color, .. }
            | Shape::Circle { color, .. }
            | Shape::Line { color, .. }) = shape;
            palette.index(*color);
        }
    }
}

fn draw_shape(tile: &mut Tile<'_>, palette: &mut Palette, camera: &Camera, shape: &Shape) {
    match *shape {
        Shape::Rect {
            center,
            half_extents,
            angle,
            color,
        } => {
            let c = camera.project(center);
            let hx = camera.length(half_extents[0]);
            let hy = camera.length(half_extents[1]);
            // Pixel y points down, so a counter-clockwise world angle turns the other way.
            let (sin, cos) = (-angle).sin_cos();
            let reach = hx.abs() + hy.abs();
            let bounds = [c[0] - reach, c[1] - reach, c[0] + reach, c[1] + reach];
            let distance = |x: f32, y: f32| {
                let (dx, dy) = (x - c[0], y - c[1]);
                let u = dx * cos + dy * sin;
                let v = -dx * sin + dy * cos;
                (hx - u.abs()).min(hy - v.abs())
            };
            if angle == 0.0 {
                // Upright: a row that is solid in y is solid across [cx − hx, cx + hx] but
                // for its rims, so wide, thin bands (grounds, rulers) are filled as spans.
                let interior = |y: f32| {
                    (hy - (y - c[1]).abs() >= 0.25).then(|| (c[0] - hx + 0.25, c[0] + hx - 0.25))
                };
                fill(tile, palette, color, bounds, distance, interior);
            } else {
                fill(tile, palette, color, bounds, distance, |_| None);
            }
        }
        Shape::Circle {
            center,
            radius,
            color,
        } => {
            let c = camera.project(center);
            let r = camera.length(radius);
            let bounds = [c[0] - r, c[1] - r, c[0] + r, c[1] + r];
            fill(
                tile,
                palette,
                color,
                bounds,
                |x, y| r - ((x - c[0]).powi(2) + (y - c[1]).powi(2)).sqrt(),
                |_| None,
            );
        }
        Shape::Line {
            from,
            to,
            width,
            color,
        } => {
            // A capsule: the stroke with round caps, so joints and ends look finished.
            let a = camera.project(from);
            let b = camera.project(to);
            let r = camera.length(width) * 0.5;
            let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
            let len2 = ex * ex + ey * ey;
            let bounds = [
                a[0].min(b[0]) - r,
                a[1].min(b[1]) - r,
                a[0].max(b[0]) + r,
                a[1].max(b[1]) + r,
            ];
            let distance = |x: f32, y: f32| {
                let (px, py) = (x - a[0], y - a[1]);
                let t = if len2 > 0.0 {
                    ((px * ex + py * ey) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                r - ((px - t * ex).powi(2) + (py - t * ey).powi(2)).sqrt()
            };
            fill(tile, palette, color, bounds, distance, |_| None);
        }
    }
}

/// Paints `color` wherever `distance(x, y)` (pixels inside the shape's edge, negative outside)
/// covers a pixel centre, blending the one-pixel rim by coverage. `interior(y)` may name an
/// x range of pixel centres on row `y` that are certainly solid, filled as one span.
fn fill(
    tile: &mut Tile<'_>,
    palette: &mut Palette,
    color: Color,
    bounds: [f32; 4],
    distance: impl Fn(f32, f32) -> f32,
    interior: impl Fn(f32) -> Option<(f32, f32)>,
) {
    // `as` saturates, so NaN or huge coordinates clamp into the tile instead of wrapping.
    let x0 = ((bounds[0] - 1.0).floor().max(0.0) as u32).min(tile.width);
    let y0 = ((bounds[1] - 1.0).floor().max(0.0) as u32).min(tile.height);
    let x1 = ((bounds[2] + 1.0).ceil().max(0.0) as u32).min(tile.width);
    let y1 = ((bounds[3] + 1.0).ceil().max(0.0) as u32).min(tile.height);
    if x0 >= x1 || y0 >= y1 {
        return;
    }
    let solid = palette.index(color);
    // Blends of this colour over each (underlying index, coverage level), computed once per
    // shape; `NO_BLEND` once the palette is out of room for blends.
    const UNSEEN: u16 = u16::MAX;
    const NO_BLEND: u16 = u16::MAX - 1;
    let mut blends = [UNSEEN; 256 * COVERAGE_LEVELS as usize];
    for y in y0..y1 {
        let row = y as usize * tile.stride;
        let cy = y as f32 + 0.5;
        // Pixels [span.0, span.1) of this row are solid: centres within the interior range.
        let span = interior(cy).map_or((x1, x1), |(a, b)| {
            let first = ((a - 0.5).ceil().max(0.0) as u32).clamp(x0, x1);
            let end = (((b - 0.5).floor() + 1.0).max(0.0) as u32).clamp(first, x1);
            (first, end)
        });
        let mut x = x0;
        while x < x1 {
            if x >= span.0 && x < span.1 {
                let start = row + x as usize;
                tile.pixels[start..start + (span.1 - x) as usize].fill(solid);
                x = span.1;
                continue;
            }
            let d = distance(x as f32 + 0.5, cy);
            // Every shape's distance is 1-Lipschitz (a rectangle's underestimates outside
            // its corners, still within 1 a pixel), so deep inside or far outside a run of
            // pixels is settled by one evaluation: solid needs d ≥ 0.25, empty d < −0.25.
            if d >= 1.25 {
                let run = ((d - 0.25) as u32 + 1).min(x1 - x);
                let start = row + x as usize;
                tile.pixels[start..start + run as usize].fill(solid);
                x += run;
                continue;
            }
            if d <= -1.25 {
                x += ((-d - 0.25) as u32).min(x1 - x);
                continue;
            }
            let coverage = (d + 0.5).clamp(0.0, 1.0);
            // Round half up without a libm call (coverage is never negative).
            let level = (coverage * COVERAGE_LEVELS as f32 + 0.5) as u32;
            let here = x;
            x += 1;
            if level == 0 {
                continue;
            }
            let pixel = &mut tile.pixels[row + here as usize];
            if level >= COVERAGE_LEVELS {
                *pixel = solid;
                continue;
            }
            let key = usize::from(*pixel) * COVERAGE_LEVELS as usize + level as usize;
            if blends[key] == UNSEEN {
                let alpha = level as f32 / COVERAGE_LEVELS as f32;
                let mixed = mix(palette.color(*pixel), color, alpha);
                blends[key] = palette.blend_index(mixed).map_or(NO_BLEND, u16::from);
            }
            match blends[key] {
                NO_BLEND if coverage >= 0.5 => *pixel = solid,
                NO_BLEND => {}
                blend => *pixel = blend as u8,
            }
        }
    }
}

fn mix(under: Color, over: Color, alpha: f32) -> Color {
    let channel = |k: usize| {
        let u = f32::from(under[k]);
        (u + (f32::from(over[k]) - u) * alpha).round() as u8
    };
    [channel(0), channel(1), channel(2)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim;

    const CART: Color = [40, 70, 140];
    const POLE: Color = [226, 150, 40];

    fn cartpole_frame(state: [f32; 2]) -> (RgbFrame, Camera) {
        let env = sim::make("cartpole").expect("cartpole is registered");
        let scene = env.scene(&state);
        let camera = Camera::new(&scene.view, 320, 240);
        (rasterize(&scene, 320, 240, None), camera)
    }

    fn pixels_of(frame: &RgbFrame, color: Color) -> Vec<(u32, u32)> {
        let mut found = Vec::new();
        for y in 0..frame.height {
            for x in 0..frame.width {
                if frame.pixel(x, y) == Some(color) {
                    found.push((x, y));
                }
            }
        }
        found
    }

    fn mean_x(points: &[(u32, u32)]) -> f32 {
        points.iter().map(|p| p.0 as f32 + 0.5).sum::<f32>() / points.len() as f32
    }

    #[test]
    fn the_cart_is_drawn_where_the_state_puts_it() {
        let (frame, camera) = cartpole_frame([1.0, 0.0]);
        let [cx, cy] = camera.project([1.0, 0.0]);
        let cart = pixels_of(&frame, CART);
        assert!(cart.len() > 100, "cart pixels: {}", cart.len());
        assert!(
            (mean_x(&cart) - cx).abs() < 1.0,
            "cart x {} vs {cx}",
            mean_x(&cart)
        );
        // Just right of the axle, inside the cart body.
        assert_eq!(frame.pixel((cx + 6.0) as u32, cy as u32), Some(CART));
        let pole = pixels_of(&frame, POLE);
        assert!(!pole.is_empty());
        assert!(
            pole.iter().all(|&(_, y)| (y as f32) < cy),
            "the upright pole is above the axle"
        );
        assert!(
            (mean_x(&pole) - cx).abs() < 1.0,
            "upright pole centred on the cart"
        );
    }

    #[test]
    fn a_pole_tilted_clockwise_leans_right() {
        let (upright, _) = cartpole_frame([0.0, 0.0]);
        let (tilted, camera) = cartpole_frame([0.0, 0.4]);
        let [cx, _] = camera.project([0.0, 0.0]);
        let upright_x = mean_x(&pixels_of(&upright, POLE));
        let tilted_x = mean_x(&pixels_of(&tilted, POLE));
        // The pole's midpoint sits half a pole length × sin θ to the right of the axle.
        let expected = cx + camera.length(0.5 * 0.4f32.sin());
        assert!(tilted_x > upright_x + 5.0, "{tilted_x} vs {upright_x}");
        assert!(
            (tilted_x - expected).abs() < 2.0,
            "{tilted_x} vs {expected}"
        );
    }

    #[test]
    fn a_wide_view_is_letterboxed_with_the_background() {
        let (frame, camera) = cartpole_frame([0.0, 0.0]);
        let view = sim::make("cartpole")
            .expect("cartpole")
            .scene(&[0.0, 0.0])
            .view;
        // CartPole's view is wider than 4:3: full width used, bands above and below.
        let left = camera.project([view.x_min, 0.0]);
        let right = camera.project([view.x_max, 0.0]);
        assert!(left[0].abs() < 0.01 && (right[0] - 320.0).abs() < 0.01);
        assert_eq!(frame.pixel(160, 2), Some([246, 247, 251]));
    }

    #[test]
    fn the_step_counter_is_drawn_in_the_corner() {
        let env = sim::make("cartpole").expect("cartpole is registered");
        let scene = env.scene(&[0.0, 0.0]);
        let plain = rasterize(&scene, 320, 240, None);
        let labelled = rasterize(&scene, 320, 240, Some(37));
        let corner = |f: &RgbFrame| {
            (0..40)
                .flat_map(|x| (0..20).map(move |y| (x, y)))
                .filter(|&(x, y)| f.pixel(x, y) == Some(LABEL_COLOR))
                .count()
        };
        assert_eq!(corner(&plain), 0);
        assert!(corner(&labelled) > 20);
    }

    #[test]
    fn odd_scenes_do_not_panic() {
        let scene = Scene {
            view: View {
                x_min: 0.0,
                x_max: 0.0,
                y_min: 0.0,
                y_max: f32::NAN,
            },
            background: [0, 0, 0],
            shapes: vec![
                Shape::Circle {
                    center: [f32::NAN, 1e30],
                    radius: -1.0,
                    color: [1, 2, 3],
                },
                Shape::Line {
                    from: [0.0, 0.0],
                    to: [0.0, 0.0],
                    width: 0.1,
                    color: [4, 5, 6],
                },
            ],
        };
        let frame = rasterize(&scene, 7, 5, Some(123));
        assert_eq!(frame.pixels.len(), 7 * 5 * 3);
    }

    #[test]
    fn the_palette_never_exceeds_256_colours() {
        let mut palette = Palette::default();
        for i in 0..300u32 {
            palette.index([i as u8, (i >> 8) as u8, 7]);
        }
        assert_eq!(palette.len(), 256);
        assert_eq!(palette.index([255, 0, 7]), 255);
    }
}
