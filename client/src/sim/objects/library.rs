//! The built-in library of 34 objects in four categories, as named data:
//! each object's mass, material, friction, stiffness, damage force, centre
//! of mass, base shape and surface relief. Where the values come from is
//! in the doc of [`super`].

use nalgebra::Point3;

use super::{Category, Geometry, ObjectSpec, Relief, Shape};

/// Relief of citrus peel: dense shallow pits.
const PEEL: Relief = Relief::Dimples {
    spacing: 1.6,
    radius: 0.55,
    depth: 0.12,
};

/// Relief of a strawberry's seeds: sparse deeper pits.
const SEEDS: Relief = Relief::Dimples {
    spacing: 3.5,
    radius: 0.8,
    depth: 0.35,
};

/// Relief of fine skin (apple, tomato): faint crumb.
const FINE_SKIN: Relief = Relief::Crumb {
    scale: 2.0,
    amplitude: 0.04,
};

/// One object of the built-in library, as named data: what [`ObjectSpec`]
/// holds for a procedural object.
struct Entry {
    name: &'static str,
    category: Category,
    /// g.
    mass_g: f64,
    /// The material label (texture.txt).
    material: &'static str,
    /// Nominal friction against the gel.
    friction: f64,
    /// Contact stiffness, N/mm³.
    stiffness: f64,
    /// Damage force, N.
    damage_force: f64,
    /// Centre of mass in the mesh frame, mm.
    center_of_mass: [f64; 3],
    shape: Shape,
    relief: Relief,
}

impl Entry {
    fn spec(&self) -> ObjectSpec {
        let [x, y, z] = self.center_of_mass;
        ObjectSpec {
            name: self.name.into(),
            category: self.category,
            mass_g: self.mass_g,
            material: self.material.into(),
            friction: self.friction,
            stiffness: self.stiffness,
            damage_force: self.damage_force,
            center_of_mass: Point3::new(x, y, z),
            geometry: Geometry::Procedural {
                shape: self.shape,
                relief: self.relief,
            },
        }
    }
}

/// The built-in library: 34 objects in four categories, their masses,
/// materials, friction, stiffness and damage forces.
const LIBRARY: [Entry; 34] = {
    use Category::*;
    use Relief::*;
    [
        // Fruit
        Entry {
            name: "Strawberry",
            category: Fruit,
            mass_g: 20.0,
            material: "seeded_skin",
            friction: 0.7,
            stiffness: 0.05,
            damage_force: 6.0,
            center_of_mass: [0.0, 0.0, 3.0],
            shape: Shape {
                axes: [14.0, 14.0, 17.0],
                e1: 0.9,
                e2: 1.0,
                taper: -0.45,
            },
            relief: SEEDS,
        },
        Entry {
            name: "Apple",
            category: Fruit,
            mass_g: 150.0,
            material: "waxy_skin",
            friction: 0.45,
            stiffness: 0.8,
            damage_force: 60.0,
            center_of_mass: [0.0, 0.0, -1.0],
            shape: Shape {
                axes: [38.0, 38.0, 34.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: FINE_SKIN,
        },
        Entry {
            name: "Orange",
            category: Fruit,
            mass_g: 130.0,
            material: "citrus_peel",
            friction: 0.7,
            stiffness: 0.3,
            damage_force: 40.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [37.0, 37.0, 35.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: PEEL,
        },
        Entry {
            name: "Lemon",
            category: Fruit,
            mass_g: 100.0,
            material: "citrus_peel",
            friction: 0.65,
            stiffness: 0.4,
            damage_force: 40.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [28.0, 28.0, 38.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: PEEL,
        },
        Entry {
            name: "Peach",
            category: Fruit,
            mass_g: 150.0,
            material: "fuzzy_skin",
            friction: 0.85,
            stiffness: 0.1,
            damage_force: 12.0,
            center_of_mass: [0.0, 0.0, -1.0],
            shape: Shape {
                axes: [36.0, 36.0, 35.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 1.0,
                amplitude: 0.05,
            },
        },
        Entry {
            name: "Plum",
            category: Fruit,
            mass_g: 60.0,
            material: "waxy_skin",
            friction: 0.45,
            stiffness: 0.2,
            damage_force: 15.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [24.0, 24.0, 27.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: FINE_SKIN,
        },
        Entry {
            name: "Kiwi",
            category: Fruit,
            mass_g: 75.0,
            material: "hairy_skin",
            friction: 0.9,
            stiffness: 0.15,
            damage_force: 15.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [25.0, 23.0, 33.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 1.2,
                amplitude: 0.08,
            },
        },
        Entry {
            name: "Pear",
            category: Fruit,
            mass_g: 170.0,
            material: "waxy_skin",
            friction: 0.5,
            stiffness: 0.5,
            damage_force: 35.0,
            center_of_mass: [0.0, 0.0, -8.0],
            shape: Shape {
                axes: [34.0, 34.0, 48.0],
                e1: 1.0,
                e2: 1.0,
                taper: -0.4,
            },
            relief: FINE_SKIN,
        },
        Entry {
            name: "Apricot",
            category: Fruit,
            mass_g: 40.0,
            material: "fuzzy_skin",
            friction: 0.8,
            stiffness: 0.15,
            damage_force: 10.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [21.0, 21.0, 22.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 1.0,
                amplitude: 0.04,
            },
        },
        // Food
        Entry {
            name: "BreadRoll",
            category: Food,
            mass_g: 60.0,
            material: "bread_crust",
            friction: 0.8,
            stiffness: 0.02,
            damage_force: 4.0,
            center_of_mass: [0.0, 0.0, -2.0],
            shape: Shape {
                axes: [45.0, 35.0, 25.0],
                e1: 0.7,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 3.0,
                amplitude: 0.35,
            },
        },
        Entry {
            name: "Croissant",
            category: Food,
            mass_g: 50.0,
            material: "pastry",
            friction: 0.75,
            stiffness: 0.03,
            damage_force: 3.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [60.0, 22.0, 18.0],
                e1: 0.8,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Wrinkles {
                spacing: 4.0,
                amplitude: 0.4,
            },
        },
        Entry {
            name: "Egg",
            category: Food,
            mass_g: 60.0,
            material: "eggshell",
            friction: 0.4,
            stiffness: 5.0,
            damage_force: 25.0,
            center_of_mass: [0.0, 0.0, -2.0],
            shape: Shape {
                axes: [22.0, 22.0, 29.0],
                e1: 1.0,
                e2: 1.0,
                taper: -0.12,
            },
            relief: Crumb {
                scale: 0.6,
                amplitude: 0.01,
            },
        },
        Entry {
            name: "Muffin",
            category: Food,
            mass_g: 80.0,
            material: "cake",
            friction: 0.8,
            stiffness: 0.04,
            damage_force: 5.0,
            center_of_mass: [0.0, 0.0, -3.0],
            shape: Shape {
                axes: [35.0, 35.0, 30.0],
                e1: 0.5,
                e2: 1.0,
                taper: 0.25,
            },
            relief: Crumb {
                scale: 2.5,
                amplitude: 0.3,
            },
        },
        Entry {
            name: "Cookie",
            category: Food,
            mass_g: 20.0,
            material: "baked_dough",
            friction: 0.7,
            stiffness: 2.0,
            damage_force: 15.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [35.0, 35.0, 6.0],
                e1: 0.3,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 2.0,
                amplitude: 0.15,
            },
        },
        Entry {
            name: "CheeseBlock",
            category: Food,
            mass_g: 200.0,
            material: "cheese",
            friction: 0.6,
            stiffness: 0.5,
            damage_force: 30.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [45.0, 30.0, 20.0],
                e1: 0.15,
                e2: 0.15,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 1.5,
                amplitude: 0.03,
            },
        },
        Entry {
            name: "ChocolateBar",
            category: Food,
            mass_g: 100.0,
            material: "foil_wrap",
            friction: 0.35,
            stiffness: 4.0,
            damage_force: 40.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [75.0, 35.0, 6.0],
                e1: 0.1,
                e2: 0.1,
                taper: 0.0,
            },
            relief: Wrinkles {
                spacing: 6.0,
                amplitude: 0.05,
            },
        },
        Entry {
            name: "Tofu",
            category: Food,
            mass_g: 300.0,
            material: "tofu",
            friction: 0.55,
            stiffness: 0.03,
            damage_force: 5.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [50.0, 35.0, 25.0],
                e1: 0.15,
                e2: 0.15,
                taper: 0.0,
            },
            relief: FINE_SKIN,
        },
        // Vegetable
        Entry {
            name: "Potato",
            category: Vegetable,
            mass_g: 180.0,
            material: "potato_skin",
            friction: 0.6,
            stiffness: 2.0,
            damage_force: 100.0,
            center_of_mass: [2.0, 0.0, 0.0],
            shape: Shape {
                axes: [50.0, 32.0, 30.0],
                e1: 0.9,
                e2: 0.9,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 4.0,
                amplitude: 0.3,
            },
        },
        Entry {
            name: "Carrot",
            category: Vegetable,
            mass_g: 70.0,
            material: "root_skin",
            friction: 0.6,
            stiffness: 2.0,
            damage_force: 80.0,
            center_of_mass: [0.0, 0.0, 20.0],
            shape: Shape {
                axes: [15.0, 15.0, 85.0],
                e1: 0.6,
                e2: 1.0,
                taper: 0.7,
            },
            relief: Wrinkles {
                spacing: 3.0,
                amplitude: 0.15,
            },
        },
        Entry {
            name: "Cucumber",
            category: Vegetable,
            mass_g: 250.0,
            material: "bumpy_skin",
            friction: 0.7,
            stiffness: 1.0,
            damage_force: 60.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [20.0, 20.0, 100.0],
                e1: 0.5,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Dimples {
                spacing: 6.0,
                radius: 1.5,
                depth: -0.4,
            },
        },
        Entry {
            name: "Tomato",
            category: Vegetable,
            mass_g: 120.0,
            material: "waxy_skin",
            friction: 0.5,
            stiffness: 0.15,
            damage_force: 20.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [33.0, 33.0, 28.0],
                e1: 1.0,
                e2: 1.0,
                taper: 0.0,
            },
            relief: FINE_SKIN,
        },
        Entry {
            name: "Onion",
            category: Vegetable,
            mass_g: 150.0,
            material: "papery_skin",
            friction: 0.5,
            stiffness: 1.5,
            damage_force: 80.0,
            center_of_mass: [0.0, 0.0, -3.0],
            shape: Shape {
                axes: [38.0, 38.0, 34.0],
                e1: 1.0,
                e2: 1.0,
                taper: -0.2,
            },
            relief: Wrinkles {
                spacing: 2.5,
                amplitude: 0.12,
            },
        },
        Entry {
            name: "BellPepper",
            category: Vegetable,
            mass_g: 160.0,
            material: "glossy_skin",
            friction: 0.45,
            stiffness: 0.5,
            damage_force: 40.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [38.0, 38.0, 45.0],
                e1: 0.6,
                e2: 0.8,
                taper: 0.1,
            },
            relief: Wrinkles {
                spacing: 12.0,
                amplitude: 0.5,
            },
        },
        Entry {
            name: "Zucchini",
            category: Vegetable,
            mass_g: 200.0,
            material: "glossy_skin",
            friction: 0.55,
            stiffness: 1.5,
            damage_force: 70.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [19.0, 19.0, 95.0],
                e1: 0.5,
                e2: 1.0,
                taper: 0.1,
            },
            relief: Crumb {
                scale: 3.0,
                amplitude: 0.05,
            },
        },
        Entry {
            name: "Radish",
            category: Vegetable,
            mass_g: 25.0,
            material: "root_skin",
            friction: 0.55,
            stiffness: 1.5,
            damage_force: 40.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [16.0, 16.0, 18.0],
                e1: 1.0,
                e2: 1.0,
                taper: -0.2,
            },
            relief: FINE_SKIN,
        },
        // Tool
        Entry {
            name: "Screw1",
            category: Tool,
            mass_g: 16.7,
            material: "PLA",
            friction: 0.5,
            stiffness: 5.0,
            damage_force: 500.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [9.0, 9.0, 45.0],
                e1: 0.1,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Thread {
                pitch: 4.0,
                depth: 1.2,
            },
        },
        Entry {
            name: "Bolt",
            category: Tool,
            mass_g: 40.0,
            material: "steel",
            friction: 0.3,
            stiffness: 20.0,
            damage_force: 2000.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [5.0, 5.0, 30.0],
                e1: 0.1,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Thread {
                pitch: 1.5,
                depth: 0.6,
            },
        },
        Entry {
            name: "ScrewdriverHandle",
            category: Tool,
            mass_g: 60.0,
            material: "plastic",
            friction: 0.5,
            stiffness: 5.0,
            damage_force: 1000.0,
            center_of_mass: [0.0, 0.0, -25.0],
            shape: Shape {
                axes: [14.0, 14.0, 50.0],
                e1: 0.3,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Knurl {
                pitch: 2.0,
                depth: 0.4,
            },
        },
        Entry {
            name: "HammerHandle",
            category: Tool,
            mass_g: 600.0,
            material: "wood",
            friction: 0.55,
            stiffness: 8.0,
            damage_force: 2000.0,
            center_of_mass: [0.0, 0.0, 70.0],
            shape: Shape {
                axes: [14.0, 11.0, 90.0],
                e1: 0.2,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 5.0,
                amplitude: 0.03,
            },
        },
        Entry {
            name: "Wrench",
            category: Tool,
            mass_g: 150.0,
            material: "steel",
            friction: 0.3,
            stiffness: 20.0,
            damage_force: 2000.0,
            center_of_mass: [0.0, 0.0, 20.0],
            shape: Shape {
                axes: [12.0, 4.0, 80.0],
                e1: 0.15,
                e2: 0.2,
                taper: 0.0,
            },
            relief: Crumb {
                scale: 1.0,
                amplitude: 0.01,
            },
        },
        Entry {
            name: "Pliers",
            category: Tool,
            mass_g: 200.0,
            material: "rubber_grip",
            friction: 0.9,
            stiffness: 3.0,
            damage_force: 1000.0,
            center_of_mass: [0.0, 0.0, 30.0],
            shape: Shape {
                axes: [11.0, 8.0, 75.0],
                e1: 0.3,
                e2: 0.8,
                taper: 0.4,
            },
            relief: Knurl {
                pitch: 3.0,
                depth: 0.3,
            },
        },
        Entry {
            name: "File",
            category: Tool,
            mass_g: 120.0,
            material: "steel",
            friction: 0.3,
            stiffness: 20.0,
            damage_force: 2000.0,
            center_of_mass: [0.0, 0.0, -20.0],
            shape: Shape {
                axes: [10.0, 3.0, 90.0],
                e1: 0.1,
                e2: 0.15,
                taper: 0.0,
            },
            relief: Grooves {
                pitch: 1.0,
                depth: 0.2,
            },
        },
        Entry {
            name: "KnurledKnob",
            category: Tool,
            mass_g: 50.0,
            material: "aluminium",
            friction: 0.35,
            stiffness: 15.0,
            damage_force: 2000.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [17.0, 17.0, 12.0],
                e1: 0.1,
                e2: 1.0,
                taper: 0.0,
            },
            relief: Knurl {
                pitch: 1.2,
                depth: 0.3,
            },
        },
        Entry {
            name: "TapeMeasure",
            category: Tool,
            mass_g: 250.0,
            material: "plastic",
            friction: 0.45,
            stiffness: 5.0,
            damage_force: 1000.0,
            center_of_mass: [0.0, 0.0, 0.0],
            shape: Shape {
                axes: [32.0, 20.0, 32.0],
                e1: 0.25,
                e2: 0.2,
                taper: 0.0,
            },
            relief: Grooves {
                pitch: 3.0,
                depth: 0.15,
            },
        },
    ]
};

/// The 34 objects of the default library.
pub fn library() -> Vec<ObjectSpec> {
    LIBRARY.iter().map(Entry::spec).collect()
}
