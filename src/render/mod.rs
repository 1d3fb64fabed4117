//! Scene → frames (off-screen rasterisation) → clip files: filmstrip PNGs for the player, GIFs for download.

mod clip;
mod font;
mod raster;
mod store;

pub use clip::{filmstrip_layout, render_filmstrip, render_gif, ClipMeta, MAX_FILMSTRIP_SIDE};
pub use raster::{rasterize, RgbFrame};
pub use store::{clip_key, ClipStore, ClipStoreError, CLIP_KEY_LEN, RENDERER_VERSION};

/// Frame size that reads well on a phone and is scaled up by the browser elsewhere.
pub const DEFAULT_WIDTH: u32 = 320;
pub const DEFAULT_HEIGHT: u32 = 240;
