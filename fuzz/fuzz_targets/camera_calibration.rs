//! Camera calibration files (`lvs::lens`, what `--camera-calibration` reads) from arbitrary
//! text: parsed, and when one parses, projected and unprojected, and its frames rectified to a
//! small pinhole (refused if it does not cover it), as the companion and the env use them.
#![no_main]

use image::GrayImage;
use libfuzzer_sys::fuzz_target;
use lvs::lens::{Calibration, Rectifier};
use lvs::track::Pinhole;

fuzz_target!(|data: &[u8]| {
    let Ok(calibration) = Calibration::parse(&String::from_utf8_lossy(data)) else {
        return;
    };
    let ray = calibration.unproject([1.0, 2.0]);
    let _ = calibration.project(&ray);
    let _ = calibration.project(&(ray * -2.0));
    let _ = calibration.horizontal_fov_deg();
    // Frames of up to 1 MP: a larger calibrated size is legal, only slow to fuzz.
    if u64::from(calibration.width_px) * u64::from(calibration.height_px) > 1 << 20 {
        return;
    }
    let target = Pinhole {
        width_px: 32,
        height_px: 24,
        fov_deg: 90.0,
    };
    if let Ok(rectifier) = Rectifier::new(&calibration, target) {
        let frame = GrayImage::from_pixel(calibration.width_px, calibration.height_px, image::Luma([90]));
        let mut out = GrayImage::new(1, 1);
        rectifier.rectify(&frame, &mut out);
        assert_eq!(out.dimensions(), (32, 24));
    }
});
