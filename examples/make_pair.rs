//! Renders the example pair in `examples/pair/`: a procedural texture and its view through a
//! known homography, with the homography as text (the format of Oxford's H1toKp files).
//!
//!     cargo run --example make_pair

use std::path::Path;

use man::geometry::homography::Homography;
use man::image::Image;
use man::vision::synthetic::{texture, warp};

fn save(image: &Image, path: &Path) {
    let data = image.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let buffer = image::GrayImage::from_raw(image.width as u32, image.height as u32, data).expect("sized");
    buffer.save(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

fn main() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/pair");
    std::fs::create_dir_all(&dir).expect("examples/pair is writable");
    let h = Homography([[0.97, 0.12, -20.0], [-0.10, 0.95, 30.0], [1.5e-4, -8e-5, 1.0]]);
    let source = texture(480, 360, 2026);
    save(&source, &dir.join("a.png"));
    save(&warp(&source, &h, 480, 360), &dir.join("b.png"));
    let rows: Vec<String> = h.0.iter().map(|r| r.map(|v| format!("{v:e}")).join(" ")).collect();
    std::fs::write(dir.join("H.txt"), rows.join("\n") + "\n").expect("H.txt is writable");
    println!("wrote {}", dir.display());
}
