//! Scene → frames (off-screen rasterisation) → clip files: filmstrip PNGs for the player, GIFs for download.

mod clip;
mod font;
mod raster;
mod store;
mod upload;

pub use clip::{
    filmstrip_layout, gif_meta, render_filmstrip, render_gif, ClipMeta, MAX_FILMSTRIP_SIDE,
};
pub use raster::{rasterize, RgbFrame};
pub use store::{
    clip_key, log_uncached_clip, ClipStore, ClipStoreError, StoredClip, CLIP_KEY_LEN,
    RENDERER_VERSION,
};
pub use upload::{accept_clip, AcceptedClip, ClipHint, ClipRejected, UploadFormat};

/// Frame size that reads well on a phone and is scaled up by the browser elsewhere.
pub const DEFAULT_WIDTH: u32 = 320;
pub const DEFAULT_HEIGHT: u32 = 240;

/// Frame size for a scene `width` pixels wide, its height following the camera's aspect
/// (even, between a quarter and the whole of the width), so a wide scene such as CartPole's
/// track is not letterboxed into a thin strip.
pub fn frame_size(view: &crate::sim::View, width: u32) -> (u32, u32) {
    let (w, h) = (view.x_max - view.x_min, view.y_max - view.y_min);
    let ratio = if w > 0.0 && h > 0.0 { h / w } else { 0.75 };
    let height = ((width as f32 * ratio / 2.0).round() as u32 * 2).clamp(width / 4, width);
    (width, height)
}

#[cfg(test)]
mod frame_size_tests {
    use super::*;
    use crate::sim::View;

    #[test]
    fn frame_height_follows_the_camera() {
        let wide = View {
            x_min: -2.0,
            x_max: 2.0,
            y_min: -1.0,
            y_max: 1.0,
        };
        assert_eq!(frame_size(&wide, 320), (320, 160));
        let square = View {
            x_min: 0.0,
            x_max: 1.0,
            y_min: 0.0,
            y_max: 1.0,
        };
        assert_eq!(frame_size(&square, 320), (320, 320));
    }
}
