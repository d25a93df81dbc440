//! The camera method's counting: every point of a sweep is projected into the cameras
//! calibrated with its LiDAR, and a point in a camera's view takes the class its image-stage
//! class map has there. Points behind every camera or outside every image are not counted.
//! Where cameras overlap, a point counts once, for the first camera that sees it (the
//! caller orders them nearest in time first).

use std::collections::BTreeMap;

use crate::lidar::calibration::KittiCalibration;
use crate::vision::ClassMap;

/// One camera frame that can label points.
#[derive(Debug, Clone, Copy)]
pub struct CameraLabeller<'a> {
    pub calibration: &'a KittiCalibration,
    pub map: &'a ClassMap,
}

/// What the cameras saw of a sweep.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CameraCount {
    /// Points in view of at least one camera.
    pub in_view: u64,
    /// In-view points on dynamic classes.
    pub dynamic: u64,
    /// In-view points per camera (counted once, for the first camera).
    pub per_camera: Vec<u64>,
    /// In-view points per class id; points with no class (background) are in `unlabelled`.
    pub per_class: BTreeMap<u32, u64>,
    pub unlabelled: u64,
}

/// Counts a sweep's points through `cameras`.
pub fn count_through_cameras(
    points: &[[f32; 3]],
    cameras: &[CameraLabeller<'_>],
    is_dynamic: impl Fn(u32) -> bool,
) -> CameraCount {
    let mut count = CameraCount { per_camera: vec![0; cameras.len()], ..CameraCount::default() };
    for point in points {
        let point = point.map(f64::from);
        let seen = cameras.iter().enumerate().find_map(|(i, camera)| {
            camera
                .calibration
                .project(point, camera.map.width, camera.map.height)
                .map(|at| (i, camera.map.class_at(at.u, at.v)))
        });
        let Some((camera, class)) = seen else { continue };
        count.in_view += 1;
        count.per_camera[camera] += 1;
        match class {
            Some(class) => {
                *count.per_class.entry(class).or_default() += 1;
                if is_dynamic(class) {
                    count.dynamic += 1;
                }
            }
            None => count.unlabelled += 1,
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::coverage::PixelBox;

    /// Velodyne x forward, y left, z up, seen by a pinhole at the origin looking forward
    /// (f = 100 px, principal point at the centre of a 100 x 80 image).
    fn forward_camera() -> KittiCalibration {
        KittiCalibration::from_matrices(
            [[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
            [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]],
            None,
        )
        .unwrap()
    }

    #[test]
    fn points_take_the_class_where_they_fall_and_out_of_view_points_do_not_count() {
        let calibration = forward_camera();
        let mut map = ClassMap::new(100, 80);
        // A box over the image's left half (u < 50): class 3, dynamic.
        map.set_boxes(&[PixelBox { x0: 0.0, y0: 0.0, x1: 50.0, y1: 80.0, score: 0.9, class: 3 }]);
        let points = [
            [10.0, 1.0, 0.0],  // u = 40: in the box
            [10.0, -1.0, 0.0], // u = 60: background
            [-10.0, 0.0, 0.0], // behind the camera
            [10.0, 6.0, 0.0],  // u = -10: left of the image
            [10.0, 0.05, 0.0], // u = 49.5: pixel 49, centre 49.5 < 50: in the box
        ];
        let count =
            count_through_cameras(&points, &[CameraLabeller { calibration: &calibration, map: &map }], |c| c == 3);
        assert_eq!(count.in_view, 3);
        assert_eq!(count.dynamic, 2);
        assert_eq!(count.unlabelled, 1);
        assert_eq!(count.per_class, BTreeMap::from([(3, 2)]));
        assert_eq!(count.per_camera, vec![3]);
    }

    #[test]
    fn overlapping_cameras_count_a_point_once() {
        let calibration = forward_camera();
        let mut dynamic = ClassMap::new(100, 80);
        dynamic.set_boxes(&[PixelBox { x0: 0.0, y0: 0.0, x1: 100.0, y1: 80.0, score: 0.9, class: 1 }]);
        let empty = ClassMap::new(100, 80);
        let points = [[10.0, 0.0, 0.0], [20.0, 0.5, 0.5]];
        let first = CameraLabeller { calibration: &calibration, map: &empty };
        let second = CameraLabeller { calibration: &calibration, map: &dynamic };
        let count = count_through_cameras(&points, &[first, second], |_| true);
        assert_eq!((count.in_view, count.dynamic, count.per_camera.clone()), (2, 0, vec![2, 0]));
        let count = count_through_cameras(&points, &[second, first], |_| true);
        assert_eq!((count.in_view, count.dynamic, count.per_camera), (2, 2, vec![2, 0]));
    }
}
