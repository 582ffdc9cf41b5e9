//! Prints E_p's latent, in physical units, and D to the first file, for
//! tactile PNGs: `cargo run --release -p phytac-models --example ep_trace --
//! WEIGHTS_DIR GOAL.png FRAME.png...`. A debugging aid for the servo.

use candle_core::Device;
use phytac_models::control::ControlModel;
use phytac_train::tensors::load_resized;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (dir, files) = args
        .split_first()
        .ok_or_else(|| anyhow::anyhow!("usage: ep_trace WEIGHTS_DIR GOAL.png FRAME.png..."))?;
    let model = ControlModel::load(std::path::Path::new(dir), &Device::Cpu)?;
    let (w, h) = (
        model.config.image_width as u32,
        model.config.image_height as u32,
    );
    let mut goal = None;
    for f in files {
        let img = load_resized(std::path::Path::new(f), w, h)?;
        let z = model.encode(&[&img])?.remove(0);
        let g = goal.get_or_insert_with(|| z.clone()).clone();
        let e = model.error(&z, &g);
        let phys = model.physical(&z);
        println!(
            "{f}: F̂ {:.3} N, √area {:.3} mm, peak gel indentation {:.3} mm; e = [{:.3}, {:.3}, {:.3}], D = {:.3}",
            model.force_n(&z),
            phys[1],
            phys[2],
            e[0],
            e[1],
            e[2],
            e.norm()
        );
    }
    Ok(())
}
