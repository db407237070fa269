//! PNG plots with plotters, drawn into an RGB buffer (plotters' `bitmap_encoder` is off) and
//! saved with `image`. Text uses DejaVu Sans Mono, committed under `train/assets/` with its
//! licence and registered once as plotters' "sans-serif" (the `ab_glyph` backend has no
//! system font lookup, so a plot without a registered font cannot draw a label).

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

use crate::evaluate::Trial;

/// Which error of a sample a panel shows.
type ErrorOf = Box<dyn Fn(&crate::evaluate::Sample) -> nalgebra::Vector2<f64>>;

/// Plot size, pixels.
const SIZE_PX: (u32, u32) = (900, 700);

static FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");

/// Why a plot could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("drawing {0}: {1}")]
    Draw(String, String),
    #[error("cannot write {0}: {1}")]
    Save(String, image::ImageError),
}

fn register() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font (checked by the tests).
        let _ = register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Draws with `draw` on a white canvas and saves the PNG at `path`.
pub fn save_png(
    path: &Path,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<(), String>,
) -> Result<(), PlotError> {
    register();
    let name = path.display().to_string();
    let (w, h) = SIZE_PX;
    let mut buffer = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| PlotError::Draw(name.clone(), e.to_string()))?;
        draw(&root).map_err(|e| PlotError::Draw(name.clone(), e))?;
        root.present()
            .map_err(|e| PlotError::Draw(name.clone(), e.to_string()))?;
    }
    let image = image::RgbImage::from_raw(w, h, buffer)
        .ok_or_else(|| PlotError::Draw(name.clone(), "buffer size".into()))?;
    image.save(path).map_err(|e| PlotError::Save(name, e))
}

fn e2s<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// Figure 12: the touchdown points relative to the marker in the UGV's frame (forward up,
/// right to the right), successes green and failures red, with the success circle.
pub fn landing_scatter(
    path: &Path,
    trials: &[Trial],
    success_radius_m: f64,
) -> Result<(), PlotError> {
    save_png(path, |root| {
        let points: Vec<(f64, f64, bool)> = trials
            .iter()
            .filter_map(|t| t.landing_offset_fr_m.map(|[f, r]| (r, f, t.success())))
            .collect();
        let reach = points
            .iter()
            .map(|&(x, y, _)| x.abs().max(y.abs()))
            .fold(success_radius_m * 1.25, f64::max)
            .min(5.0);
        // Equal axes: the x range follows the plotting area's aspect, so the circle is round.
        let caption = format!(
            "Landing points relative to the marker ({} touchdowns)",
            points.len()
        );
        let build = |x_reach: f64| {
            ChartBuilder::on(root)
                .caption(&caption, ("sans-serif", 22))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(55)
                .build_cartesian_2d(-x_reach..x_reach, -reach..reach)
                .map_err(e2s)
        };
        let (width_px, height_px) = build(reach)?.plotting_area().dim_in_pixel();
        let mut chart = build(reach * width_px as f64 / height_px as f64)?;
        chart
            .configure_mesh()
            .x_desc("right of the marker (m)")
            .y_desc("forward of the marker (m)")
            .draw()
            .map_err(e2s)?;
        let circle: Vec<(f64, f64)> = (0..=100)
            .map(|i| {
                let a = i as f64 / 100.0 * std::f64::consts::TAU;
                (success_radius_m * a.cos(), success_radius_m * a.sin())
            })
            .collect();
        chart
            .draw_series(LineSeries::new(circle, BLUE.stroke_width(2)))
            .map_err(e2s)?
            .label(format!("success radius {success_radius_m} m"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(
                points.iter().map(|&(x, y, ok)| {
                    Circle::new((x, y), 4, if ok { GREEN } else { RED }.filled())
                }),
            )
            .map_err(e2s)?;
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()
            .map_err(e2s)
    })
}

/// The mean over the trials still flying at each step of `value(sample)`: (t_s, mean).
fn mean_series(
    trials: &[Trial],
    value: impl Fn(&crate::evaluate::Sample) -> f64,
) -> Vec<(f64, f64)> {
    let longest = trials.iter().map(|t| t.samples.len()).max().unwrap_or(0);
    (0..longest)
        .filter_map(|k| {
            let at_k: Vec<_> = trials.iter().filter_map(|t| t.samples.get(k)).collect();
            let n = at_k.len() as f64;
            (n > 0.0).then(|| {
                let t = at_k.iter().map(|s| s.t_s).sum::<f64>() / n;
                (t, at_k.iter().map(|s| value(s)).sum::<f64>() / n)
            })
        })
        .collect()
}

fn bounds(series: &[&[(f64, f64)]]) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let all = series.iter().flat_map(|s| s.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return (0.0..1.0, 0.0..1.0);
    }
    let pad = |a: f64, b: f64| {
        let p = ((b - a) * 0.05).max(0.05);
        (a - p)..(b + p)
    };
    (pad(x0, x1), pad(y0, y1))
}

/// Figure 10/11 b: the mean trajectories of the UAV and the marker, seen from above (east
/// right, north up), step by step over the trials still flying.
pub fn mean_trajectory(path: &Path, trials: &[Trial]) -> Result<(), PlotError> {
    save_png(path, |root| {
        let uav: Vec<(f64, f64)> = mean_series(trials, |s| s.uav_ned_m.y)
            .into_iter()
            .zip(mean_series(trials, |s| s.uav_ned_m.x))
            .map(|((_, e), (_, n))| (e, n))
            .collect();
        let ugv: Vec<(f64, f64)> = mean_series(trials, |s| s.marker_ned_m.y)
            .into_iter()
            .zip(mean_series(trials, |s| s.marker_ned_m.x))
            .map(|((_, e), (_, n))| (e, n))
            .collect();
        let (xr, yr) = bounds(&[&uav, &ugv]);
        // Equal scales: widen the narrower axis.
        let span = (xr.end - xr.start).max(yr.end - yr.start) / 2.0;
        let (xc, yc) = ((xr.start + xr.end) / 2.0, (yr.start + yr.end) / 2.0);
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "Mean trajectory over {} trials (from the UGV's start)",
                    trials.len()
                ),
                ("sans-serif", 22),
            )
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(55)
            .build_cartesian_2d(xc - span..xc + span, yc - span..yc + span)
            .map_err(e2s)?;
        chart
            .configure_mesh()
            .x_desc("east (m)")
            .y_desc("north (m)")
            .draw()
            .map_err(e2s)?;
        chart
            .draw_series(LineSeries::new(uav, RED.stroke_width(2)))
            .map_err(e2s)?
            .label("UAV")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        chart
            .draw_series(LineSeries::new(ugv, BLUE.stroke_width(2)))
            .map_err(e2s)?
            .label("UGV marker")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()
            .map_err(e2s)
    })
}

/// Figure 10/11 c, d: the mean distance and velocity errors (UAV minus marker / UGV, north,
/// east and horizontal norm) over time since the UGV's start.
pub fn errors(path: &Path, trials: &[Trial]) -> Result<(), PlotError> {
    save_png(path, |root| {
        let panels = root.split_evenly((2, 1));
        let rows: [(&str, &str, ErrorOf); 2] = [
            ("Mean distance error", "m", Box::new(|s| s.distance_error_m)),
            (
                "Mean velocity error",
                "m/s",
                Box::new(|s| s.velocity_error_m_s),
            ),
        ];
        for (panel, (title, unit, get)) in panels.iter().zip(rows) {
            let north = mean_series(trials, |s| get(s).x);
            let east = mean_series(trials, |s| get(s).y);
            let norm = mean_series(trials, |s| get(s).norm());
            let (xr, yr) = bounds(&[&north, &east, &norm]);
            let mut chart = ChartBuilder::on(panel)
                .caption(title, ("sans-serif", 20))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(xr, yr)
                .map_err(e2s)?;
            chart
                .configure_mesh()
                .x_desc("time since the UGV started (s)")
                .y_desc(unit)
                .draw()
                .map_err(e2s)?;
            for (series, colour, label) in [
                (north, RED, "north"),
                (east, BLUE, "east"),
                (norm, BLACK, "horizontal norm"),
            ] {
                chart
                    .draw_series(LineSeries::new(series, colour.stroke_width(2)))
                    .map_err(e2s)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
            }
            chart
                .configure_series_labels()
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()
                .map_err(e2s)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::Sample;
    use nalgebra::{Vector2, Vector3};
    use sitl::world::{EndReason, EpisodeEnd, Outcome};

    #[test]
    fn the_font_parses_and_the_three_figures_are_written() {
        assert!(register_font("test", FontStyle::Normal, FONT).is_ok());
        let samples = (0..20)
            .map(|k| Sample {
                t_s: k as f64 * 0.1,
                uav_ned_m: Vector3::new(k as f64 * 0.1, 0.0, -3.0),
                marker_ned_m: Vector3::new(1.5 + k as f64 * 0.06, 0.0, -0.4),
                distance_error_m: Vector2::new(1.0 - k as f64 * 0.05, 0.0),
                velocity_error_m_s: Vector2::new(0.1, 0.0),
            })
            .collect();
        let trials = [Trial {
            index: 0,
            seed: 0,
            end: EpisodeEnd {
                outcome: Outcome::Success,
                reason: EndReason::LandedOnMarker,
                landing_distance_m: 0.1,
                t_s: 2.0,
            },
            samples,
            landing_offset_fr_m: Some([0.1, 0.0]),
        }];
        let dir = std::env::temp_dir().join(format!("train-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        landing_scatter(&dir.join("s.png"), &trials, 0.8).expect("scatter");
        mean_trajectory(&dir.join("t.png"), &trials).expect("trajectory");
        errors(&dir.join("e.png"), &trials).expect("errors");
        for name in ["s.png", "t.png", "e.png"] {
            let image = image::open(dir.join(name)).expect("a PNG").to_rgb8();
            assert_eq!(image.dimensions(), SIZE_PX);
            // Not blank: labels and lines drew dark pixels.
            assert!(
                image.pixels().filter(|p| p.0[0] < 100).count() > 500,
                "{name}"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
        let unwritable = Path::new("/nonexistent-folder/x.png");
        assert!(errors(unwritable, &trials).is_err());
    }
}
