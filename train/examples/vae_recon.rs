//! Reconstructs test images through a VAE checkpoint's EMA weights and
//! prints MAE/RMSE/PSNR/SSIM of the reconstruction, writing a grid of
//! (image, reconstruction) pairs: the ceiling of any goal prediction.
//!
//! `cargo run --release -p phytac-models --example vae_recon -- DATA CKPT/vae/ema.safetensors OUT.png`

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use phytac_dataset::Dataset;
use phytac_models::pixels::tensor_to_rgb_batch;
use phytac_models::vae::{Vae, VaeConfig};
use phytac_train::metrics::{image_metrics, PlanarImage};
use phytac_train::tensors::TensorSet;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() == 4,
        "usage: vae_recon DATA EMA.safetensors OUT.png"
    );
    let ds = Dataset::open(std::path::Path::new(&args[1]))?;
    let (_, test) = ds.split_by_grasp(0.2, 1);
    let set = TensorSet::load(&ds, &test[..test.len().min(12)], 32, 56)?;
    let tensors = candle_core::safetensors::load(&args[2], &Device::Cpu)?;
    let vae = Vae::new(
        VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
        VaeConfig::default(),
    )?;
    let frames: Vec<usize> = (0..set.images.len())
        .filter(|&i| !set.is_depth[i])
        .collect();
    let idx: Vec<usize> = frames
        .iter()
        .copied()
        .step_by((frames.len() / 64).max(1))
        .take(64)
        .collect();
    let x = set.batch(&idx, &Device::Cpu)?;
    let rec = tensor_to_rgb_batch(&vae.decode(&vae.encode(&x)?)?)?;
    let mut sums = [0.0f64; 4];
    let mut rows = Vec::new();
    for (k, (&i, r)) in idx.iter().zip(&rec).enumerate() {
        let a = PlanarImage::from_rgb8(32, 56, &set.images[i]);
        let b = PlanarImage::from_rgb8(32, 56, &r.data);
        let m = image_metrics(&b, &a);
        for (s, v) in sums.iter_mut().zip([m.mae, m.rmse, m.psnr, m.ssim]) {
            *s += v;
        }
        if k % 8 == 0 {
            let img = phytac_image::RgbImage::new(32, 56, set.images[i].clone())?;
            rows.push((String::new(), [img.clone(), r.clone(), img]));
        }
    }
    let n = idx.len() as f64;
    println!(
        "{} images: MAE {:.4} RMSE {:.4} PSNR {:.2} SSIM {:.4}",
        idx.len(),
        sums[0] / n,
        sums[1] / n,
        sums[2] / n,
        sums[3] / n
    );
    if let Some(g) = phytac_train::eval::grid_image(&rows, 4) {
        std::fs::write(&args[3], g.to_png()?)?;
    }
    Ok(())
}
