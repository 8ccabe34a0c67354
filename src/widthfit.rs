//! The peak-width model of chapter 3 from a dataset: a Gaussian fit (eq 3.1–3.3) to every
//! isolated logical peak, then the even quartic of eq 3.4 per family (eq 3.5–3.6), written as
//! the width-model TOML that `suncal estimate --width-model` reads, with a Fig 3.3-style plot.

use crate::detect::Layout;
use crate::estimate::width_model::{fit_quartic, Quartic, WidthModel};
use crate::estimate::{FrameEstimate, Status};
use crate::peakfit::fit_gaussian;
use crate::Sensor;
use thiserror::Error;

/// Why a width model could not be fitted or plotted.
#[derive(Debug, Error)]
pub enum WidthFitError {
    /// Too few isolated peaks, or a singular quartic fit (the message names the family).
    #[error("{0}")]
    Invalid(String),
    /// The plotting backend failed while drawing the width plot.
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
    /// The drawing buffer does not match the image size (a bug).
    #[error("image buffer")]
    Buffer,
    /// The PNG could not be encoded or saved (the message names the file).
    #[error("{file}: {message}")]
    Image { file: String, message: String },
    /// The finished PNG could not be moved into place.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
}

type Result<T> = std::result::Result<T, WidthFitError>;

/// One fitted peak: family (0 = x, 1 = y), which of the pair, model coordinate, fitted sigma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WidthSample {
    pub family: usize,
    pub second: bool,
    /// The family's first-peak position on chip 1's scale (the model's `x`, see width_model).
    pub x: f64,
    /// Where the peak itself lies (pixel coordinate).
    pub m: f64,
    pub sigma: f64,
}

/// Peaks closer than this to another logical peak are left out (their fits would mix) \[px\].
pub const ISOLATION_PX: f64 = 7.0;
/// Half window of each single-peak fit \[px\].
pub const HALF_WINDOW: usize = 4;

/// Width samples from frames (row-major) and their estimates: isolated peaks away from the chip
/// gap and the array ends, each fitted with a Gaussian over a constant background.
pub fn width_samples(sensor: &Sensor, frames: &[f32], estimates: &[FrameEstimate]) -> Vec<WidthSample> {
    let px = sensor.pixels as usize;
    let layout = Layout::new(sensor);
    let mut out = Vec::new();
    for (f, est) in estimates.iter().enumerate() {
        let (Status::Ok, Some(m)) = (est.status, est.m) else { continue };
        let frame: Vec<f64> = frames[f * px..(f + 1) * px].iter().map(|&v| v as f64).collect();
        for k in 0..4 {
            let isolated = (0..4).all(|j| j == k || (m[j] - m[k]).abs() > ISOLATION_PX);
            let c = m[k].round() as isize;
            let (lo, hi) = (c - HALF_WINDOW as isize, c + HALF_WINDOW as isize);
            let straddles = (lo as f64) < layout.edge() && (hi as f64) > layout.edge();
            if !isolated || straddles || lo < 0 || hi >= px as isize {
                continue;
            }
            let Some(g) = fit_gaussian(&frame, lo as usize, hi as usize, true) else { continue };
            if !(g.sigma > 0.2 && g.sigma < 20.0) || (g.centre - m[k]).abs() > 1.0 {
                continue;
            }
            let family = k / 2;
            out.push(WidthSample {
                family,
                second: k % 2 == 1,
                x: layout.u_of_m(family, m[2 * family]),
                m: m[k],
                sigma: g.sigma,
            });
        }
    }
    out
}

/// Fit eq 3.4 to each family's samples.
pub fn fit_width_model(samples: &[WidthSample]) -> Result<WidthModel> {
    let fam = |f: usize| -> Result<Quartic> {
        let pts: Vec<(f64, f64)> = samples.iter().filter(|s| s.family == f).map(|s| (s.x, s.sigma)).collect();
        if pts.len() < 8 {
            return Err(WidthFitError::Invalid(format!(
                "only {} isolated {} peaks could be fitted: the dataset is too small for a width model",
                pts.len(),
                ["x", "y"][f]
            )));
        }
        fit_quartic(&pts)
            .ok_or_else(|| WidthFitError::Invalid(format!("the {} family's quartic fit is singular", ["x", "y"][f])))
    };
    Ok(WidthModel { x: fam(0)?, y: fam(1)? })
}

/// A Fig 3.3-style plot: fitted widths (dots) against the model coordinate, and the fitted
/// curves (lines), written atomically.
pub fn plot_widths(path: &std::path::Path, samples: &[WidthSample], model: &WidthModel, pixels: u32) -> Result<()> {
    use plotters::prelude::*;
    crate::plot::ensure_font();
    let size = (1000u32, 640u32);
    let ymax = samples.iter().map(|s| s.sigma).fold(0.0, f64::max).max(model.x.sigma(0.0).min(5.0)) * 1.1;
    let mut buf = vec![255u8; (size.0 * size.1 * 3) as usize];
    let file = path.display().to_string();
    let err = |e: &dyn std::fmt::Display| {
        WidthFitError::Plot(crate::plot::PlotError::Draw { file: file.clone(), message: e.to_string() })
    };
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption("Peak width by array position (thesis Fig 3.3)", ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..pixels as f64, 0.0..ymax.max(0.5))
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc("first-peak position x [px]")
            .y_desc("Gaussian sigma [px]")
            .draw()
            .map_err(|e| err(&e))?;
        let colours = [crate::plot::PALETTE[0], crate::plot::PALETTE[1]];
        for (f, name) in ["x family", "y family"].iter().enumerate() {
            let c = colours[f];
            let dots =
                samples.iter().filter(|s| s.family == f).map(|s| Circle::new((s.x, s.sigma), 2, c.mix(0.5).filled()));
            chart
                .draw_series(dots)
                .map_err(|e| err(&e))?
                .label(*name)
                .legend(move |(x, y)| Circle::new((x, y), 4, c.filled()));
            let q = *model.family(f);
            let line = (0..=pixels).map(|x| (x as f64, q.sigma(x as f64)));
            chart.draw_series(LineSeries::new(line, c.stroke_width(3))).map_err(|e| err(&e))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    let img = image::RgbImage::from_raw(size.0, size.1, buf).ok_or(WidthFitError::Buffer)?;
    let tmp = crate::io::temp_name(path);
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|e| WidthFitError::Image { file: file.clone(), message: e.to_string() })?;
    std::fs::rename(&tmp, path).map_err(|e| crate::io::IoError::Io { file: file.clone(), error: e })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn too_few_samples_say_which_family() {
        let x: Vec<WidthSample> =
            (0..8).map(|i| WidthSample { family: 0, second: false, x: i as f64 * 10.0, m: 0.0, sigma: 1.2 }).collect();
        let e = fit_width_model(&x).unwrap_err();
        assert!(matches!(e, WidthFitError::Invalid(_)), "{e:?}");
        assert_eq!(
            e.to_string(),
            "only 0 isolated y peaks could be fitted: the dataset is too small for a width model"
        );
    }
}
