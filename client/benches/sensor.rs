//! Simulating and rendering one tactile frame (force balance of both pads,
//! gel indentation, spreading, shading, noise) at the native 400 × 700 and
//! at the data-set default 100 × 175, on one core.
//!
//! Run: `cargo bench -p phytac-client --bench sensor`.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use phytac_client::sim::{
    objects::library,
    sensor::{render, SensorNoise, SensorParams},
    trial::Scene,
};

fn bench(c: &mut Criterion) {
    let spec = library()
        .into_iter()
        .find(|o| o.name == "Apple")
        .expect("Apple");
    let scene = Scene::new(spec).expect("scene");
    let mut group = c.benchmark_group("sim_frame");
    for (name, sensor) in [
        ("400x700", SensorParams::native()),
        ("100x175", SensorParams::default()),
    ] {
        let grasp = scene
            .open_grasp(scene.spec.center_of_mass, Vector3::x(), -Vector3::z())
            .expect("grasp");
        let contact = scene.contact(&grasp, &sensor);
        // Mid-squeeze: about 2 N per pad.
        let closure = contact.closure_for_force(2.0);
        let mut noise = SensorNoise::new(&sensor, 1);
        group.bench_function(name, |b| {
            b.iter(|| {
                let bal = contact.balance(closure);
                render(
                    &sensor,
                    &contact.left.gel_indentation(bal.delta_left),
                    &mut noise,
                )
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
