//! Renders an example pair: an image and its view through a known homography, with the
//! homography as text (the format of Oxford's H1toKp files).
//!
//!     cargo run --example make_pair                       # examples/pair/: a procedural texture
//!     cargo run --example make_pair -- PHOTO OUT_DIR      # a photograph, turned, zoomed and relit
//!
//! The second form makes the pair of the README's picture (docs/images/make-matches.sh).

use std::path::Path;

use man::geometry::homography::Homography;
use man::image::Image;
use man::vision::load::load_gray;
use man::vision::synthetic::{texture, warp};

fn save(image: &Image, path: &Path) {
    let data = image.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let buffer = image::GrayImage::from_raw(image.width as u32, image.height as u32, data).expect("sized");
    buffer.save(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

fn write_pair(dir: &Path, source: &Image, h: &Homography, relight: impl Fn(f32) -> f32) {
    std::fs::create_dir_all(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    save(source, &dir.join("a.png"));
    let mut view = warp(source, h, source.width, source.height);
    view.data.iter_mut().for_each(|v| *v = relight(*v));
    save(&view, &dir.join("b.png"));
    let rows: Vec<String> = h.0.iter().map(|r| r.map(|v| format!("{v:e}")).join(" ")).collect();
    std::fs::write(dir.join("H.txt"), rows.join("\n") + "\n").expect("H.txt is writable");
    println!("wrote {}", dir.display());
}

/// A turn by `degrees` and a zoom by `zoom` about the centre of a `w`×`h` image, with a little
/// perspective.
fn turn_and_zoom(w: f64, h: f64, degrees: f64, zoom: f64) -> Homography {
    let (s, c) = degrees.to_radians().sin_cos();
    let (cx, cy) = (w / 2.0, h / 2.0);
    let (a, b) = (zoom * c, zoom * s);
    Homography([[a, -b, cx - a * cx + b * cy], [b, a, cy - b * cx - a * cy], [1e-4, -6e-5, 1.0]])
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.as_slice() {
        [] => {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/pair");
            let h = Homography([[0.97, 0.12, -20.0], [-0.10, 0.95, 30.0], [1.5e-4, -8e-5, 1.0]]);
            write_pair(&dir, &texture(480, 360, 2026), &h, |v| v);
        }
        [photo, dir] => {
            let source = load_gray(Path::new(photo)).unwrap_or_else(|e| panic!("{photo}: {e}"));
            let h = turn_and_zoom(source.width as f64, source.height as f64, 25.0, 0.8);
            write_pair(Path::new(dir), &source, &h, |v| 0.9 * v.powf(1.3) + 0.05);
        }
        _ => panic!("usage: make_pair [PHOTO OUT_DIR]"),
    }
}
