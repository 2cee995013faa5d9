//! The down-facing camera's image of a reading, drawn as an RGB array (`render_mode =
//! "rgb_array"`): the ground, the three UGVs where they appear, the circle the group should
//! fill (ideal radius, yellow) and the one it fills (actual radius, white) about the UGVs'
//! centre, and the UAV's centre as a cyan cross. A lost step is framed in red.

use abs_core::sim::CameraReading;

/// The most pixels an image may have (a 4096 × 4096 camera).
pub const MAX_PIXELS: usize = 4096 * 4096;

const GROUND: [u8; 3] = [58, 74, 52];
const UGV_COLOURS: [[u8; 3]; 3] = [[220, 60, 50], [60, 160, 230], [240, 170, 40]];
const IDEAL: [u8; 3] = [250, 230, 80];
const ACTUAL: [u8; 3] = [245, 245, 245];
const CENTRE: [u8; 3] = [80, 230, 230];
const LOST: [u8; 3] = [230, 30, 30];

/// An image `width × height` pixels, row-major RGB.
pub struct Image {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl Image {
    fn new(width: usize, height: usize) -> Image {
        let mut pixels = vec![0; width * height * 3];
        for pixel in pixels.chunks_exact_mut(3) {
            pixel.copy_from_slice(&GROUND);
        }
        Image { width, height, pixels }
    }

    fn put(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return;
        }
        let at = (y as usize * self.width + x as usize) * 3;
        self.pixels[at..at + 3].copy_from_slice(&colour);
    }

    fn disc(&mut self, centre: [f64; 2], radius: f64, colour: [u8; 3]) {
        if !(centre[0].is_finite() && centre[1].is_finite()) {
            return;
        }
        let r = radius.ceil() as i64;
        let (cx, cy) = (centre[0].round() as i64, centre[1].round() as i64);
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f64) <= radius * radius {
                    self.put(cx + dx, cy + dy, colour);
                }
            }
        }
    }

    fn circle(&mut self, centre: [f64; 2], radius: f64, colour: [u8; 3]) {
        let limit = (self.width + self.height) as f64;
        if !(centre[0].is_finite() && centre[1].is_finite() && radius.is_finite())
            || radius <= 0.0
            || radius > limit
        {
            return;
        }
        let points = (radius * 8.0).ceil().max(16.0) as usize;
        for k in 0..points {
            let angle = k as f64 / points as f64 * std::f64::consts::TAU;
            let x = centre[0] + radius * angle.cos();
            let y = centre[1] + radius * angle.sin();
            self.put(x.round() as i64, y.round() as i64, colour);
        }
    }

    fn cross(&mut self, centre: [f64; 2], arm: i64, colour: [u8; 3]) {
        if !(centre[0].is_finite() && centre[1].is_finite()) {
            return;
        }
        let (x, y) = (centre[0].round() as i64, centre[1].round() as i64);
        for d in -arm..=arm {
            self.put(x + d, y, colour);
            self.put(x, y + d, colour);
        }
    }

    fn frame(&mut self, thickness: i64, colour: [u8; 3]) {
        let (w, h) = (self.width as i64, self.height as i64);
        for t in 0..thickness {
            for x in 0..w {
                self.put(x, t, colour);
                self.put(x, h - 1 - t, colour);
            }
            for y in 0..h {
                self.put(t, y, colour);
                self.put(w - 1 - t, y, colour);
            }
        }
    }

    /// The image's size and its pixels.
    pub fn into_parts(self) -> (usize, usize, Vec<u8>) {
        (self.width, self.height, self.pixels)
    }
}

/// Draw `reading` on a camera of `width × height` pixels.
pub fn draw(reading: &CameraReading, width: f64, height: f64, lost: bool) -> Result<Image, String> {
    let (w, h) = (width.round() as usize, height.round() as usize);
    if w == 0 || h == 0 || w.saturating_mul(h) > MAX_PIXELS {
        return Err(format!(
            "render: a {w} × {h} camera is more than the {MAX_PIXELS} pixels an image may have"
        ));
    }
    let mut image = Image::new(w, h);
    let scale = (h as f64 / 360.0).max(0.5);
    let centre = [reading.truth.ugv_x, reading.truth.ugv_y];
    image.circle(centre, reading.ra_i, IDEAL);
    image.circle(centre, reading.truth.ra_a, ACTUAL);
    for (pixel, colour) in reading.ugv_pixels.iter().zip(UGV_COLOURS) {
        image.disc(*pixel, 5.0 * scale, colour);
    }
    image.cross([reading.cx, reading.cy], (8.0 * scale) as i64, CENTRE);
    if lost {
        image.frame((3.0 * scale) as i64, LOST);
    }
    Ok(image)
}
