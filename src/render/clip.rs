//! Clips: every frame of a segment tiled into one filmstrip PNG for the player, or a looping GIF.

use super::raster::{draw_frame, reserve_colors, Palette, Tile};
use crate::sim::{Env, Scene, View};
use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

/// Longest side of a filmstrip; browsers refuse images somewhere past 16k–32k px.
pub const MAX_FILMSTRIP_SIDE: u32 = 8192;

/// How the player finds frame `i` in a filmstrip: column `i % columns`, row `i / columns`,
/// each tile `width × height` pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClipMeta {
    pub frames: u32,
    /// Playback rate: the env's steps per second over `steps_per_frame`, i.e. real time.
    pub fps: f32,
    /// Env steps between consecutive frames; frame `i` shows step `i · steps_per_frame` of
    /// the segment (for tying a press on a frame to the step it shows).
    #[serde(default = "one")]
    pub steps_per_frame: u32,
    pub width: u32,
    pub height: u32,
    pub columns: u32,
    pub rows: u32,
}

/// The grid for `frames` tiles of `width × height`: roughly square, so neither side nears the
/// browser limit, with each side at most [`MAX_FILMSTRIP_SIDE`].
pub fn filmstrip_layout(frames: u32, width: u32, height: u32) -> Result<(u32, u32)> {
    ensure!(frames > 0, "a clip needs at least one frame");
    ensure!(
        width > 0 && height > 0,
        "frame size {width}×{height} is empty"
    );
    let max_columns = MAX_FILMSTRIP_SIDE / width;
    let max_rows = MAX_FILMSTRIP_SIDE / height;
    ensure!(
        max_columns > 0 && max_rows > 0,
        "frame size {width}×{height} exceeds {MAX_FILMSTRIP_SIDE} px"
    );
    let square = (f64::from(frames) * f64::from(height) / f64::from(width))
        .sqrt()
        .ceil() as u32;
    let columns = square.clamp(1, max_columns).min(frames);
    let rows = frames.div_ceil(columns);
    if rows > max_rows {
        bail!("{frames} frames of {width}×{height} do not fit in {MAX_FILMSTRIP_SIDE}² px");
    }
    Ok((columns, rows))
}

fn one() -> u32 {
    1
}

/// The states a clip shows (every `clip_stride`-th), each with the step number it is drawn
/// with, and the stride.
fn clip_frames<'a>(env: &dyn Env, render_states: &'a [Vec<f32>]) -> (Vec<(u32, &'a [f32])>, u32) {
    let stride = env.clip_stride().max(1);
    let frames = render_states
        .iter()
        .enumerate()
        .step_by(stride)
        .map(|(step, state)| (step as u32, state.as_slice()))
        .collect();
    (frames, stride as u32)
}

/// Each shown frame's step number and scene, drawn with the clip's one camera.
fn clip_scenes(env: &dyn Env, shown: &[(u32, &[f32])], view: View) -> Vec<(u32, Scene)> {
    shown
        .iter()
        .map(|&(step, state)| {
            let scene = Scene {
                view,
                ..env.scene(state)
            };
            (step, scene)
        })
        .collect()
}

/// The playback rate of `env`'s clips: real time at one frame per `stride` steps.
fn clip_fps(env: &dyn Env, stride: u32) -> f32 {
    env.fps() / stride as f32
}

/// The timing of `render_gif`'s GIF of `render_states` (frames, real-time rate, steps per
/// frame) in the filmstrip's terms, its one frame at a time counted as a 1×1 grid.
pub fn gif_meta(env: &dyn Env, render_states: &[Vec<f32>], width: u32, height: u32) -> ClipMeta {
    let (shown, steps_per_frame) = clip_frames(env, render_states);
    ClipMeta {
        frames: shown.len() as u32,
        fps: clip_fps(env, steps_per_frame),
        steps_per_frame,
        width,
        height,
        columns: 1,
        rows: 1,
    }
}

/// A filmstrip's image data as the PNG will hold it: 4-bit indices (two a byte) when the
/// clip has at most 16 colours, else 8-bit.
struct FilmstripImage {
    data: Vec<u8>,
    depth: png::BitDepth,
    palette: Palette,
    meta: ClipMeta,
}

/// Draws every frame, the step counter on each, one band of tiles at a time: a band
/// (`columns` tiles side by side) is drawn in 8-bit indices into a small buffer that stays in
/// cache and is packed into the image at once, instead of drawing the whole grid first (6 MB
/// for 75 frames of 320×240) and packing it afterwards.
fn draw_filmstrip(
    env: &dyn Env,
    render_states: &[Vec<f32>],
    width: u32,
    height: u32,
) -> Result<FilmstripImage> {
    let (shown, steps_per_frame) = clip_frames(env, render_states);
    let frames = u32::try_from(shown.len()).context("too many frames")?;
    let (columns, rows) = filmstrip_layout(frames, width, height)?;
    let view = env.clip_view(render_states);
    let scenes = clip_scenes(env, &shown, view);
    let mut palette = Palette::default();
    reserve_colors(&mut palette, scenes.iter().map(|(_, scene)| scene));
    // Edge blends only join a palette of fewer than 16 colours, so the solid colours alone
    // decide the depth before anything is drawn.
    let four_bit = palette.len() <= 16;
    let stride = (columns * width) as usize;
    let band_rows = height as usize;
    let band_bytes = if four_bit { stride.div_ceil(2) } else { stride } * band_rows;
    let mut data = take_buffer(band_bytes * rows as usize);
    let mut band = take_buffer(stride * band_rows);
    for row in 0..rows {
        for col in 0..columns {
            let slot = row * columns + col;
            let origin = (col * width) as usize;
            match scenes.get(slot as usize) {
                Some((step, scene)) => {
                    let mut tile = Tile {
                        pixels: &mut band[origin..],
                        stride,
                        width,
                        height,
                    };
                    draw_frame(&mut tile, &mut palette, scene, Some(*step));
                }
                // Unused slots after the last frame take palette index 0, the first
                // frame's background, which compresses to nothing.
                None => {
                    for y in 0..band_rows {
                        band[y * stride + origin..y * stride + origin + width as usize].fill(0);
                    }
                }
            }
        }
        let out = &mut data[row as usize * band_bytes..(row as usize + 1) * band_bytes];
        if four_bit {
            pack_nibbles_into(&band, stride, out);
        } else {
            out.copy_from_slice(&band);
        }
    }
    give_back(band);
    let meta = ClipMeta {
        frames,
        fps: clip_fps(env, steps_per_frame),
        steps_per_frame,
        width,
        height,
        columns,
        rows,
    };
    let depth = if four_bit {
        png::BitDepth::Four
    } else {
        png::BitDepth::Eight
    };
    Ok(FilmstripImage {
        data,
        depth,
        palette,
        meta,
    })
}

/// Renders the clip as one indexed-colour PNG with all frames tiled (see [`ClipMeta`]).
pub fn render_filmstrip(
    env: &dyn Env,
    render_states: &[Vec<f32>],
    width: u32,
    height: u32,
) -> Result<(Vec<u8>, ClipMeta)> {
    let image = draw_filmstrip(env, render_states, width, height)?;
    let meta = image.meta;
    let png = encode_indexed_png(&image, meta.columns * width, meta.rows * height);
    give_back(image.data);
    Ok((png?, meta))
}

/// Filmstrip buffers are megabytes (75 frames of 320×240 is 6 MB of indices); fresh ones
/// cost page faults that were a fifth of a clip's time, so a few are kept for reuse.
static SCRATCH: std::sync::Mutex<Vec<Vec<u8>>> = std::sync::Mutex::new(Vec::new());
/// Buffers kept: one per rendering thread that is usually busy (workers), no more.
const SCRATCH_KEPT: usize = 2;

/// A buffer of `len` bytes, reusing a kept one when there is one: its contents are
/// whatever was left in it, for callers that write every byte.
fn take_buffer(len: usize) -> Vec<u8> {
    let mut buffer = SCRATCH
        .lock()
        .ok()
        .and_then(|mut kept| kept.pop())
        .unwrap_or_default();
    buffer.resize(len, 0);
    buffer
}

/// Returns a buffer from [`take_buffer`] for reuse.
fn give_back(buffer: Vec<u8>) {
    if let Ok(mut kept) = SCRATCH.lock() {
        if kept.len() < SCRATCH_KEPT {
            kept.push(buffer);
        }
    }
}

fn encode_indexed_png(image: &FilmstripImage, width: u32, height: u32) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(image.data.len() / 16);
    {
        let mut encoder = png::Encoder::new(&mut out, width, height);
        encoder.set_color(png::ColorType::Indexed);
        encoder.set_depth(image.depth);
        encoder.set_palette(image.palette.to_rgb_bytes());
        // Consecutive frames sit side by side and repeat each other: plain LZ77 finds that,
        // and indexed data gains nothing from prediction filters. zlib level 1 is the sweet
        // spot measured on CartPole (fdeflate's ultra-fast mode misses the cross-frame
        // matches and doubles the size; higher levels halve it again at 3× the time).
        // The compression setting resets the filter, so it goes first.
        encoder.set_deflate_compression(png::DeflateCompression::Level(1));
        encoder.set_filter(png::Filter::NoFilter);
        let mut writer = encoder.write_header().context("png header")?;
        writer.write_image_data(&image.data).context("png data")?;
        writer.finish().context("png end")?;
    }
    Ok(out)
}

/// Two 4-bit indices per byte, high nibble first, each row padded to a whole byte.
#[cfg(test)]
fn pack_nibbles(indices: &[u8], width: usize) -> Vec<u8> {
    let width = width.max(1);
    let mut packed = vec![0u8; width.div_ceil(2) * (indices.len() / width)];
    pack_nibbles_into(indices, width, &mut packed);
    packed
}

/// [`pack_nibbles`] into `packed` (`width.div_ceil(2)` bytes a row).
fn pack_nibbles_into(indices: &[u8], width: usize, packed: &mut [u8]) {
    let width = width.max(1);
    let row_bytes = width.div_ceil(2);
    for (row, out) in indices
        .chunks_exact(width)
        .zip(packed.chunks_exact_mut(row_bytes))
    {
        // Eight indices at a time as one word: the even ones to the high nibbles, the odd
        // ones to the low, then the four bytes gathered (3× the per-pair loop here).
        const NIBBLES: u64 = 0x000F_000F_000F_000F;
        let (in_words, in_rest) = row.as_chunks::<8>();
        let (out_head, out_rest) = out.split_at_mut(in_words.len() * 4);
        let (out_words, _) = out_head.as_chunks_mut::<4>();
        for (word, quad) in in_words.iter().zip(out_words.iter_mut()) {
            let v = u64::from_le_bytes(*word);
            let lanes = (v & NIBBLES) << 4 | (v >> 8) & NIBBLES;
            let bytes = (lanes & 0xFF)
                | (lanes >> 8) & 0xFF00
                | (lanes >> 16) & 0xFF_0000
                | (lanes >> 24) & 0xFF00_0000;
            *quad = (bytes as u32).to_le_bytes();
        }
        for (pair, byte) in in_rest.chunks_exact(2).zip(out_rest.iter_mut()) {
            *byte = pair[0] << 4 | (pair[1] & 0x0f);
        }
        if width % 2 == 1 {
            out[row_bytes - 1] = row[width - 1] << 4;
        }
    }
}

/// Renders the clip as an animated GIF that loops forever at the environment's frame rate.
pub fn render_gif(
    env: &dyn Env,
    render_states: &[Vec<f32>],
    width: u32,
    height: u32,
) -> Result<Vec<u8>> {
    let w16 = u16::try_from(width).context("GIF width exceeds 65535")?;
    let h16 = u16::try_from(height).context("GIF height exceeds 65535")?;
    let (shown, stride) = clip_frames(env, render_states);
    ensure!(!shown.is_empty(), "a clip needs at least one frame");
    ensure!(
        width > 0 && height > 0,
        "frame size {width}×{height} is empty"
    );
    let fps = clip_fps(env, stride);
    ensure!(
        fps.is_finite() && fps > 0.0,
        "frame rate {fps} is not positive"
    );

    let (w, h) = (width as usize, height as usize);
    let view = env.clip_view(render_states);
    let scenes = clip_scenes(env, &shown, view);
    let mut palette = Palette::default();
    reserve_colors(&mut palette, scenes.iter().map(|(_, scene)| scene));
    let mut frames_indices = Vec::with_capacity(scenes.len());
    for (step, scene) in &scenes {
        let mut pixels = vec![0u8; w * h];
        let mut tile = Tile {
            pixels: &mut pixels,
            stride: w,
            width,
            height,
        };
        draw_frame(&mut tile, &mut palette, scene, Some(*step));
        frames_indices.push(pixels);
    }

    let mut out = Vec::new();
    {
        let mut encoder = gif::Encoder::new(&mut out, w16, h16, &palette.to_rgb_bytes())?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        let mut previous: Option<&Vec<u8>> = None;
        for (i, pixels) in frames_indices.iter().enumerate() {
            // GIF delays are whole centiseconds: round the running total so the clip keeps time.
            let centis = |n: usize| (n as f64 * 100.0 / f64::from(fps)).round() as i64;
            let delay = (centis(i + 1) - centis(i)).clamp(1, i64::from(u16::MAX)) as u16;
            // Only the rectangle that changed since the previous frame is stored.
            let [x0, y0, x1, y1] = match previous {
                Some(before) => changed_rect(before, pixels, w, h).unwrap_or([0, 0, 1, 1]),
                None => [0, 0, w, h],
            };
            let mut sub = Vec::with_capacity((x1 - x0) * (y1 - y0));
            for y in y0..y1 {
                sub.extend_from_slice(&pixels[y * w + x0..y * w + x1]);
            }
            let mut frame =
                gif::Frame::from_indexed_pixels((x1 - x0) as u16, (y1 - y0) as u16, sub, None);
            frame.left = x0 as u16;
            frame.top = y0 as u16;
            frame.delay = delay;
            frame.dispose = gif::DisposalMethod::Keep;
            encoder.write_frame(&frame)?;
            previous = Some(pixels);
        }
    }
    Ok(out)
}

/// The bounding box `[x0, y0, x1, y1)` of pixels that differ, or `None` if none do.
fn changed_rect(before: &[u8], after: &[u8], w: usize, h: usize) -> Option<[usize; 4]> {
    let row_differs = |y: usize| before[y * w..(y + 1) * w] != after[y * w..(y + 1) * w];
    let y0 = (0..h).find(|&y| row_differs(y))?;
    let y1 = (y0..h).rev().find(|&y| row_differs(y)).map_or(y0, |y| y) + 1;
    let mut x0 = w;
    let mut x1 = 0;
    for y in y0..y1 {
        let (b, a) = (&before[y * w..(y + 1) * w], &after[y * w..(y + 1) * w]);
        if let Some(first) = (0..w).find(|&x| b[x] != a[x]) {
            x0 = x0.min(first);
            let last = (first..w)
                .rev()
                .find(|&x| b[x] != a[x])
                .map_or(first, |x| x);
            x1 = x1.max(last + 1);
        }
    }
    Some([x0, y0, x1, y1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::rasterize;
    use crate::sim::{self, Action};
    use std::time::Instant;

    /// A CartPole rollout's render states, pushed about so frames differ.
    fn cartpole_states(n: usize) -> (Box<dyn Env>, Vec<Vec<f32>>) {
        let mut env = sim::make("cartpole").expect("cartpole is registered");
        env.reset(3);
        let mut states = Vec::with_capacity(n);
        for t in 0..n {
            states.push(env.render_state());
            env.step(&Action::Discrete((t / 7) % 2));
        }
        (env, states)
    }

    #[test]
    fn layouts_are_roughly_square_and_within_limits() {
        assert_eq!(filmstrip_layout(75, 320, 240).ok(), Some((8, 10)));
        assert_eq!(filmstrip_layout(1, 320, 240).ok(), Some((1, 1)));
        let (c, r) = filmstrip_layout(850, 320, 240).expect("850 frames fit");
        assert!(c * 320 <= MAX_FILMSTRIP_SIDE && r * 240 <= MAX_FILMSTRIP_SIDE && c * r >= 850);
        assert!(filmstrip_layout(2000, 320, 240).is_err());
        assert!(filmstrip_layout(0, 320, 240).is_err());
        assert!(filmstrip_layout(5, 9000, 10).is_err());
    }

    #[test]
    fn the_filmstrip_decodes_to_the_grid_and_holds_each_frame() {
        let (env, states) = cartpole_states(50);
        let (png, meta) = render_filmstrip(env.as_ref(), &states, 320, 240).expect("renders");
        assert_eq!(
            (meta.frames, meta.fps, meta.width, meta.height),
            (50, 50.0, 320, 240)
        );
        let image = image::load_from_memory_with_format(&png, image::ImageFormat::Png)
            .expect("decodes")
            .to_rgb8();
        assert_eq!(image.dimensions(), (meta.columns * 320, meta.rows * 240));
        // Slots after the last frame are blank background, whatever a reused buffer held.
        let background = image.get_pixel(0, 0);
        let last_slot = meta.columns * meta.rows - 1;
        assert!(last_slot >= meta.frames, "the layout has a spare slot");
        let (sx, sy) = (
            (last_slot % meta.columns) * 320,
            (last_slot / meta.columns) * 240,
        );
        for (x, y) in [(0, 0), (160, 120), (319, 239)] {
            assert_eq!(image.get_pixel(sx + x, sy + y), background);
        }
        for i in [0usize, 1, 37, 49] {
            let direct = rasterize(&env.scene(&states[i]), 320, 240, Some(i as u32));
            let (x0, y0) = (
                (i as u32 % meta.columns) * 320,
                (i as u32 / meta.columns) * 240,
            );
            let tile = image::imageops::crop_imm(&image, x0, y0, 320, 240).to_image();
            let differing = tile
                .as_raw()
                .chunks(3)
                .zip(direct.pixels.chunks(3))
                .filter(|(a, b)| a != b)
                .count();
            // Later frames share the clip's palette: once it has no room for more edge
            // blends, a few rim pixels are drawn hard instead of half-blended.
            let allowed = if i == 0 { 0 } else { 320 * 240 / 200 };
            assert!(
                differing <= allowed,
                "frame {i}: {differing} pixels differ from a direct rasterisation"
            );
        }
    }

    #[test]
    fn the_gif_loops_with_one_frame_per_state() {
        use image::AnimationDecoder;
        let (env, states) = cartpole_states(20);
        let bytes = render_gif(env.as_ref(), &states, 160, 120).expect("renders");
        let decoder =
            image::codecs::gif::GifDecoder::new(std::io::Cursor::new(&bytes)).expect("gif header");
        let frames = decoder
            .into_frames()
            .collect_frames()
            .expect("frames decode");
        assert_eq!(frames.len(), 20);
        let (num, den) = frames[3].delay().numer_denom_ms();
        assert_eq!(num / den, 20, "50 fps is 20 ms a frame");
        // The composited last frame matches a direct rasterisation.
        let direct = rasterize(&env.scene(&states[19]), 160, 120, Some(19));
        let last = frames[19].buffer();
        let rgb: Vec<u8> = last.pixels().flat_map(|p| [p[0], p[1], p[2]]).collect();
        // Frames share one palette, so a few edge pixels of later frames are drawn hard
        // instead of half-blended (as for the filmstrip): allow 0.5 % of pixels to differ.
        let differing = rgb
            .chunks(3)
            .zip(direct.pixels.chunks(3))
            .filter(|(a, b)| a != b)
            .count();
        assert!(
            differing * 200 <= rgb.len() / 3,
            "{differing} pixels differ"
        );
        // NETSCAPE2.0 loop extension.
        assert!(bytes.windows(11).any(|w| w == b"NETSCAPE2.0"));
    }

    #[test]
    fn nibble_packing_matches_the_pairwise_definition_for_any_width() {
        for width in [1usize, 2, 7, 8, 9, 14, 16, 22, 320, 323] {
            let rows = 3;
            let indices: Vec<u8> = (0..width * rows).map(|i| (i * 7 % 16) as u8).collect();
            let packed = pack_nibbles(&indices, width);
            let row_bytes = width.div_ceil(2);
            assert_eq!(packed.len(), row_bytes * rows, "width {width}");
            for r in 0..rows {
                for b in 0..row_bytes {
                    let hi = indices[r * width + 2 * b];
                    let lo = indices
                        .get(r * width + 2 * b + 1)
                        .copied()
                        .filter(|_| 2 * b + 1 < width);
                    let want = hi << 4 | lo.unwrap_or(0);
                    assert_eq!(
                        packed[r * row_bytes + b],
                        want,
                        "width {width} row {r} byte {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn empty_clips_are_refused() {
        let env = sim::make("cartpole").expect("cartpole is registered");
        assert!(render_filmstrip(env.as_ref(), &[], 320, 240).is_err());
        assert!(render_gif(env.as_ref(), &[], 320, 240).is_err());
    }

    /// `cargo test --lib render::clip::tests::measure -- --ignored --nocapture`
    #[test]
    #[ignore = "prints timings; run by hand"]
    fn measure_a_75_frame_cartpole_clip() {
        let (env, states) = cartpole_states(75);
        // Best of 20: the machine is shared, and the minimum is what the code costs.
        let runs = 20;
        let mut draw = f64::MAX;
        let mut total = f64::MAX;
        let mut bytes = 0;
        for _ in 0..runs {
            let start = Instant::now();
            let _ = draw_filmstrip(env.as_ref(), &states, 320, 240).expect("draws");
            draw = draw.min(start.elapsed().as_secs_f64());
            let start = Instant::now();
            let (png, _) = render_filmstrip(env.as_ref(), &states, 320, 240).expect("renders");
            total = total.min(start.elapsed().as_secs_f64());
            bytes = png.len();
        }
        let start = Instant::now();
        let gif = render_gif(env.as_ref(), &states, 320, 240).expect("renders");
        let gif_ms = start.elapsed().as_secs_f64() * 1e3;
        let image = draw_filmstrip(env.as_ref(), &states, 320, 240).expect("draws");
        let start = Instant::now();
        let _ = encode_indexed_png(&image, image.meta.columns * 320, image.meta.rows * 240)
            .expect("encodes");
        println!(
            "encode {:.2} ms ({} bytes of {:?} data)",
            start.elapsed().as_secs_f64() * 1e3,
            image.data.len(),
            image.depth
        );
        let palette = image.palette;
        println!(
            "75 frames 320x240: draw {:.2} ms ({:.3} ms/frame), filmstrip {:.2} ms, {} bytes, {} colours; gif {:.1} ms, {} bytes",
            draw * 1e3,
            draw * 1e3 / 75.0,
            total * 1e3,
            bytes,
            palette.len(),
            gif_ms,
            gif.len()
        );
        if let Ok(dir) = std::env::var("CLICKER_RENDER_SAMPLES") {
            let (png, meta) = render_filmstrip(env.as_ref(), &states, 320, 240).expect("renders");
            let _ = std::fs::write(format!("{dir}/filmstrip.png"), &png);
            let _ = std::fs::write(format!("{dir}/clip.gif"), &gif);
            let _ = std::fs::write(
                format!("{dir}/meta.json"),
                serde_json::to_vec(&meta).unwrap_or_default(),
            );
            let frame = rasterize(&env.scene(&[1.0, 0.3]), 320, 240, Some(37));
            let mut one = Vec::new();
            {
                let mut enc = png::Encoder::new(&mut one, 320, 240);
                enc.set_color(png::ColorType::Rgb);
                let mut w = enc.write_header().expect("header");
                w.write_image_data(&frame.pixels).expect("data");
            }
            let _ = std::fs::write(format!("{dir}/frame.png"), &one);
        }
    }
}
