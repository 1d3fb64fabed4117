//! Scenes: the resolution-free shapes an environment asks the renderer to draw for one frame.

/// An sRGB colour.
pub type Color = [u8; 3];

/// The world rectangle the camera shows, in metres; y points up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub x_min: f32,
    pub x_max: f32,
    pub y_min: f32,
    pub y_max: f32,
}

/// One filled shape in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// A rectangle centred at `center`, rotated by `angle` radians (counter-clockwise).
    Rect {
        center: [f32; 2],
        half_extents: [f32; 2],
        angle: f32,
        color: Color,
    },
    Circle {
        center: [f32; 2],
        radius: f32,
        color: Color,
    },
    /// A straight stroke of the given width in metres.
    Line {
        from: [f32; 2],
        to: [f32; 2],
        width: f32,
        color: Color,
    },
}

/// Everything drawn in one frame, back to front.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub view: View,
    pub background: Color,
    pub shapes: Vec<Shape>,
}
