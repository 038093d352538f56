//! Puts PNG images side by side (same height; 8 px white gaps) into one PNG, for figures:
//! `cargo run --release --example panel -- OUT.png A.png B.png ...`.

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: panel OUT.png A.png [B.png ...]");
        std::process::exit(2);
    }
    let imgs: Vec<image::RgbImage> = args[1..]
        .iter()
        .map(|p| {
            image::open(p)
                .unwrap_or_else(|e| {
                    eprintln!("{p}: {e}");
                    std::process::exit(1)
                })
                .to_rgb8()
        })
        .collect();
    let h = imgs.iter().map(|i| i.height()).max().unwrap_or(1);
    let gap = 8;
    let w = imgs.iter().map(|i| i.width()).sum::<u32>() + gap * (imgs.len() as u32 - 1);
    let mut out = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let mut x = 0;
    for i in &imgs {
        image::imageops::replace(&mut out, i, x as i64, 0);
        x += i.width() + gap;
    }
    out.save(&args[0]).unwrap_or_else(|e| {
        eprintln!("{}: {e}", args[0]);
        std::process::exit(1)
    });
}
