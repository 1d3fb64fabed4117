//! Scene → frames (off-screen rasterisation) → clip files: filmstrip PNGs for the player, GIFs for download.
