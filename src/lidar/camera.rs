//! The camera method's counting: every point of a sweep is projected into the cameras
//! calibrated with its LiDAR, and a point in a camera's view takes the class its image-stage
//! class map has there, once the depth gate ([`depth_gate`](super::depth_gate)) agrees that
//! it lies on the object and not on the ground under it or what is behind it. Points behind
//! every camera or outside every image are not counted. Where cameras overlap, a point counts
//! once, for the first camera that sees it (the caller orders them nearest in time first).
//!
//! Boxes keep their precedence (the higher score first): a point in a static class's box takes
//! that class; a dynamic box takes only the points its gate kept, and a point it set aside goes
//! to the next box holding it, or is counted as gated.

use std::collections::{BTreeMap, HashMap};

use crate::lidar::calibration::KittiCalibration;
use crate::lidar::depth_gate::{BoxRegion, DepthGate, GroundGrid, MaskPoint, ObjectPrior, RegionPoint};
use crate::lidar::depth_gate::{object_in_box, objects_in_mask};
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
    /// In-view points inside a dynamic box or mask that the depth gate set aside: on the
    /// ground, or at another depth than the object's. `per_class`, `unlabelled` and these two
    /// add up to `in_view`.
    pub gated_ground: u64,
    pub gated_depth: u64,
}

/// Where one in-view point landed.
#[derive(Debug, Clone, Copy)]
struct Seen {
    point: u32,
    camera: usize,
    u: f64,
    v: f64,
    depth: f64,
}

/// A dynamic region of one camera's class map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Region {
    Box { camera: usize, index: usize },
    Mask { camera: usize, tile: usize, region: u32 },
}

/// Where one in-view point is counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    Class(u32),
    Unlabelled,
    /// Set aside by the gate: on the ground, or at another depth than the object's.
    OnTheGround,
    OffTheObject,
}

/// Per point, what the gate knows of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GateState {
    /// Not in a dynamic region.
    Outside,
    Ground,
    /// In a dynamic region, off the ground: up to the region's gate.
    Candidate,
}

/// Counts a sweep's points through `cameras`. `dynamic_prior` gives the prior of each dynamic
/// class and `None` for the others.
pub fn count_through_cameras(
    points: &[[f32; 3]],
    cameras: &[CameraLabeller<'_>],
    dynamic_prior: impl Fn(u32) -> Option<ObjectPrior>,
    gate: &DepthGate,
) -> CameraCount {
    let mut count = CameraCount { per_camera: vec![0; cameras.len()], ..CameraCount::default() };
    let seen: Vec<Seen> = points
        .iter()
        .enumerate()
        .filter_map(|(i, point)| {
            let point_f64 = point.map(f64::from);
            cameras.iter().enumerate().find_map(|(camera, labeller)| {
                let at = labeller.calibration.project(point_f64, labeller.map.width, labeller.map.height)?;
                // Sweeps hold at most `limits.max_points` (far below u32::MAX) points.
                Some(Seen { point: i as u32, camera, u: at.u, v: at.v, depth: at.depth })
            })
        })
        .collect();
    let gated = gate.enabled.then(|| Gated::run(points, cameras, &seen, &dynamic_prior, gate));
    for s in &seen {
        count.in_view += 1;
        count.per_camera[s.camera] += 1;
        let map = cameras[s.camera].map;
        let verdict = match &gated {
            None => map.class_at(s.u, s.v).map_or(Verdict::Unlabelled, Verdict::Class),
            Some(gated) => gated.verdict(s, map, &dynamic_prior),
        };
        match verdict {
            Verdict::Class(class) => {
                *count.per_class.entry(class).or_default() += 1;
                if dynamic_prior(class).is_some() {
                    count.dynamic += 1;
                }
            }
            Verdict::Unlabelled => count.unlabelled += 1,
            Verdict::OnTheGround => count.gated_ground += 1,
            Verdict::OffTheObject => count.gated_depth += 1,
        }
    }
    count
}

/// Whether an output pixel has a 4-neighbour outside its region (or the output).
fn on_rim(regions: &[u32], cell: usize, width: usize) -> bool {
    let (x, y) = (cell % width, cell / width);
    let here = regions[cell];
    let neighbours = [
        (x > 0).then(|| cell - 1),
        (x + 1 < width).then(|| cell + 1),
        (y > 0).then(|| cell - width),
        (cell + width < regions.len()).then(|| cell + width),
    ];
    neighbours.iter().any(|n| n.is_none_or(|n| regions[n] != here))
}

/// The gate's verdicts for one sweep.
struct Gated {
    state: Vec<GateState>,
    /// Per dynamic box, the points it kept (sorted).
    kept_by_box: HashMap<(usize, usize), Vec<u32>>,
    /// Per point, whether the mask region it is in kept it.
    kept_by_mask: Vec<bool>,
    /// Per camera and dense tile, the region of each output pixel (for dynamic classes).
    regions: HashMap<(usize, usize), Vec<u32>>,
}

impl Gated {
    fn run(
        points: &[[f32; 3]],
        cameras: &[CameraLabeller<'_>],
        seen: &[Seen],
        dynamic_prior: &impl Fn(u32) -> Option<ObjectPrior>,
        gate: &DepthGate,
    ) -> Gated {
        let mut gated = Gated {
            state: vec![GateState::Outside; points.len()],
            kept_by_box: HashMap::new(),
            kept_by_mask: vec![false; points.len()],
            regions: HashMap::new(),
        };
        // Each dynamic region's points (for masks, with whether they are on its rim).
        let mut members: HashMap<Region, (u32, Vec<MaskPoint>)> = HashMap::new();
        for s in seen {
            let map = cameras[s.camera].map;
            let at = RegionPoint { point: s.point, u: s.u as f32, v: s.v as f32, depth: s.depth as f32 };
            let mut in_a_box = false;
            for index in map.boxes_at(s.u, s.v) {
                in_a_box = true;
                let class = map.box_classes[index];
                if dynamic_prior(class).is_some() {
                    let at = MaskPoint { at, on_rim: false };
                    members.entry(Region::Box { camera: s.camera, index }).or_insert((class, Vec::new())).1.push(at);
                    gated.state[s.point as usize] = GateState::Candidate;
                }
            }
            if in_a_box {
                continue;
            }
            let Some(hit) = map.dense_at(s.u, s.v) else { continue };
            if dynamic_prior(hit.label).is_none() {
                continue;
            }
            let regions = gated
                .regions
                .entry((s.camera, hit.tile))
                .or_insert_with(|| map.dense[hit.tile].regions(|class| dynamic_prior(class).is_some()));
            let tile = &map.dense[hit.tile];
            let on_rim = on_rim(regions, hit.cell, tile.out_width as usize);
            let region = Region::Mask { camera: s.camera, tile: hit.tile, region: regions[hit.cell] };
            members.entry(region).or_insert((hit.label, Vec::new())).1.push(MaskPoint { at, on_rim });
            gated.state[s.point as usize] = GateState::Candidate;
        }
        if members.is_empty() {
            return gated;
        }
        let candidates =
            || gated.state.iter().zip(points).filter(|(state, _)| **state == GateState::Candidate).map(|(_, p)| *p);
        if let Some(ground) = GroundGrid::around(candidates(), points, gate.ground_cell_m) {
            for (state, point) in gated.state.iter_mut().zip(points) {
                if *state == GateState::Candidate && ground.is_ground(*point, gate.ground_clearance_m) {
                    *state = GateState::Ground;
                }
            }
        }
        for (region, (class, mut inside)) in members {
            inside.retain(|p| gated.state[p.at.point as usize] == GateState::Candidate);
            match region {
                Region::Box { camera, index } => {
                    let labeller = &cameras[camera];
                    let bounds = labeller.map.boxes[index];
                    let region = BoxRegion {
                        bounds,
                        frame_height: labeller.map.height,
                        focal_y: labeller.calibration.focal_y().abs(),
                        prior: dynamic_prior(class).expect("regions are of dynamic classes"),
                    };
                    let inside: Vec<RegionPoint> = inside.iter().map(|p| p.at).collect();
                    let mut kept = object_in_box(&inside, &region, gate);
                    kept.sort_unstable();
                    gated.kept_by_box.insert((camera, index), kept);
                }
                Region::Mask { camera, .. } => {
                    let focal = cameras[camera].calibration.focal_y().abs();
                    let link_px = (focal * f64::from(gate.mask_link_mrad) / 1000.0) as f32;
                    for point in objects_in_mask(&inside, link_px, gate) {
                        gated.kept_by_mask[point as usize] = true;
                    }
                }
            }
        }
        gated
    }

    /// Where a seen point is counted.
    fn verdict(&self, s: &Seen, map: &ClassMap, dynamic_prior: &impl Fn(u32) -> Option<ObjectPrior>) -> Verdict {
        let set_aside = if self.state[s.point as usize] == GateState::Ground {
            Verdict::OnTheGround
        } else {
            Verdict::OffTheObject
        };
        let mut in_a_box = false;
        for index in map.boxes_at(s.u, s.v) {
            in_a_box = true;
            let class = map.box_classes[index];
            if dynamic_prior(class).is_none() {
                return Verdict::Class(class);
            }
            let kept =
                self.kept_by_box.get(&(s.camera, index)).is_some_and(|kept| kept.binary_search(&s.point).is_ok());
            if kept {
                return Verdict::Class(class);
            }
        }
        if in_a_box {
            return set_aside;
        }
        match map.dense_at(s.u, s.v) {
            None => Verdict::Unlabelled,
            Some(hit) if dynamic_prior(hit.label).is_none() || self.kept_by_mask[s.point as usize] => {
                Verdict::Class(hit.label)
            }
            Some(_) => set_aside,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::depth_gate::{DEFAULT_GATE, prior_for_class};
    use crate::vision::coverage::PixelBox;

    const UNGATED: &DepthGate = &DepthGate { enabled: false, ..DEFAULT_GATE };

    fn dynamic_if(test: impl Fn(u32) -> bool) -> impl Fn(u32) -> Option<ObjectPrior> {
        move |class| test(class).then(|| prior_for_class("person"))
    }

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
        let labeller = CameraLabeller { calibration: &calibration, map: &map };
        let count = count_through_cameras(&points, &[labeller], dynamic_if(|c| c == 3), UNGATED);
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
        let count = count_through_cameras(&points, &[first, second], dynamic_if(|_| true), UNGATED);
        assert_eq!((count.in_view, count.dynamic, count.per_camera.clone()), (2, 0, vec![2, 0]));
        let count = count_through_cameras(&points, &[second, first], dynamic_if(|_| true), UNGATED);
        assert_eq!((count.in_view, count.dynamic, count.per_camera), (2, 2, vec![2, 0]));
    }

    /// A pinhole with f = 1000 px at the centre of a 1000 x 800 image, velodyne axes as above.
    fn wide_camera() -> KittiCalibration {
        KittiCalibration::from_matrices(
            [[1000.0, 0.0, 500.0, 0.0], [0.0, 1000.0, 400.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
            [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]],
            None,
        )
        .unwrap()
    }

    /// A LiDAR at the origin, 1.7 m above a flat road, casting rays every 2 mrad: a pedestrian
    /// 0.4 m wide and 1.6 m tall 10 m ahead, a wall 20 m ahead, the road between. Each ray
    /// returns its first hit. Returns the points and how many lie on the pedestrian above the
    /// gate's ground clearance (0.2 m).
    fn street() -> (Vec<[f32; 3]>, u64) {
        let mut points = Vec::new();
        let mut on_pedestrian = 0;
        for a in -50..=50 {
            for e in -150..=50 {
                let (ty, tz) = ((a as f64 * 0.002).tan(), (e as f64 * 0.002).tan());
                let at = |x: f64| [x, x * ty, x * tz];
                let [_, y, z] = at(10.0);
                let hit = if y.abs() <= 0.2 && (-1.7..=-0.1).contains(&z) {
                    on_pedestrian += u64::from(z as f32 + 1.7 >= 0.2);
                    at(10.0)
                } else if tz < 0.0 && -1.7 / tz <= 20.0 {
                    at(-1.7 / tz)
                } else {
                    at(20.0)
                };
                points.push(hit.map(|v| v as f32));
            }
        }
        (points, on_pedestrian)
    }

    #[test]
    fn the_gate_keeps_the_pedestrian_and_sets_aside_the_road_and_the_wall_in_its_box() {
        let calibration = wide_camera();
        let (points, on_pedestrian) = street();
        let mut map = ClassMap::new(1000, 800);
        // The pedestrian spans u 480..520, v 410..570; its detection box a little more.
        map.set_boxes(&[PixelBox { x0: 470.0, y0: 400.0, x1: 530.0, y1: 580.0, score: 0.9, class: 3 }]);
        let labeller = CameraLabeller { calibration: &calibration, map: &map };
        let ungated = count_through_cameras(&points, &[labeller], dynamic_if(|c| c == 3), UNGATED);
        let count = count_through_cameras(&points, &[labeller], dynamic_if(|c| c == 3), &DepthGate::default());
        assert_eq!(count.in_view, ungated.in_view);
        assert_eq!(count.dynamic, on_pedestrian, "{count:?}");
        assert!(ungated.dynamic > on_pedestrian + 200, "{ungated:?}");
        assert!(count.gated_ground > 0 && count.gated_depth > 0, "{count:?}");
        assert_eq!(count.dynamic + count.gated_ground + count.gated_depth, ungated.dynamic);
        let total: u64 =
            count.per_class.values().sum::<u64>() + count.unlabelled + count.gated_ground + count.gated_depth;
        assert_eq!(total, count.in_view);
        // A static box ranked above the pedestrian's keeps its points whatever their depth.
        map.set_boxes(&[
            PixelBox { x0: 470.0, y0: 400.0, x1: 530.0, y1: 580.0, score: 0.9, class: 3 },
            PixelBox { x0: 0.0, y0: 0.0, x1: 1000.0, y1: 800.0, score: 0.95, class: 5 },
        ]);
        let labeller = CameraLabeller { calibration: &calibration, map: &map };
        let count = count_through_cameras(&points, &[labeller], dynamic_if(|c| c == 3), &DepthGate::default());
        assert_eq!((count.dynamic, count.per_class.get(&5).copied()), (0, Some(count.in_view)));
    }

    #[test]
    fn the_gate_trims_a_coarse_mask_that_bleeds_onto_the_wall() {
        let calibration = wide_camera();
        let (points, on_pedestrian) = street();
        // A quarter-resolution label map (250 x 200 over the 1000 x 800 frame): the pedestrian's
        // output pixels (columns 120..130, rows 102..143) and a one-pixel rim around them.
        let mut labels = vec![crate::vision::coverage::NO_CLASS; 250 * 200];
        for row in 101..144 {
            for column in 119..131 {
                labels[row * 250 + column] = 3;
            }
        }
        let whole = crate::vision::preprocess::PixelRect { x: 0, y: 0, width: 1000, height: 800 };
        let tile = crate::vision::preprocess::Tile { source: whole, content: whole };
        let mut map = ClassMap::new(1000, 800);
        map.add_label_map(&tile, &labels, 250, 200, (1000, 800));
        let labeller = CameraLabeller { calibration: &calibration, map: &map };
        let ungated = count_through_cameras(&points, &[labeller], dynamic_if(|c| c == 3), UNGATED);
        let count = count_through_cameras(&points, &[labeller], dynamic_if(|c| c == 3), &DepthGate::default());
        assert!(ungated.dynamic > on_pedestrian + 20, "the rim holds wall points: {ungated:?}");
        assert_eq!(count.dynamic, on_pedestrian, "{on_pedestrian} {count:?} {ungated:?}");
        assert_eq!(count.dynamic + count.gated_ground + count.gated_depth, ungated.dynamic);
    }
}
