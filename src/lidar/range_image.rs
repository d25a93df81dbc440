//! The range image of a sweep, as RangeNet++ and SalsaNext take it: a spherical projection
//! onto an H x W grid of five channels (range, x, y, z, remission).
//!
//! Column from the azimuth (`-atan2(y, x)`, the image's centre straight ahead), row from the
//! elevation within the vertical field of view; points above or below the field of view are
//! clamped to the top or bottom row, as those models were trained. Where several points fall
//! in one pixel the nearest wins, and every point takes its pixel's label, so a hidden point
//! is labelled as whatever hides it. Empty pixels are 0 after normalisation.

/// The grid and field of view (the HDL-64E's by default).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct RangeImageSpec {
    pub height: usize,
    pub width: usize,
    /// Upper edge of the vertical field of view, degrees above the horizontal.
    pub fov_up_deg: f64,
    /// Lower edge, degrees (negative: below the horizontal).
    pub fov_down_deg: f64,
}

impl Default for RangeImageSpec {
    fn default() -> Self {
        RangeImageSpec { height: 64, width: 2048, fov_up_deg: 3.0, fov_down_deg: -25.0 }
    }
}

/// A projected sweep: the model input and where each point landed.
#[derive(Debug, Clone)]
pub struct RangeImage {
    pub spec: RangeImageSpec,
    /// Channel-major `[5, H, W]`: range, x, y, z, remission; raw (not normalised) values,
    /// `None`-pixels hold [`EMPTY`].
    pub channels: Vec<f32>,
    /// Per pixel, the point that won it (`u32::MAX`: none).
    pub winner: Vec<u32>,
    /// Per point, its pixel (`row * W + column`).
    pub pixel_of_point: Vec<u32>,
}

/// The raw value of an empty pixel in every channel (RangeNet++'s -1).
pub const EMPTY: f32 = -1.0;

impl RangeImageSpec {
    /// The pixel `(row, column)` a point projects to; `None` for a point at the origin.
    pub fn pixel(&self, point: [f32; 3]) -> Option<(usize, usize)> {
        let [x, y, z] = point.map(f64::from);
        let range = (x * x + y * y + z * z).sqrt();
        if range == 0.0 {
            return None;
        }
        let (up, down) = (self.fov_up_deg.to_radians(), self.fov_down_deg.to_radians());
        let yaw = -y.atan2(x);
        let pitch = (z / range).asin();
        let column = 0.5 * (yaw / std::f64::consts::PI + 1.0) * self.width as f64;
        let row = (1.0 - (pitch - down) / (up - down)) * self.height as f64;
        let clamp = |v: f64, n: usize| (v.floor().max(0.0) as usize).min(n - 1);
        Some((clamp(row, self.height), clamp(column, self.width)))
    }

    /// Projects a sweep; `remission` per point, or `fill` for every point where the sweep
    /// has none (PCD `x y z`, as the card says).
    pub fn project(&self, points: &[[f32; 3]], remission: Option<&[f32]>, fill: f32) -> RangeImage {
        let pixels = self.height * self.width;
        let mut channels = vec![EMPTY; 5 * pixels];
        let mut winner = vec![u32::MAX; pixels];
        let mut best_range = vec![f32::INFINITY; pixels];
        let mut pixel_of_point = vec![u32::MAX; points.len()];
        for (i, &point) in points.iter().enumerate() {
            let Some((row, column)) = self.pixel(point) else { continue };
            let pixel = row * self.width + column;
            pixel_of_point[i] = pixel as u32;
            let range = (point[0] * point[0] + point[1] * point[1] + point[2] * point[2]).sqrt();
            // Nearest wins; among equals the later point, as RangeNet++'s depth-sorted write.
            if range <= best_range[pixel] {
                best_range[pixel] = range;
                winner[pixel] = i as u32;
                let values = [range, point[0], point[1], point[2], remission.map_or(fill, |r| r[i])];
                for (channel, value) in values.into_iter().enumerate() {
                    channels[channel * pixels + pixel] = value;
                }
            }
        }
        RangeImage { spec: *self, channels, winner, pixel_of_point }
    }
}

impl RangeImage {
    /// The model input: `(value - mean) / std` per channel, 0 in empty pixels.
    pub fn normalised(&self, means: &[f32; 5], stds: &[f32; 5]) -> Vec<f32> {
        let pixels = self.winner.len();
        let mut out = vec![0.0; self.channels.len()];
        for channel in 0..5 {
            for pixel in 0..pixels {
                if self.winner[pixel] != u32::MAX {
                    let at = channel * pixels + pixel;
                    out[at] = (self.channels[at] - means[channel]) / stds[channel];
                }
            }
        }
        out
    }

    /// How many points take each class (`classes` of them) from the pixels' labels; points
    /// that project nowhere are not counted.
    pub fn class_counts(&self, pixel_labels: &[u32], classes: usize) -> Vec<u64> {
        let mut counts = vec![0_u64; classes];
        for label in self.point_labels(pixel_labels).flatten() {
            counts[label as usize] += 1;
        }
        counts
    }

    /// Each point's label from its pixel's label; `None` for a point that projects nowhere
    /// (at the origin).
    pub fn point_labels<'a>(&'a self, pixel_labels: &'a [u32]) -> impl Iterator<Item = Option<u32>> + 'a {
        self.pixel_of_point.iter().map(move |&pixel| (pixel != u32::MAX).then(|| pixel_labels[pixel as usize]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: RangeImageSpec = RangeImageSpec { height: 64, width: 2048, fov_up_deg: 3.0, fov_down_deg: -25.0 };

    #[test]
    fn straight_ahead_lands_mid_width_at_its_elevation() {
        // Azimuth 0 is the middle column; 0 degrees elevation is 3/28 of the way down.
        assert_eq!(SPEC.pixel([10.0, 0.0, 0.0]), Some(((3.0 / 28.0 * 64.0) as usize, 1024)));
        // To the left (+y) is left of centre: -atan2 puts +90 degrees at a quarter width.
        assert_eq!(SPEC.pixel([0.0, 10.0, 0.0]).unwrap().1, 512);
        // Behind wraps to the edges.
        assert_eq!(SPEC.pixel([-10.0, -0.001, 0.0]).unwrap().1, 2047);
        assert_eq!(SPEC.pixel([-10.0, 0.001, 0.0]).unwrap().1, 0);
        // Out of the field of view clamps to the first or last row.
        assert_eq!(SPEC.pixel([1.0, 0.0, 5.0]).unwrap().0, 0);
        assert_eq!(SPEC.pixel([1.0, 0.0, -5.0]).unwrap().0, 63);
        assert_eq!(SPEC.pixel([0.0, 0.0, 0.0]), None);
    }

    #[test]
    fn nearest_point_wins_and_hidden_points_share_its_label() {
        let spec = RangeImageSpec { height: 4, width: 8, fov_up_deg: 10.0, fov_down_deg: -10.0 };
        let points = [[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 7.0, 0.0]];
        let image = spec.project(&points, None, 0.5);
        let ahead = image.pixel_of_point[0] as usize;
        assert_eq!(image.pixel_of_point[1] as usize, ahead);
        assert_eq!(image.winner[ahead], 1);
        let pixels = 32;
        assert_eq!(image.channels[ahead], 5.0);
        assert_eq!(image.channels[4 * pixels + ahead], 0.5, "filled remission");
        assert_eq!(image.winner.iter().filter(|&&w| w != u32::MAX).count(), 2);
        let mut labels = vec![0; pixels];
        labels[ahead] = 7;
        let got: Vec<Option<u32>> = image.point_labels(&labels).collect();
        assert_eq!(got, vec![Some(7), Some(7), Some(0)]);
        let input = image.normalised(&[1.0; 5], &[2.0; 5]);
        assert_eq!(input[ahead], 2.0);
        assert_eq!(input[(ahead + 1) % pixels], 0.0, "empty pixels are 0");
    }
}
