//! A real lens: the camera calibrations users already have (OpenCV / ROS `camera_info` YAML:
//! fx, fy, cx, cy and `plumb_bob` or `equidistant` distortion), the projection of rays through
//! them and back, and a [`Rectifier`] that resamples a distorted frame to the ideal pinhole a
//! policy was trained on, so that the LVS sees what it saw in training.
//!
//! Conventions are OpenCV's: pixel centres at integer coordinates, (0, 0) the centre of the
//! top-left pixel; the camera frame x right, y down (in the image), z along the optical axis.
//! The downward camera's optical axis is the body's down axis and image up its forward axis,
//! so a camera-frame ray (x, y, z) is the body ray (-y, x, z).
//!
//! Supported file shapes: ROS `camera_calibration` output (`image_width`, `image_height`,
//! `camera_matrix: {rows, cols, data}`, `distortion_model`, `distortion_coefficients: {...,
//! data}`) and OpenCV `FileStorage` YAML (`%YAML:1.0`, `!!opencv-matrix` tags; without a
//! `distortion_model` key the model is OpenCV's default, `plumb_bob`). Other keys
//! (rectification and projection matrices, the camera's name) are read past.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use image::GrayImage;
use nalgebra::Vector3;

use crate::track::Pinhole;

/// A lens's distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// OpenCV's default (ROS `plumb_bob`): radial k1, k2, k3 and tangential p1, p2 on the
    /// pinhole's normalised coordinates; for lenses up to about 120 degrees.
    PlumbBob {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
    },
    /// OpenCV's fisheye model (ROS `equidistant`): the angle theta off the axis maps to
    /// theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8) in the image plane.
    Equidistant { k1: f64, k2: f64, k3: f64, k4: f64 },
}

impl Distortion {
    /// The model's name in a `camera_info` file.
    pub fn name(&self) -> &'static str {
        match self {
            Distortion::PlumbBob { .. } => "plumb_bob",
            Distortion::Equidistant { .. } => "equidistant",
        }
    }
}

/// A calibrated camera: image size, intrinsics and distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub width_px: u32,
    pub height_px: u32,
    /// Focal lengths, pixels.
    pub fx_px: f64,
    pub fy_px: f64,
    /// Principal point, pixels (OpenCV's convention: pixel centres at integers).
    pub cx_px: f64,
    pub cy_px: f64,
    pub distortion: Distortion,
}

/// Why a calibration could not be used; one line each.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// The file could not be read.
    #[error("camera calibration {}: cannot read ({source})", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file's content is not a usable calibration.
    #[error("camera calibration {}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
    /// The calibrated camera cannot give the pinhole image asked of it.
    #[error("camera calibration: {0}")]
    Mismatch(String),
}

impl Calibration {
    /// Reads a `camera_info` / OpenCV YAML file.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text).map_err(|reason| CalibrationError::Invalid {
            path: path.to_path_buf(),
            reason,
        })
    }

    /// Parses a `camera_info` / OpenCV YAML text (module docs); the reason it is refused.
    pub fn parse(text: &str) -> Result<Self, String> {
        let values = flatten_yaml(text)?;
        let get = |key: &str| values.get(key).map(String::as_str);
        let size = |key: &str| -> Result<u32, String> {
            let raw = get(key).ok_or_else(|| format!("no `{key}`"))?;
            match raw.parse::<u32>() {
                Ok(n) if n > 0 => Ok(n),
                _ => Err(format!("`{key}: {raw}` is not a positive whole number")),
            }
        };
        let (width_px, height_px) = (size("image_width")?, size("image_height")?);
        if width_px < 2 || height_px < 2 {
            return Err(format!(
                "a {width_px}x{height_px} image: at least 2x2 pixels needed"
            ));
        }
        let k = numbers(&values, "camera_matrix")?;
        if k.len() != 9 {
            return Err(format!(
                "`camera_matrix` has {} values, a 3x3 matrix has 9",
                k.len()
            ));
        }
        let (fx_px, fy_px, cx_px, cy_px) = (k[0], k[4], k[2], k[5]);
        if !(fx_px > 0.0 && fy_px > 0.0) {
            return Err(format!(
                "`camera_matrix`: focal lengths fx {fx_px}, fy {fy_px} must be > 0"
            ));
        }
        if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err("`camera_matrix` must be [fx, 0, cx, 0, fy, cy, 0, 0, 1] (no skew)".into());
        }
        let d = numbers(&values, "distortion_coefficients")?;
        let model = get("distortion_model").unwrap_or("plumb_bob");
        let coefficient = |i: usize| d.get(i).copied().unwrap_or(0.0);
        let distortion = match model {
            "plumb_bob" if matches!(d.len(), 4 | 5) => Distortion::PlumbBob {
                k1: coefficient(0),
                k2: coefficient(1),
                p1: coefficient(2),
                p2: coefficient(3),
                k3: coefficient(4),
            },
            "equidistant" | "fisheye" if d.len() == 4 => Distortion::Equidistant {
                k1: d[0],
                k2: d[1],
                k3: d[2],
                k4: d[3],
            },
            "plumb_bob" => {
                return Err(format!(
                    "plumb_bob takes 4 or 5 distortion coefficients (k1, k2, p1, p2[, k3]), not {} (8 or more is rational_polynomial, not supported)",
                    d.len()
                ))
            }
            "equidistant" | "fisheye" => {
                return Err(format!(
                    "equidistant takes 4 distortion coefficients (k1, k2, k3, k4), not {}",
                    d.len()
                ))
            }
            other => {
                return Err(format!(
                    "distortion model `{other}` is not supported (plumb_bob, equidistant)"
                ))
            }
        };
        if [fx_px, fy_px, cx_px, cy_px].iter().any(|x| !x.is_finite())
            || d.iter().any(|x| !x.is_finite())
        {
            return Err("a value is not finite".into());
        }
        Ok(Self {
            width_px,
            height_px,
            fx_px,
            fy_px,
            cx_px,
            cy_px,
            distortion,
        })
    }

    /// The pixel (OpenCV coordinates) camera-frame ray `ray` meets, if the lens images it:
    /// in front of the camera for `plumb_bob`, less than 180 degrees off the axis for
    /// `equidistant`. The pixel may lie outside the image.
    pub fn project(&self, ray: &Vector3<f64>) -> Option<[f64; 2]> {
        let [x, y] = match self.distortion {
            Distortion::PlumbBob { .. } => {
                if ray.z <= 1e-9 {
                    return None;
                }
                self.plumb_bob(ray.x / ray.z, ray.y / ray.z)
            }
            Distortion::Equidistant { .. } => {
                let r = ray.x.hypot(ray.y);
                let theta = r.atan2(ray.z);
                if theta >= std::f64::consts::PI - 1e-9 {
                    return None;
                }
                if r < 1e-12 {
                    [0.0, 0.0]
                } else {
                    let scale = self.theta_distorted(theta) / r;
                    [ray.x * scale, ray.y * scale]
                }
            }
        };
        Some([self.fx_px * x + self.cx_px, self.fy_px * y + self.cy_px])
    }

    /// The unit camera-frame ray that pixel `pixel` (OpenCV coordinates) sees: the inverse of
    /// [`Calibration::project`], by Newton's method on the distortion.
    pub fn unproject(&self, pixel: [f64; 2]) -> Vector3<f64> {
        let xd = (pixel[0] - self.cx_px) / self.fx_px;
        let yd = (pixel[1] - self.cy_px) / self.fy_px;
        match self.distortion {
            Distortion::PlumbBob { .. } => {
                // Newton on the 2-D map from undistorted to distorted coordinates, its
                // Jacobian by forward differences.
                let (mut a, mut b) = (xd, yd);
                for _ in 0..20 {
                    let [fa, fb] = self.plumb_bob(a, b);
                    let (ea, eb) = (fa - xd, fb - yd);
                    if ea.abs().max(eb.abs()) < 1e-12 {
                        break;
                    }
                    let h = 1e-6;
                    let [pa, pb] = self.plumb_bob(a + h, b);
                    let [qa, qb] = self.plumb_bob(a, b + h);
                    let (j11, j21) = ((pa - fa) / h, (pb - fb) / h);
                    let (j12, j22) = ((qa - fa) / h, (qb - fb) / h);
                    let det = j11 * j22 - j12 * j21;
                    if det.abs() < 1e-12 {
                        break;
                    }
                    a -= (j22 * ea - j12 * eb) / det;
                    b -= (-j21 * ea + j11 * eb) / det;
                }
                Vector3::new(a, b, 1.0).normalize()
            }
            Distortion::Equidistant { .. } => {
                let rd = xd.hypot(yd);
                if rd < 1e-12 {
                    return Vector3::z();
                }
                // Newton on theta_d(theta) = rd, from theta = rd.
                let mut theta = rd;
                for _ in 0..20 {
                    let h = 1e-7;
                    let f = self.theta_distorted(theta) - rd;
                    let slope = (self.theta_distorted(theta + h) - self.theta_distorted(theta)) / h;
                    if f.abs() < 1e-13 || slope.abs() < 1e-12 {
                        break;
                    }
                    theta = (theta - f / slope).clamp(0.0, std::f64::consts::PI);
                }
                let (sin, cos) = theta.sin_cos();
                Vector3::new(sin * xd / rd, sin * yd / rd, cos)
            }
        }
    }

    /// The plumb_bob model's distorted normalised coordinates of the undistorted (`a`, `b`).
    fn plumb_bob(&self, a: f64, b: f64) -> [f64; 2] {
        let Distortion::PlumbBob { k1, k2, p1, p2, k3 } = self.distortion else {
            return [a, b];
        };
        let r2 = a * a + b * b;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        [
            a * radial + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a),
            b * radial + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b,
        ]
    }

    /// The equidistant model's distorted angle of `theta`.
    fn theta_distorted(&self, theta: f64) -> f64 {
        let Distortion::Equidistant { k1, k2, k3, k4 } = self.distortion else {
            return theta;
        };
        let t2 = theta * theta;
        theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    }

    /// The horizontal field of view through the principal point, from the left edge of the
    /// image to its right edge, degrees.
    pub fn horizontal_fov_deg(&self) -> f64 {
        let left = self.unproject([-0.5, self.cy_px]);
        let right = self.unproject([f64::from(self.width_px) - 0.5, self.cy_px]);
        left.angle(&right).to_degrees()
    }
}

/// The values of a YAML text as dotted paths (`camera_matrix.data`) to their raw text: the
/// subset calibration files use (block maps by indentation, scalars, flow sequences that may
/// span lines), with comments, directives, document markers and tags read past.
fn flatten_yaml(text: &str) -> Result<HashMap<String, String>, String> {
    let mut values = HashMap::new();
    // The keys of the open block maps, with their indentation.
    let mut parents: Vec<(usize, String)> = Vec::new();
    let mut lines = text.lines().enumerate();
    while let Some((index, raw)) = lines.next() {
        let line = strip_comment(raw);
        let trimmed = line.trim();
        if trimmed.is_empty() || trimmed.starts_with('%') || trimmed == "---" || trimmed == "..." {
            continue;
        }
        let indent = line.len() - line.trim_start().len();
        let Some((key, value)) = trimmed.split_once(':') else {
            return Err(format!(
                "line {}: `{trimmed}` is not `key: value`",
                index + 1
            ));
        };
        let mut value = strip_tag(value.trim()).to_string();
        if value.starts_with('[') {
            while !value.contains(']') {
                let Some((_, more)) = lines.next() else {
                    return Err(format!("line {}: `[` without its `]`", index + 1));
                };
                value.push(' ');
                value.push_str(strip_comment(more).trim());
            }
        }
        while parents.last().is_some_and(|(i, _)| *i >= indent) {
            parents.pop();
        }
        let key = key.trim().trim_matches(['"', '\'']).to_string();
        let path = parents
            .iter()
            .map(|(_, k)| k.as_str())
            .chain([key.as_str()])
            .collect::<Vec<_>>()
            .join(".");
        if value.is_empty() {
            parents.push((indent, key));
        } else {
            values.insert(path, value.trim_matches(['"', '\'']).to_string());
        }
    }
    Ok(values)
}

/// `line` up to a comment (`#` at its start or after a blank).
fn strip_comment(line: &str) -> &str {
    let bytes = line.as_bytes();
    let end = (0..bytes.len())
        .find(|&i| bytes[i] == b'#' && (i == 0 || bytes[i - 1].is_ascii_whitespace()))
        .unwrap_or(bytes.len());
    &line[..end]
}

/// `value` without a leading YAML tag (`!!opencv-matrix`).
fn strip_tag(value: &str) -> &str {
    if value.starts_with('!') {
        value
            .split_once(char::is_whitespace)
            .map_or("", |(_, rest)| rest.trim())
    } else {
        value
    }
}

/// The numbers of matrix `key`'s `data` (or of `key` itself written as a flow sequence).
fn numbers(values: &HashMap<String, String>, key: &str) -> Result<Vec<f64>, String> {
    let data = format!("{key}.data");
    let raw = values
        .get(&data)
        .or_else(|| values.get(key))
        .ok_or_else(|| format!("no `{data}`"))?;
    let inner = raw
        .trim()
        .strip_prefix('[')
        .and_then(|r| r.strip_suffix(']'))
        .ok_or_else(|| format!("`{data}` is not a list `[...]`"))?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| format!("`{data}`: `{s}` is not a number"))
        })
        .collect()
}

/// Resamples frames of a calibrated camera to an ideal pinhole of the same optical axis
/// (bilinear, through a table built once): the frame a pinhole-trained LVS and policy expect.
#[derive(Debug, Clone)]
pub struct Rectifier {
    source_width_px: u32,
    source_height_px: u32,
    target: Pinhole,
    /// Per target pixel: the index of the top-left source pixel of its 2x2 neighbourhood and
    /// the bilinear weights of the right and lower neighbours, in 1/256.
    taps: Vec<(u32, u8, u8)>,
}

impl Rectifier {
    /// A rectifier from `calibration`'s frames to `target`; refused if the calibrated image
    /// does not cover every ray of the target (its field of view is too narrow).
    pub fn new(calibration: &Calibration, target: Pinhole) -> Result<Self, CalibrationError> {
        let (w, h) = (calibration.width_px, calibration.height_px);
        let f = target.focal_length_px();
        let (cx, cy) = (
            0.5 * f64::from(target.width_px) - 0.5,
            0.5 * f64::from(target.height_px) - 0.5,
        );
        let mut taps = Vec::with_capacity((target.width_px * target.height_px) as usize);
        for v in 0..target.height_px {
            for u in 0..target.width_px {
                let ray = Vector3::new((f64::from(u) - cx) / f, (f64::from(v) - cy) / f, 1.0);
                let inside = calibration.project(&ray).filter(|[x, y]| {
                    *x >= 0.0 && *y >= 0.0 && *x <= f64::from(w - 1) && *y <= f64::from(h - 1)
                });
                let Some([x, y]) = inside else {
                    return Err(CalibrationError::Mismatch(format!(
                        "its {w}x{h} image, {:.1} degrees wide, does not cover the {}x{} pinhole of {:.1} degrees the policy was trained on (pixel {u}, {v} has no source)",
                        calibration.horizontal_fov_deg(),
                        target.width_px,
                        target.height_px,
                        target.fov_deg
                    )));
                };
                let (x0, y0) = (
                    (x.floor() as u32).min(w.saturating_sub(2)),
                    (y.floor() as u32).min(h.saturating_sub(2)),
                );
                let weight = |t: f64| ((t * 256.0).round() as u32).min(255) as u8;
                taps.push((
                    y0 * w + x0,
                    weight(x - f64::from(x0)),
                    weight(y - f64::from(y0)),
                ));
            }
        }
        Ok(Self {
            source_width_px: w,
            source_height_px: h,
            target,
            taps,
        })
    }

    /// `source`, a frame of the calibrated camera, resampled into `out` (resized to the
    /// target). A frame of another size than the calibration's gives a black image.
    pub fn rectify(&self, source: &GrayImage, out: &mut GrayImage) {
        let (tw, th) = (self.target.width_px, self.target.height_px);
        if out.dimensions() != (tw, th) {
            *out = GrayImage::new(tw, th);
        }
        let pixels = out.as_mut();
        if source.dimensions() != (self.source_width_px, self.source_height_px) {
            pixels.fill(0);
            return;
        }
        let src = source.as_raw();
        let stride = self.source_width_px as usize;
        for (p, &(i, wx, wy)) in pixels.iter_mut().zip(&self.taps) {
            let i = i as usize;
            let (wx, wy) = (u32::from(wx), u32::from(wy));
            let top = u32::from(src[i]) * (256 - wx) + u32::from(src[i + 1]) * wx;
            let bottom =
                u32::from(src[i + stride]) * (256 - wx) + u32::from(src[i + stride + 1]) * wx;
            *p = ((top * (256 - wy) + bottom * wy + (1 << 15)) >> 16) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROS_PLUMB_BOB: &str = "\
image_width: 640
image_height: 480
camera_name: narrow_stereo   # a comment
camera_matrix:
  rows: 3
  cols: 3
  data: [420.5, 0, 319.5, 0, 421.0, 239.5, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.07, 0.0002, -0.0001, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
";

    const OPENCV_FISHEYE: &str = "\
%YAML:1.0
---
image_width: 640
image_height: 480
distortion_model: equidistant
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 3.0079e+02, 0., 3.195e+02, 0., 3.0079e+02,
       2.395e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 4
   dt: d
   data: [ 2.0e-02, -5.0e-03, 0., 0. ]
";

    #[test]
    fn ros_and_opencv_files_parse() {
        let ros = Calibration::parse(ROS_PLUMB_BOB).unwrap();
        assert_eq!((ros.width_px, ros.height_px), (640, 480));
        assert_eq!(
            (ros.fx_px, ros.fy_px, ros.cx_px, ros.cy_px),
            (420.5, 421.0, 319.5, 239.5)
        );
        assert_eq!(
            ros.distortion,
            Distortion::PlumbBob {
                k1: -0.28,
                k2: 0.07,
                p1: 0.0002,
                p2: -0.0001,
                k3: 0.0
            }
        );
        let cv = Calibration::parse(OPENCV_FISHEYE).unwrap();
        assert_eq!(cv.fx_px, 300.79);
        assert_eq!(cv.cy_px, 239.5);
        assert_eq!(cv.distortion.name(), "equidistant");
    }

    #[test]
    fn bad_files_say_what_is_wrong() {
        let without = |key: &str| {
            ROS_PLUMB_BOB
                .lines()
                .filter(|l| !l.starts_with(key))
                .collect::<Vec<_>>()
                .join("\n")
        };
        assert_eq!(
            Calibration::parse(&without("image_width")).unwrap_err(),
            "no `image_width`"
        );
        let rational = ROS_PLUMB_BOB.replace(
            "[-0.28, 0.07, 0.0002, -0.0001, 0]",
            "[1, 2, 3, 4, 5, 6, 7, 8]",
        );
        assert!(Calibration::parse(&rational)
            .unwrap_err()
            .contains("rational_polynomial, not supported"));
        let model = ROS_PLUMB_BOB.replace("plumb_bob", "kannala");
        assert!(Calibration::parse(&model)
            .unwrap_err()
            .contains("`kannala` is not supported"));
        let skew = ROS_PLUMB_BOB.replace("[420.5, 0, 319.5", "[420.5, 2, 319.5");
        assert!(Calibration::parse(&skew).unwrap_err().contains("no skew"));
        let tiny = ROS_PLUMB_BOB.replace("image_width: 640", "image_width: 1");
        assert!(Calibration::parse(&tiny)
            .unwrap_err()
            .contains("at least 2x2"));
        assert!(Calibration::parse("image_width 640")
            .unwrap_err()
            .contains("line 1"));
        let err = Calibration::load(Path::new("/nonexistent/cam.yaml")).unwrap_err();
        assert!(err
            .to_string()
            .starts_with("camera calibration /nonexistent/cam.yaml: cannot read"));
    }

    #[test]
    fn unproject_inverts_project_for_both_models() {
        for text in [ROS_PLUMB_BOB, OPENCV_FISHEYE] {
            let c = Calibration::parse(text).unwrap();
            for pixel in [[319.5, 239.5], [0.0, 0.0], [639.0, 100.0], [200.0, 479.0]] {
                let ray = c.unproject(pixel);
                assert!((ray.norm() - 1.0).abs() < 1e-9);
                let back = c.project(&ray).unwrap();
                assert!(
                    (back[0] - pixel[0]).abs() < 1e-6 && (back[1] - pixel[1]).abs() < 1e-6,
                    "{} {pixel:?} -> {back:?}",
                    c.distortion.name()
                );
            }
        }
    }

    #[test]
    fn a_pinhole_the_lens_does_not_cover_is_refused_naming_both() {
        // 120 degrees wide, but only 90 high: the 4:3 pinhole of 120 degrees is 105 high.
        let fisheye = Calibration::parse(OPENCV_FISHEYE).unwrap();
        assert!((fisheye.horizontal_fov_deg() - 120.0).abs() < 0.1);
        let err = Rectifier::new(&fisheye, PINHOLE_120)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("120.0 degrees wide") && err.contains("pinhole of 120.0 degrees"),
            "{err}"
        );
    }

    const PINHOLE_120: Pinhole = Pinhole {
        width_px: 640,
        height_px: 480,
        fov_deg: 120.0,
    };

    #[test]
    fn a_wider_fisheye_rectifies_to_the_pinhole_where_the_pinhole_sees_each_ray() {
        let fisheye =
            Calibration::parse(&OPENCV_FISHEYE.replace("3.0079e+02", "2.3976e+02")).unwrap();
        assert!((fisheye.horizontal_fov_deg() - 150.0).abs() < 0.1);
        let rectifier = Rectifier::new(&fisheye, PINHOLE_120).unwrap();
        // A bright spot where the fisheye sees the ray 30 degrees right of the axis and 20
        // degrees forward lands where the pinhole sees that ray.
        let ray = Vector3::new(30f64.to_radians().tan(), -(20f64.to_radians().tan()), 1.0);
        let [x, y] = fisheye.project(&ray).unwrap();
        let mut frame = GrayImage::new(640, 480);
        for dy in -2..=2 {
            for dx in -2..=2 {
                let (px, py) = (
                    (x.round() as i32 + dx) as u32,
                    (y.round() as i32 + dy) as u32,
                );
                frame.put_pixel(px, py, image::Luma([255]));
            }
        }
        let mut out = GrayImage::new(1, 1);
        rectifier.rectify(&frame, &mut out);
        assert_eq!(out.dimensions(), (640, 480));
        let f = PINHOLE_120.focal_length_px();
        let (u, v) = (
            (319.5 + f * ray.x).round() as u32,
            (239.5 + f * ray.y).round() as u32,
        );
        assert!(out.get_pixel(u, v)[0] > 200, "{}", out.get_pixel(u, v)[0]);
        assert_eq!(out.get_pixel(319, 239)[0], 0);
        // A frame of another size gives black, not a panic.
        rectifier.rectify(&GrayImage::new(320, 240), &mut out);
        assert!(out.as_raw().iter().all(|&p| p == 0));
    }
}
