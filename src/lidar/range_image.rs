//! The range image of a sweep, as RangeNet++ and SalsaNext take it: a spherical projection
//! onto an H x W grid of five channels (range, x, y, z, remission).
//!
//! Column from the azimuth (`-atan2(y, x)`, the image's centre straight ahead), row from the
//! elevation within the vertical field of view; points above or below the field of view are
//! clamped to the top or bottom row, as those models were trained. Where several points fall
//! in one pixel the nearest wins; empty pixels are 0 after normalisation.
//!
//! The model labels pixels, so a point that lost its pixel to a nearer one (a fifth of a
//! KITTI sweep) has no label of its own: taking its pixel's would label the wall behind a car
//! as the car. [`RangeImage::resolve_hidden`] gives it instead the vote of the pixels around
//! it whose range is close to its own, as RangeNet++'s k-NN post-processing does; a hidden
//! point with no such pixel is left unresolved rather than guessed.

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

/// How hidden points find their label (`[lidar.hidden_points]`): among the winners of the
/// `window` x `window` pixels around the point's own, the `k` nearest in range vote, if within
/// `cutoff_m` of the point's range. RangeNet++'s defaults (search 5, k 5, cutoff 1 m).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct HiddenPoints {
    /// Off: a hidden point takes its pixel's label (the method before version 2).
    pub vote: bool,
    pub window: usize,
    pub k: usize,
    pub cutoff_m: f32,
}

impl Default for HiddenPoints {
    fn default() -> Self {
        HiddenPoints { vote: true, window: 5, k: 5, cutoff_m: 1.0 }
    }
}

impl HiddenPoints {
    pub fn validate(&self) -> Result<(), crate::setting::InvalidSetting> {
        let invalid =
            |name: &str, rule: &str| crate::setting::InvalidSetting::new(format!("lidar.hidden_points.{name}"), rule);
        if self.window.is_multiple_of(2) || !(1..=15).contains(&self.window) {
            return Err(invalid("window", "must be odd, 1 to 15"));
        }
        if !(1..=64).contains(&self.k) {
            return Err(invalid("k", "must be 1 to 64"));
        }
        if !(self.cutoff_m.is_finite() && self.cutoff_m > 0.0) {
            return Err(invalid("cutoff_m", "must be a positive number of metres"));
        }
        Ok(())
    }
}

impl RangeImage {
    /// Each point's label: its pixel's where it won the pixel, the vote of its neighbours (see
    /// [`HiddenPoints`]) where it is hidden; `None` for a point that projects nowhere or that no
    /// neighbour within the cutoff labels.
    pub fn resolve_hidden(&self, points: &[[f32; 3]], pixel_labels: &[u32], how: &HiddenPoints) -> Vec<Option<u32>> {
        let (height, width) = (self.spec.height, self.spec.width);
        let range_of = |p: &[f32; 3]| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        // Channel 0 holds each pixel's winning range.
        let pixel_range = &self.channels[..height * width];
        let half = (how.window / 2) as isize;
        let mut near: Vec<(f32, u32)> = Vec::with_capacity(how.window * how.window);
        self.pixel_of_point
            .iter()
            .enumerate()
            .map(|(i, &pixel)| {
                if pixel == u32::MAX {
                    return None;
                }
                let pixel = pixel as usize;
                if !how.vote || self.winner[pixel] == i as u32 {
                    return Some(pixel_labels[pixel]);
                }
                let range = range_of(&points[i]);
                let (row, column) = ((pixel / width) as isize, (pixel % width) as isize);
                near.clear();
                for dr in -half..=half {
                    let r = row + dr;
                    if r < 0 || r >= height as isize {
                        continue;
                    }
                    for dc in -half..=half {
                        // Columns wrap around: the image is a full turn.
                        let c = (column + dc).rem_euclid(width as isize);
                        let at = r as usize * width + c as usize;
                        if self.winner[at] == u32::MAX {
                            continue;
                        }
                        let distance = (pixel_range[at] - range).abs();
                        if distance <= how.cutoff_m {
                            near.push((distance, pixel_labels[at]));
                        }
                    }
                }
                if near.is_empty() {
                    return None;
                }
                if near.len() > how.k {
                    near.select_nth_unstable_by(how.k - 1, |a, b| a.0.total_cmp(&b.0));
                    near.truncate(how.k);
                }
                near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
                // The most votes; among equals, the class of the nearest voter.
                let mut best: Option<(usize, u32)> = None;
                for &(_, label) in near.iter() {
                    let votes = near.iter().filter(|(_, l)| *l == label).count();
                    if best.is_none_or(|(most, _)| votes > most) {
                        best = Some((votes, label));
                    }
                }
                best.map(|(_, label)| label)
            })
            .collect()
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
    fn nearest_point_wins_and_a_hidden_point_without_neighbours_is_unresolved() {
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
        // Voting: the hidden point (10 m, behind the winner at 5 m) has no neighbour within 1 m.
        let off = HiddenPoints { vote: false, ..HiddenPoints::default() };
        assert_eq!(image.resolve_hidden(&points, &labels, &off), vec![Some(7), Some(7), Some(0)]);
        assert_eq!(image.resolve_hidden(&points, &labels, &HiddenPoints::default()), vec![None, Some(7), Some(0)]);
    }

    #[test]
    fn a_hidden_point_takes_the_vote_of_neighbours_at_its_range() {
        // A car at 10 m in front of a wall at 20 m; one wall point shares a car pixel.
        let spec = RangeImageSpec { height: 8, width: 64, fov_up_deg: 10.0, fov_down_deg: -10.0 };
        let mut points = Vec::new();
        let yaw = |column: f64| -(column + 0.5 - 32.0) / 32.0 * std::f64::consts::PI;
        let at = |range: f64, column: f64| {
            let a = yaw(column);
            [(range * a.cos()) as f32, (range * a.sin()) as f32, 0.0_f32]
        };
        for column in 28..36 {
            points.push(at(20.0, f64::from(column))); // the wall
        }
        for column in 31..33 {
            points.push(at(10.0, f64::from(column))); // the car, winning columns 31 and 32
        }
        points.push(at(20.3, 31.2)); // a wall point in column 31, hidden by the car
        let image = spec.project(&points, None, 0.0);
        let hidden = points.len() - 1;
        let car_pixel = image.pixel_of_point[hidden] as usize;
        assert_ne!(image.winner[car_pixel], hidden as u32, "the car wins the pixel");
        let mut labels = vec![0_u32; 8 * 64];
        labels[car_pixel] = 1;
        labels[car_pixel + 1] = 1;
        let voted = image.resolve_hidden(&points, &labels, &HiddenPoints::default());
        assert_eq!(voted[hidden], Some(0), "the wall's own class, from the wall pixels beside it");
        let pixel = image.resolve_hidden(&points, &labels, &HiddenPoints { vote: false, ..HiddenPoints::default() });
        assert_eq!(pixel[hidden], Some(1), "without the vote it is the car");
        // A window of 1 sees only its own pixel, whose winner is 10 m nearer: unresolved.
        let alone = HiddenPoints { window: 1, ..HiddenPoints::default() };
        assert_eq!(image.resolve_hidden(&points, &labels, &alone)[hidden], None);
        let refused = HiddenPoints { window: 4, ..HiddenPoints::default() }.validate().unwrap_err();
        assert_eq!(refused.to_string(), "lidar.hidden_points.window must be odd, 1 to 15");
        let refused = HiddenPoints { cutoff_m: 0.0, ..HiddenPoints::default() }.validate().unwrap_err();
        assert_eq!(refused.key, "lidar.hidden_points.cutoff_m");
        assert!(HiddenPoints::default().validate().is_ok());
    }
}
