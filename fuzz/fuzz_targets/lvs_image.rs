//! The Landing Vision System on arbitrary images: width and height (1..=640, 1..=480) from the
//! first bytes, pixels from the rest (repeated), three frames in a row through one
//! `LandingVisionSystem` (tracking and ghosting carry over), as the companion runs it.
#![no_main]

use std::sync::OnceLock;

use image::GrayImage;
use libfuzzer_sys::fuzz_target;
use lvs::marker::MARKER_SIDE_M;
use lvs::state::StateParams;
use lvs::{DetectorParams, LandingVisionSystem, MarkerTemplate};

fn template() -> &'static MarkerTemplate {
    static TEMPLATE: OnceLock<MarkerTemplate> = OnceLock::new();
    TEMPLATE.get_or_init(|| {
        let png = include_bytes!("../../models/marker.png");
        let marker = image::load_from_memory(png).expect("marker.png").to_luma8();
        MarkerTemplate::from_image(&marker, MARKER_SIDE_M).expect("the marker template")
    })
}

fuzz_target!(|data: &[u8]| {
    let [w0, w1, h0, h1, pixels @ ..] = data else {
        return;
    };
    let width = 1 + u32::from(u16::from_le_bytes([*w0, *w1])) % 640;
    let height = 1 + u32::from(u16::from_le_bytes([*h0, *h1])) % 480;
    let n = (width * height) as usize;
    let bytes: Vec<u8> = if pixels.is_empty() {
        vec![0; n]
    } else {
        pixels.iter().copied().cycle().take(n).collect()
    };
    let frame = GrayImage::from_raw(width, height, bytes).expect("sized");
    let mut lvs = LandingVisionSystem::new(template().clone(), DetectorParams::default(), StateParams::default());
    for _ in 0..3 {
        let out = lvs.process(&frame);
        assert!(out.state.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)), "{:?}", out.state);
    }
});
