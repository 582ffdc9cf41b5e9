//! Networks, image codecs and dataset reading of phytac.
//!
//! This crate grows into the home of every learned model (tactile VAE,
//! Phy-LDM U-Net, control encoder). For now it owns the image plumbing the
//! rest of the system shares: PNG encoding and decoding of RGB8 images and the
//! colour map the real data set uses for contact-depth images.

pub mod conv;
pub mod dataset;
pub mod image;

pub use image::{ImageError, RgbImage};
