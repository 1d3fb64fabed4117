//! Clips uploaded by clients that run their own environment: format sniffing, bounded decoding, GIFs re-tiled as filmstrips for the player, videos kept as sent.

use super::clip::{filmstrip_layout, ClipMeta};
use image::codecs::gif::GifDecoder;
use image::{AnimationDecoder, ImageDecoder, RgbaImage};
use std::io::Cursor;

/// Largest frame side accepted from a client.
pub const MAX_UPLOAD_SIDE: u32 = 1024;
/// Most frames accepted in one uploaded clip.
pub const MAX_UPLOAD_FRAMES: u32 = 600;
/// Most decoded pixels (all frames together) a GIF may expand to: bounds the memory a
/// small, highly compressed file can claim.
const MAX_DECODED_PIXELS: u64 = 64 * 1024 * 1024;

/// The clip formats a client may upload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UploadFormat {
    Gif,
    Png,
    Mp4,
    WebM,
}

impl UploadFormat {
    /// Recognises a file by its first bytes (never by its name or declared type alone).
    pub fn sniff(bytes: &[u8]) -> Option<UploadFormat> {
        if bytes.starts_with(b"GIF87a") || bytes.starts_with(b"GIF89a") {
            Some(UploadFormat::Gif)
        } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(UploadFormat::Png)
        } else if bytes.len() >= 12 && &bytes[4..8] == b"ftyp" {
            Some(UploadFormat::Mp4)
        } else if bytes.starts_with(&[0x1A, 0x45, 0xDF, 0xA3]) {
            Some(UploadFormat::WebM)
        } else {
            None
        }
    }
}

/// What the client says about its clip: a PNG filmstrip's layout and rate, a video's frame
/// count, rate and size (a GIF says it all itself).
#[derive(Debug, Clone, Copy, Default)]
pub struct ClipHint {
    pub frames: Option<u32>,
    pub columns: Option<u32>,
    pub fps: Option<f32>,
    pub width: Option<u32>,
    pub height: Option<u32>,
}

/// An accepted clip: the file the player shows (a PNG filmstrip, or the video as sent), its
/// extension, its layout, and the original GIF if any.
pub struct AcceptedClip {
    pub file: Vec<u8>,
    /// "png", "webm" or "mp4": also the player's `format`.
    pub ext: &'static str,
    pub meta: ClipMeta,
    pub gif: Option<Vec<u8>>,
}

impl std::fmt::Debug for AcceptedClip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AcceptedClip")
            .field("bytes", &self.file.len())
            .field("ext", &self.ext)
            .field("meta", &self.meta)
            .field("gif_bytes", &self.gif.as_ref().map(Vec::len))
            .finish()
    }
}

/// Why an uploaded clip was refused; the message says what to change.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ClipRejected(pub String);

fn reject(message: impl Into<String>) -> ClipRejected {
    ClipRejected(message.into())
}

/// Checks and converts an uploaded clip.
pub fn accept_clip(bytes: &[u8], hint: ClipHint) -> Result<AcceptedClip, ClipRejected> {
    match UploadFormat::sniff(bytes) {
        Some(UploadFormat::Gif) => accept_gif(bytes, hint.fps),
        Some(UploadFormat::Png) => accept_filmstrip(bytes, hint),
        Some(UploadFormat::Mp4) => accept_video(bytes, "mp4", hint),
        Some(UploadFormat::WebM) => accept_video(bytes, "webm", hint),
        None => Err(reject(
            "the clip is not a GIF, PNG, MP4 or WebM file (checked by its first bytes)",
        )),
    }
}

/// A video is kept as sent and played by the browser, which steps it frame by frame by
/// time; Clicker does not decode it, so the client states its frames, rate and size.
fn accept_video(
    bytes: &[u8],
    ext: &'static str,
    hint: ClipHint,
) -> Result<AcceptedClip, ClipRejected> {
    let need = |what: &str| reject(format!("a {ext} clip needs \"{what}\" in the metadata"));
    let frames = hint.frames.ok_or_else(|| need("frames"))?;
    let fps = check_fps(hint.fps.ok_or_else(|| need("fps"))?)?;
    let width = hint.width.ok_or_else(|| need("width"))?;
    let height = hint.height.ok_or_else(|| need("height"))?;
    if frames == 0 || frames > MAX_UPLOAD_FRAMES {
        return Err(reject(format!(
            "frames must be 1-{MAX_UPLOAD_FRAMES}; got {frames}"
        )));
    }
    check_side(width, height)?;
    Ok(AcceptedClip {
        file: bytes.to_vec(),
        ext,
        meta: ClipMeta {
            frames,
            fps,
            steps_per_frame: 1,
            width,
            height,
            columns: 1,
            rows: 1,
        },
        gif: None,
    })
}

fn check_fps(fps: f32) -> Result<f32, ClipRejected> {
    if fps.is_finite() && (0.5..=120.0).contains(&fps) {
        Ok(fps)
    } else {
        Err(reject(format!("fps must be 0.5-120; got {fps}")))
    }
}

fn check_side(width: u32, height: u32) -> Result<(), ClipRejected> {
    if width == 0 || height == 0 || width > MAX_UPLOAD_SIDE || height > MAX_UPLOAD_SIDE {
        return Err(reject(format!(
            "frames must be 1-{MAX_UPLOAD_SIDE} pixels on each side; got {width}×{height}"
        )));
    }
    Ok(())
}

/// Most pixels of the filmstrip a GIF is re-tiled into (128 MiB of RGBA): 300 frames of
/// 320×240 fit, 600 of 240×180.
const MAX_GIF_STRIP_PIXELS: u64 = 32 * 1024 * 1024;

/// One GIF re-tiled at a time: each holds its filmstrip in memory while it is drawn.
static GIF_RETILING: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Decodes an animated GIF (frames composited as a browser shows them) and tiles its frames
/// into a filmstrip. The frame rate is the client's `fps`, else the GIF's first delay.
///
/// Two passes, so memory holds the filmstrip and a frame, never every frame besides: the
/// first counts the frames (refusing as soon as more are found than a filmstrip of that
/// size holds), the second draws each into its tile.
fn accept_gif(bytes: &[u8], fps: Option<f32>) -> Result<AcceptedClip, ClipRejected> {
    let _one_at_a_time = GIF_RETILING.lock().unwrap_or_else(|p| p.into_inner());
    let decoder = || {
        GifDecoder::new(Cursor::new(bytes))
            .map_err(|e| reject(format!("the GIF cannot be read: {e}")))
    };
    let (width, height) = decoder()?.dimensions();
    check_side(width, height)?;
    let per_frame = width as u64 * height as u64;
    let tiles = (super::clip::MAX_FILMSTRIP_SIDE / width) as u64
        * (super::clip::MAX_FILMSTRIP_SIDE / height) as u64;
    let most = (MAX_UPLOAD_FRAMES as u64)
        .min(MAX_GIF_STRIP_PIXELS / per_frame.max(1))
        .min(tiles) as u32;
    let mut count = 0u32;
    let mut first_delay_ms: Option<f32> = None;
    for frame in decoder()?.into_frames() {
        let frame = frame.map_err(|e| reject(format!("a GIF frame cannot be read: {e}")))?;
        if count >= most {
            return Err(reject(format!(
                "the GIF has more than {most} frames of {width}×{height}, the most a clip of \
                 that size may have"
            )));
        }
        if first_delay_ms.is_none() {
            let (num, den) = frame.delay().numer_denom_ms();
            first_delay_ms = Some(num as f32 / den.max(1) as f32);
        }
        count += 1;
    }
    if count == 0 {
        return Err(reject("the GIF has no frames"));
    }
    let fps = match fps {
        Some(fps) => check_fps(fps)?,
        // Browsers show delays under 20 ms as 100 ms; treat a missing delay the same way.
        None => match first_delay_ms {
            Some(ms) if ms >= 20.0 => check_fps(1000.0 / ms)?,
            _ => 10.0,
        },
    };
    let (columns, rows) = filmstrip_layout(count, width, height)
        .map_err(|e| reject(format!("the GIF does not fit a filmstrip: {e}")))?;
    let mut strip = RgbaImage::new(columns * width, rows * height);
    for (i, frame) in decoder()?.into_frames().take(count as usize).enumerate() {
        let frame = frame.map_err(|e| reject(format!("a GIF frame cannot be read: {e}")))?;
        let (x, y) = ((i as u32 % columns) * width, (i as u32 / columns) * height);
        image::imageops::replace(&mut strip, frame.buffer(), x as i64, y as i64);
    }
    let mut png = Vec::new();
    strip
        .write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| reject(format!("the filmstrip cannot be encoded: {e}")))?;
    Ok(AcceptedClip {
        file: png,
        ext: "png",
        meta: ClipMeta {
            frames: count,
            fps,
            steps_per_frame: 1,
            width,
            height,
            columns,
            rows,
        },
        gif: Some(bytes.to_vec()),
    })
}

/// Checks a PNG filmstrip against the client's layout: `frames` tiles in `columns`
/// columns, row-major, each frame the image's width / columns wide.
fn accept_filmstrip(bytes: &[u8], hint: ClipHint) -> Result<AcceptedClip, ClipRejected> {
    let frames = hint
        .frames
        .ok_or_else(|| reject("a PNG filmstrip needs \"frames\" in the metadata"))?;
    let columns = hint.columns.unwrap_or(frames);
    let fps = check_fps(
        hint.fps
            .ok_or_else(|| reject("a PNG filmstrip needs \"fps\" in the metadata"))?,
    )?;
    if frames == 0 || frames > MAX_UPLOAD_FRAMES {
        return Err(reject(format!(
            "frames must be 1-{MAX_UPLOAD_FRAMES}; got {frames}"
        )));
    }
    if columns == 0 || columns > frames {
        return Err(reject(format!(
            "columns must be 1-{frames} (the frame count); got {columns}"
        )));
    }
    let rows = frames.div_ceil(columns);
    let decoder = image::codecs::png::PngDecoder::new(Cursor::new(bytes))
        .map_err(|e| reject(format!("the PNG cannot be read: {e}")))?;
    let (w, h) = decoder.dimensions();
    if w % columns != 0 || h % rows != 0 {
        return Err(reject(format!(
            "a {w}×{h} image does not split into {columns} columns × {rows} rows of equal frames"
        )));
    }
    let (width, height) = (w / columns, h / rows);
    check_side(width, height)?;
    if w > super::clip::MAX_FILMSTRIP_SIDE || h > super::clip::MAX_FILMSTRIP_SIDE {
        return Err(reject(format!(
            "filmstrip sides must be at most {} pixels; got {w}×{h}",
            super::clip::MAX_FILMSTRIP_SIDE
        )));
    }
    // A few compressed bytes may claim a huge image: bound what decoding may allocate
    // (an 8192-pixel square of 16-bit RGBA would be 512 MiB) before allocating it.
    let decoded_bytes = decoder.total_bytes();
    if decoded_bytes > MAX_DECODED_PIXELS * 4 {
        return Err(reject(format!(
            "a {w}×{h} PNG decodes to {decoded_bytes} bytes; at most {} are accepted",
            MAX_DECODED_PIXELS * 4
        )));
    }
    // Decode once to be sure the whole file is a valid image, not only its header: a row at
    // a time, so a large filmstrip is checked without holding its pixels.
    drop(decoder);
    let damaged = |e: png::DecodingError| reject(format!("the PNG is damaged: {e}"));
    let mut rows_of = png::Decoder::new(Cursor::new(bytes))
        .read_info()
        .map_err(damaged)?;
    while rows_of.next_row().map_err(damaged)?.is_some() {}
    Ok(AcceptedClip {
        file: bytes.to_vec(),
        ext: "png",
        meta: ClipMeta {
            frames,
            fps,
            steps_per_frame: 1,
            width,
            height,
            columns,
            rows,
        },
        gif: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::codecs::gif::GifEncoder;
    use image::{Delay, Frame, Rgba};

    fn gif(frames: u32, width: u32, height: u32, delay_ms: u32) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut encoder = GifEncoder::new(&mut out);
            let frames = (0..frames).map(|i| {
                let image = RgbaImage::from_pixel(width, height, Rgba([(i * 40) as u8, 0, 0, 255]));
                Frame::from_parts(image, 0, 0, Delay::from_numer_denom_ms(delay_ms, 1))
            });
            encoder.encode_frames(frames).unwrap();
        }
        out
    }

    #[test]
    fn a_gif_becomes_a_filmstrip_with_its_frames_in_order() {
        let clip = accept_clip(&gif(5, 40, 30, 50), ClipHint::default()).unwrap();
        assert_eq!(clip.meta.frames, 5);
        assert_eq!((clip.meta.width, clip.meta.height), (40, 30));
        assert!((clip.meta.fps - 20.0).abs() < 1e-3, "{}", clip.meta.fps);
        let strip = image::load_from_memory(&clip.file).unwrap().to_rgba8();
        assert_eq!(strip.width(), clip.meta.columns * 40);
        for i in 0..5u32 {
            let (x, y) = (
                (i % clip.meta.columns) * 40 + 5,
                (i / clip.meta.columns) * 30 + 5,
            );
            let red = strip.get_pixel(x, y)[0] as i32;
            assert!((red - (i * 40) as i32).abs() <= 8, "frame {i}: red {red}");
        }
        assert!(clip.gif.is_some());
    }

    #[test]
    fn a_gif_with_more_frames_than_a_clip_may_have_is_refused() {
        let long = accept_clip(&gif(601, 4, 4, 50), ClipHint::default()).unwrap_err();
        assert!(long.0.contains("more than 600 frames"), "{}", long.0);
        // 1024² frames: 32 fit the filmstrip budget, the 33rd is refused while counting.
        let big = accept_clip(&gif(33, 1024, 1024, 50), ClipHint::default()).unwrap_err();
        assert!(
            big.0.contains("more than 32 frames of 1024×1024"),
            "{}",
            big.0
        );
        let fits = accept_clip(&gif(32, 1024, 1024, 50), ClipHint::default()).unwrap();
        assert_eq!(fits.meta.frames, 32);
    }

    #[test]
    fn a_filmstrip_must_match_its_layout() {
        let strip = RgbaImage::from_pixel(120, 60, Rgba([0, 0, 255, 255]));
        let mut png = Vec::new();
        strip
            .write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let hint = ClipHint {
            frames: Some(6),
            columns: Some(3),
            fps: Some(10.0),
            ..ClipHint::default()
        };
        let clip = accept_clip(&png, hint).unwrap();
        assert_eq!(
            (clip.meta.width, clip.meta.height, clip.meta.rows),
            (40, 30, 2)
        );
        let bad = ClipHint {
            columns: Some(7),
            ..hint
        };
        assert!(accept_clip(&png, bad).unwrap_err().0.contains("columns"));
        let odd = ClipHint {
            columns: Some(7),
            frames: Some(7),
            ..hint
        };
        assert!(accept_clip(&png, odd).unwrap_err().0.contains("split"));
        let no_fps = ClipHint { fps: None, ..hint };
        assert!(accept_clip(&png, no_fps).unwrap_err().0.contains("fps"));
    }

    #[test]
    fn videos_are_kept_as_sent_with_the_layout_the_client_states() {
        let mp4 = b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00";
        let missing = accept_clip(mp4, ClipHint::default()).unwrap_err().0;
        assert!(
            missing.contains("mp4") && missing.contains("frames"),
            "{missing}"
        );
        let hint = ClipHint {
            frames: Some(10),
            fps: Some(10.0),
            width: Some(64),
            height: Some(48),
            columns: None,
        };
        let clip = accept_clip(mp4, hint).unwrap();
        assert_eq!(
            (clip.ext, clip.meta.frames, clip.meta.width),
            ("mp4", 10, 64)
        );
        let webm = [0x1A, 0x45, 0xDF, 0xA3, 0x9F, 0x42, 0x86, 0x81];
        assert_eq!(accept_clip(&webm, hint).unwrap().ext, "webm");
        let huge = ClipHint {
            width: Some(5000),
            ..hint
        };
        assert!(accept_clip(&webm, huge).unwrap_err().0.contains("pixels"));
    }

    #[test]
    fn other_files_are_named_and_refused() {
        assert!(accept_clip(b"hello", ClipHint::default())
            .unwrap_err()
            .0
            .contains("not a GIF, PNG, MP4 or WebM"));
        let mut truncated = gif(3, 20, 20, 100);
        truncated.truncate(40);
        assert!(accept_clip(&truncated, ClipHint::default()).is_err());
        assert!(accept_clip(&gif(1, 2000, 10, 100), ClipHint::default())
            .unwrap_err()
            .0
            .contains("pixels"));
    }

    mod fuzz {
        use super::*;
        use proptest::prelude::*;

        fn png(width: u32, height: u32) -> Vec<u8> {
            let strip = RgbaImage::from_pixel(width, height, Rgba([0, 90, 200, 255]));
            let mut out = Vec::new();
            strip
                .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
                .unwrap();
            out
        }

        fn hint() -> impl Strategy<Value = ClipHint> {
            (
                prop::option::of(0u32..700),
                prop::option::of(0u32..700),
                prop::option::of(prop_oneof![any::<f32>(), 0.5f32..120.0]),
                prop::option::of(0u32..2000),
                prop::option::of(0u32..2000),
            )
                .prop_map(|(frames, columns, fps, width, height)| ClipHint {
                    frames,
                    columns,
                    fps,
                    width,
                    height,
                })
        }

        /// A damaged copy of `file`: bytes overwritten, then maybe cut short.
        fn mutated(file: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
            let len = file.len();
            (
                prop::collection::vec((0..len, any::<u8>()), 1..8),
                prop::option::of(0..len),
            )
                .prop_map(move |(edits, cut)| {
                    let mut bytes = file.clone();
                    for (at, byte) in edits {
                        bytes[at] = byte;
                    }
                    if let Some(cut) = cut {
                        bytes.truncate(cut);
                    }
                    bytes
                })
        }

        /// An accepted clip never exceeds the limits, and a refusal says why.
        fn check(result: Result<AcceptedClip, ClipRejected>) -> Result<(), TestCaseError> {
            match result {
                Ok(clip) => {
                    let m = clip.meta;
                    prop_assert!((1..=MAX_UPLOAD_FRAMES).contains(&m.frames), "{m:?}");
                    prop_assert!((1..=MAX_UPLOAD_SIDE).contains(&m.width), "{m:?}");
                    prop_assert!((1..=MAX_UPLOAD_SIDE).contains(&m.height), "{m:?}");
                    prop_assert!(m.fps.is_finite() && (0.5..=120.0).contains(&m.fps));
                    // A filmstrip holds every frame; a video's layout is 1 × 1 by convention.
                    if clip.ext == "png" {
                        prop_assert!(m.columns >= 1 && m.columns * m.rows >= m.frames, "{m:?}");
                    }
                }
                Err(e) => prop_assert!(!e.0.is_empty()),
            }
            Ok(())
        }

        proptest! {
            #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

            #[test]
            fn arbitrary_bytes_are_refused_or_within_the_limits(
                bytes in prop::collection::vec(any::<u8>(), 0..512), hint in hint()
            ) {
                check(accept_clip(&bytes, hint))?;
            }

            #[test]
            fn any_header_with_arbitrary_bytes_after_it_is_refused_or_within_the_limits(
                header in prop::sample::select(vec![
                    &b"GIF89a"[..], b"GIF87a", b"\x89PNG\r\n\x1a\n", b"\x00\x00\x00\x18ftyp",
                    &[0x1A, 0x45, 0xDF, 0xA3],
                ]),
                rest in prop::collection::vec(any::<u8>(), 0..256),
                hint in hint(),
            ) {
                let bytes: Vec<u8> = header.iter().chain(&rest).copied().collect();
                check(accept_clip(&bytes, hint))?;
            }

            #[test]
            fn damaged_gifs_are_refused_or_within_the_limits(bytes in mutated(gif(3, 16, 12, 40))) {
                check(accept_clip(&bytes, ClipHint::default()))?;
            }

            #[test]
            fn damaged_pngs_are_refused_or_within_the_limits(bytes in mutated(png(48, 12))) {
                let hint = ClipHint { frames: Some(4), columns: Some(4), fps: Some(10.0), ..ClipHint::default() };
                check(accept_clip(&bytes, hint))?;
            }
        }

        #[test]
        fn a_tiny_png_claiming_a_huge_image_is_refused_before_decoding() {
            // Header of an 8192 × 8192, 16-bit RGBA PNG, with its CRC, and an empty data chunk.
            let mut ihdr = b"IHDR".to_vec();
            ihdr.extend_from_slice(&8192u32.to_be_bytes());
            ihdr.extend_from_slice(&8192u32.to_be_bytes());
            ihdr.extend_from_slice(&[16, 6, 0, 0, 0]);
            let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
            bytes.extend_from_slice(&13u32.to_be_bytes());
            bytes.extend_from_slice(&ihdr);
            bytes.extend_from_slice(&crc32(&ihdr).to_be_bytes());
            // The decoder reads the header up to the first image-data chunk.
            bytes.extend_from_slice(&0u32.to_be_bytes());
            bytes.extend_from_slice(b"IDAT");
            bytes.extend_from_slice(&crc32(b"IDAT").to_be_bytes());
            let hint = ClipHint {
                frames: Some(64),
                columns: Some(8),
                fps: Some(10.0),
                ..ClipHint::default()
            };
            let refused = accept_clip(&bytes, hint).unwrap_err().0;
            assert!(refused.contains("decodes to"), "{refused}");
        }

        fn crc32(bytes: &[u8]) -> u32 {
            let mut crc = 0xFFFF_FFFFu32;
            for &b in bytes {
                crc ^= u32::from(b);
                for _ in 0..8 {
                    crc = if crc & 1 == 1 {
                        (crc >> 1) ^ 0xEDB8_8320
                    } else {
                        crc >> 1
                    };
                }
            }
            !crc
        }
    }
}
