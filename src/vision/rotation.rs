//! Exact turns of an image by multiples of 90° and of points with it, for the rotation
//! search: a learned descriptor survives a moderate rotation, not a half turn, so image 1 is
//! also matched turned by 90°, 180° and 270°, and the turn with the most geometrically
//! consistent matches wins.

use crate::image::Image;

/// A clockwise turn by `quarters` × 90°.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Turn {
    pub quarters: u8,
}

impl Turn {
    /// No turn, 90°, 180° and 270°, in the order the search tries them.
    pub const ALL: [Turn; 4] = [Turn { quarters: 0 }, Turn { quarters: 1 }, Turn { quarters: 2 }, Turn { quarters: 3 }];
    pub const NONE: Turn = Turn { quarters: 0 };

    pub fn degrees(self) -> u32 {
        90 * self.quarters as u32
    }

    /// The size (W, H) of a `width`×`height` image after the turn.
    pub fn size(self, (width, height): (usize, usize)) -> (usize, usize) {
        match self.quarters % 2 {
            0 => (width, height),
            _ => (height, width),
        }
    }

    /// Where the point `p` (pixels, (0, 0) the centre of the top-left pixel) of a
    /// `width`×`height` image lies in the turned image.
    pub fn point(self, [x, y]: [f32; 2], (width, height): (usize, usize)) -> [f32; 2] {
        let (w, h) = ((width - 1) as f32, (height - 1) as f32);
        match self.quarters % 4 {
            0 => [x, y],
            1 => [h - y, x],
            2 => [w - x, h - y],
            _ => [y, w - x],
        }
    }

    /// The image turned, every channel, pixel for pixel (no resampling).
    pub fn image(self, image: &Image) -> Image {
        let (w, h) = (image.width, image.height);
        let (tw, th) = self.size((w, h));
        let mut data = vec![0.0; image.data.len()];
        for (source, target) in image.data.chunks_exact(w * h).zip(data.chunks_exact_mut(tw * th)) {
            for y in 0..h {
                for x in 0..w {
                    let [tx, ty] = self.point([x as f32, y as f32], (w, h));
                    target[ty as usize * tw + tx as usize] = source[y * w + x];
                }
            }
        }
        Image { width: tw, height: th, channels: image.channels, data }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quarter_turn_moves_the_top_left_corner_to_the_top_right() {
        let image = Image::new(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let turned = Turn { quarters: 1 }.image(&image);
        assert_eq!((turned.width, turned.height), (2, 3));
        // 1 2 3      4 1
        // 4 5 6  ->  5 2
        //            6 3
        assert_eq!(turned.data, vec![4.0, 1.0, 5.0, 2.0, 6.0, 3.0]);
        assert_eq!(Turn { quarters: 2 }.image(&image).data, vec![6.0, 5.0, 4.0, 3.0, 2.0, 1.0]);
        assert_eq!(Turn { quarters: 3 }.image(&image).data, vec![3.0, 6.0, 2.0, 5.0, 1.0, 4.0]);
    }

    #[test]
    fn points_follow_the_pixels_and_four_quarters_are_no_turn() {
        let (w, h) = (7, 4);
        let image = Image::new(w, h, (0..w * h).map(|v| v as f32).collect()).unwrap();
        for turn in Turn::ALL {
            let turned = turn.image(&image);
            for (x, y) in [(0, 0), (6, 0), (3, 2), (6, 3)] {
                let [tx, ty] = turn.point([x as f32, y as f32], (w, h));
                assert_eq!(turned.data[ty as usize * turned.width + tx as usize], image.data[y * w + x], "{turn:?}");
            }
            let mut again = image.clone();
            for _ in 0..4 {
                again = turn.image(&again);
            }
            assert_eq!(again, image, "{turn:?} four times");
        }
        // Sub-pixel points turn with the grid: the centre of the image stays put.
        let centre = [(w - 1) as f32 / 2.0, (h - 1) as f32 / 2.0];
        let [cx, cy] = Turn { quarters: 1 }.point(centre, (w, h));
        assert_eq!([cx, cy], [(h - 1) as f32 / 2.0, (w - 1) as f32 / 2.0]);
    }
}
