//! What a wire frame costs to decode to the servo encoder's input, per path
//! and encoding, on the real sample's frames: medians in µs over every
//! frame of a track, one thread.
//!
//! `cargo run --release -p phytac-image --example decode_cost [-- DIR]`
//! (DIR: a track's `difference` folder; default the sample's Tool/Screw1/1/L,
//! through `PHYTAC_SAMPLE_DIR`).

use std::time::Instant;

use phytac_image::RgbImage;

const TARGET: (u32, u32) = (32, 56);

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time(frames: &[Vec<u8>], rounds: usize, f: impl Fn(&[u8]) -> RgbImage) -> f64 {
    let mut t = Vec::new();
    for _ in 0..rounds {
        for bytes in frames {
            let t0 = Instant::now();
            let img = f(bytes);
            t.push(t0.elapsed().as_secs_f64() * 1e6);
            assert_eq!((img.width, img.height), TARGET);
        }
    }
    median(t)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .nth(1)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            let sample = std::env::var("PHYTAC_SAMPLE_DIR").unwrap_or_else(|_| {
                concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../../shared/data/phy-tac-sample"
                )
                .into()
            });
            std::path::Path::new(&sample).join("Tool/Screw1/1/L/difference")
        });
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .map_err(|e| {
            format!(
                "{}: {e} (set PHYTAC_SAMPLE_DIR or pass a folder)",
                dir.display()
            )
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    files.sort();
    let images: Vec<RgbImage> = files
        .iter()
        .map(|p| RgbImage::from_png(&std::fs::read(p)?, 1 << 24).map_err(Into::into))
        .collect::<Result<_, Box<dyn std::error::Error>>>()?;
    let (w, h) = (images[0].width, images[0].height);
    let fast_png: Vec<Vec<u8>> = images
        .iter()
        .map(|i| i.to_png())
        .collect::<Result<_, _>>()?;
    let jpeg: Vec<Vec<u8>> = images
        .iter()
        .map(|i| {
            let mut out = Vec::new();
            jpeg_encoder::Encoder::new(&mut out, 90)
                .encode(
                    &i.data,
                    i.width as u16,
                    i.height as u16,
                    jpeg_encoder::ColorType::Rgb,
                )
                .map(|()| out)
        })
        .collect::<Result<_, _>>()?;
    let originals: Vec<Vec<u8>> = files.iter().map(std::fs::read).collect::<Result<_, _>>()?;
    let raw: Vec<Vec<u8>> = images.iter().map(|i| i.data.clone()).collect();
    let mean = |v: &[Vec<u8>]| v.iter().map(Vec::len).sum::<usize>() / v.len() / 1024;
    println!(
        "{} frames of {w}×{h} from {}, to {}×{}; median µs a frame, one thread",
        images.len(),
        dir.display(),
        TARGET.0,
        TARGET.1
    );
    let rounds = 3;
    if std::env::var_os("DECODE_COST_ONLY_ROWS").is_some() {
        let t = time(&originals, 20, |b| {
            RgbImage::decode_for(b, 1 << 24, TARGET.0, TARGET.1).expect("png")
        });
        println!("rows only: {t:.0}");
        return Ok(());
    }
    let (tw, th) = TARGET;
    let cap = 1 << 24;
    for (name, frames) in [
        ("PNG as recorded", &originals),
        ("PNG, fast deflate (phytac's to_png)", &fast_png),
    ] {
        let whole = time(frames, rounds, |b| {
            RgbImage::decode(b, cap)
                .and_then(|i| i.resize(tw, th))
                .expect("png")
        });
        let rows = time(frames, rounds, |b| {
            RgbImage::decode_for(b, cap, tw, th)
                .and_then(|i| i.resize(tw, th))
                .expect("png")
        });
        println!(
            "{name}, {} kB: whole decode + resize {whole:.0}, decode_for {rows:.0} (×{:.2})",
            mean(frames),
            whole / rows
        );
    }
    let whole = time(&jpeg, rounds, |b| {
        RgbImage::decode(b, cap)
            .and_then(|i| i.resize(tw, th))
            .expect("jpeg")
    });
    let scaled = time(&jpeg, rounds, |b| {
        RgbImage::decode_for(b, cap, tw, th)
            .and_then(|i| i.resize(tw, th))
            .expect("jpeg")
    });
    // The general decoder's scaled inverse DCT at 1/8, what decode_for
    // did before its DC-only path.
    let general = time(&jpeg, rounds, |b| {
        let mut dec = jpeg_decoder::Decoder::new(std::io::Cursor::new(b));
        dec.read_info().expect("header");
        let (sw, sh) = dec
            .scale((w as u16).div_ceil(8), (h as u16).div_ceil(8))
            .expect("scale");
        let pixels = dec.decode().expect("jpeg");
        RgbImage::new(u32::from(sw), u32::from(sh), pixels)
            .and_then(|i| i.resize(tw, th))
            .expect("jpeg")
    });
    println!(
        "JPEG q90, {} kB: whole decode + resize {whole:.0}, general decoder at 1/8 + resize {general:.0}, decode_for (DC only) {scaled:.0} (×{:.2} against whole, ×{:.2} against the general 1/8)",
        mean(&jpeg),
        whole / scaled,
        general / scaled
    );
    let resize = time(&raw, rounds, |b| {
        RgbImage::new(w, h, b.to_vec())
            .and_then(|i| i.resize(tw, th))
            .expect("raw")
    });
    let rows = time(&raw, rounds, |b| {
        RgbImage::new(w, h, b.to_vec())
            .and_then(|i| i.resize_by_rows(tw, th))
            .expect("raw")
    });
    println!(
        "raw RGB8, {} kB: copy + resize {resize:.0}, copy + resize_by_rows {rows:.0} (×{:.2})",
        mean(&raw),
        resize / rows
    );
    Ok(())
}
