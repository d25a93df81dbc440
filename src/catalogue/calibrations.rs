//! LiDAR/camera calibrations (`drivemeta calibration add|list|remove`) and what the LiDAR
//! stage's camera method reads for a batch of sweeps: the calibrated cameras, the camera
//! frame nearest in time for each, and that frame's image-stage result with its class map. The SQL reads
//! the same on SQLite and PostgreSQL (placeholders aside), so it is written once.

use std::collections::HashMap;

use super::sql::{Row, params};
use super::{Catalogue, now_text};
use crate::lidar::calibration::KittiCalibration;
use crate::lidar::camera_views::{CameraFrame, CameraView, CameraViewSource, ImageResult};

/// A stored calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredCalibration {
    pub calibration_pk: i64,
    /// `None`: for every trip without a calibration of its own.
    pub trip_id: Option<String>,
    pub lidar_sensor: String,
    pub camera_sensor: String,
    pub calibration: KittiCalibration,
    pub source: String,
    pub added_at: String,
}

/// What adding a calibration did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CalibrationChange {
    Added,
    /// The same matrices were already stored.
    Unchanged,
    /// Different matrices replaced the stored ones; `cleared` camera-method LiDAR results
    /// that may have used them were deleted, so the next run redoes them.
    Replaced {
        cleared: u64,
    },
}

/// Deletes the camera-method LiDAR results of `lidar_sensor`'s sweeps in `trip` (every trip
/// for `None`) that a calibration change may have touched.
const CLEAR_CAMERA_RESULTS: &str = "DELETE FROM lidar WHERE method = 'camera' AND frame_id IN (
     SELECT f.frame_id FROM frames f
     JOIN sensors s ON s.sensor_pk = f.sensor_pk
     JOIN trips t ON t.trip_pk = f.trip_pk
     WHERE s.name = ?1 AND (?2 = '' OR t.trip_id = ?2))";

impl Catalogue {
    /// Stores the calibration of a LiDAR/camera pair, for one trip or (`trip = None`) every
    /// trip without its own. Replacing different matrices clears the results they may have
    /// given.
    pub async fn add_calibration(
        &self,
        trip: Option<&str>,
        lidar_sensor: &str,
        camera_sensor: &str,
        calibration: &KittiCalibration,
        source: &str,
    ) -> anyhow::Result<CalibrationChange> {
        let trip = trip.unwrap_or("");
        let json = serde_json::to_string(calibration).expect("a calibration serialises");
        let sql = |e| self.sql_error(e);
        let mut transaction = self.sql().begin("drivemeta calibrations").await.map_err(sql)?;
        let existing = transaction
            .fetch_all(
                "SELECT calibration FROM calibrations WHERE trip_id = ? AND lidar_sensor = ? AND camera_sensor = ?",
                &params![trip, lidar_sensor, camera_sensor],
            )
            .await
            .map_err(sql)?
            .first()
            .map(|row| row.text(0))
            .transpose()
            .map_err(sql)?;
        let change = match existing {
            Some(old) if serde_json::from_str::<KittiCalibration>(&old).ok().as_ref() == Some(calibration) => {
                return Ok(CalibrationChange::Unchanged);
            }
            Some(_) => {
                let cleared =
                    transaction.execute(CLEAR_CAMERA_RESULTS, &params![lidar_sensor, trip]).await.map_err(sql)?;
                CalibrationChange::Replaced { cleared }
            }
            None => CalibrationChange::Added,
        };
        transaction
            .execute(
                "INSERT INTO calibrations (trip_id, lidar_sensor, camera_sensor, calibration, source, added_at)
                 VALUES (?, ?, ?, ?, ?, ?)
                 ON CONFLICT (trip_id, lidar_sensor, camera_sensor) DO UPDATE SET
                     calibration = excluded.calibration, source = excluded.source, added_at = excluded.added_at",
                &params![trip, lidar_sensor, camera_sensor, &json, source, &now_text()],
            )
            .await
            .map_err(sql)?;
        transaction.commit().await.map_err(sql)?;
        Ok(change)
    }

    /// Removes a calibration and the camera-method results that may have used it; `None`
    /// when there was none.
    pub async fn remove_calibration(
        &self,
        trip: Option<&str>,
        lidar_sensor: &str,
        camera_sensor: &str,
    ) -> anyhow::Result<Option<u64>> {
        let trip = trip.unwrap_or("");
        let sql = |e| self.sql_error(e);
        let mut transaction = self.sql().begin("drivemeta calibrations").await.map_err(sql)?;
        let removed = transaction
            .execute(
                "DELETE FROM calibrations WHERE trip_id = ? AND lidar_sensor = ? AND camera_sensor = ?",
                &params![trip, lidar_sensor, camera_sensor],
            )
            .await
            .map_err(sql)?;
        if removed == 0 {
            return Ok(None);
        }
        let cleared = transaction.execute(CLEAR_CAMERA_RESULTS, &params![lidar_sensor, trip]).await.map_err(sql)?;
        transaction.commit().await.map_err(sql)?;
        Ok(Some(cleared))
    }

    /// Every calibration, by LiDAR, camera and trip.
    pub async fn calibrations(&self) -> anyhow::Result<Vec<StoredCalibration>> {
        let rows = self
            .sql()
            .fetch_all(
                "SELECT calibration_pk, trip_id, lidar_sensor, camera_sensor, calibration, source, added_at
                 FROM calibrations ORDER BY lidar_sensor, camera_sensor, trip_id",
                &[],
            )
            .await
            .map_err(|e| self.sql_error(e))?;
        rows.iter()
            .map(|row| {
                let trip = row.text(1)?;
                let calibration_pk = row.integer(0)?;
                Ok(StoredCalibration {
                    calibration_pk,
                    trip_id: (!trip.is_empty()).then_some(trip),
                    lidar_sensor: row.text(2)?,
                    camera_sensor: row.text(3)?,
                    calibration: stored(row.text(4)?, calibration_pk)?,
                    source: row.text(5)?,
                    added_at: row.text(6)?,
                })
            })
            .collect()
    }

    /// For each of a batch of sweeps, in their order: each camera calibrated with its LiDAR
    /// sensor (the trip's own calibration first, else the every-trip one, by camera name),
    /// with the camera's frame nearest in time within `max_offset_ns` (the earlier on a tie)
    /// and that frame's image result as `model_sha256` gives it. A sweep that is not in the
    /// catalogue has none. One query for the whole batch.
    pub async fn camera_views(
        &self,
        sweeps: &[i64],
        max_offset_ns: i64,
        model_sha256: &str,
    ) -> anyhow::Result<Vec<Vec<CameraView>>> {
        if sweeps.is_empty() {
            return Ok(Vec::new());
        }
        // Frame ids are integers: written into the SQL, the list reads the same in both
        // dialects (SQLite has no array parameter).
        let ids: Vec<String> = sweeps.iter().map(i64::to_string).collect();
        let sql = format!(
            "SELECT v.lidar_frame_id, v.calibration_pk, v.camera_sensor, v.calibration,
                    n.frame_id, n.time_ns - v.time_ns, i.model_sha256, i.blank, i.class_map
             FROM (SELECT f.frame_id AS lidar_frame_id, f.time_ns, c.calibration_pk, c.camera_sensor,
                          c.calibration,
                          (SELECT n.frame_id FROM frames n
                           WHERE n.trip_pk = f.trip_pk AND n.sensor_pk = cs.sensor_pk
                             AND n.time_ns BETWEEN f.time_ns - ?1 AND f.time_ns + ?1
                           ORDER BY abs(n.time_ns - f.time_ns), n.time_ns LIMIT 1) AS nearest
                   FROM frames f
                   JOIN trips t ON t.trip_pk = f.trip_pk
                   JOIN sensors s ON s.sensor_pk = f.sensor_pk
                   JOIN calibrations c ON c.lidar_sensor = s.name
                       AND (c.trip_id = t.trip_id OR (c.trip_id = '' AND NOT EXISTS (
                           SELECT 1 FROM calibrations own WHERE own.trip_id = t.trip_id
                              AND own.lidar_sensor = c.lidar_sensor AND own.camera_sensor = c.camera_sensor)))
                   LEFT JOIN sensors cs ON cs.name = c.camera_sensor
                   WHERE f.frame_id IN ({ids})) v
             LEFT JOIN frames n ON n.frame_id = v.nearest
             LEFT JOIN image i ON i.frame_id = v.nearest
             ORDER BY v.lidar_frame_id, v.camera_sensor",
            ids = ids.join(", "),
        );
        let rows = self.sql().fetch_all(&sql, &params![max_offset_ns]).await.map_err(|e| self.sql_error(e))?;
        let mut by_sweep: HashMap<i64, Vec<CameraView>> = HashMap::new();
        for row in &rows {
            let (sweep, view) = camera_view(row, model_sha256)?;
            by_sweep.entry(sweep).or_default().push(view);
        }
        Ok(sweeps.iter().map(|sweep| by_sweep.remove(sweep).unwrap_or_default()).collect())
    }
}

/// A row of [`Catalogue::camera_views`]: its sweep, and one calibrated camera's view of it.
fn camera_view(row: &Row, model_sha256: &str) -> anyhow::Result<(i64, CameraView)> {
    let calibration_pk = row.integer(1)?;
    let frame = match row.optional_integer(4)? {
        None => None, // no frame of that camera within the offset, or none ingested
        Some(frame_id) => {
            let image = match row.optional_text(6)? {
                None => ImageResult::Missing,
                Some(sha256) if sha256 != model_sha256 => ImageResult::OtherModel { sha256 },
                Some(_) if row.boolean(7)? => ImageResult::Blank,
                Some(_) => row.optional_blob(8)?.map_or(ImageResult::NoClassMap, ImageResult::ClassMap),
            };
            Some(CameraFrame { frame_id, offset_ns: row.integer(5)?, image })
        }
    };
    let view = CameraView {
        camera_sensor: row.text(2)?,
        calibration_pk,
        calibration: stored(row.text(3)?, calibration_pk)?,
        frame,
    };
    Ok((row.integer(0)?, view))
}

fn stored(json: String, calibration_pk: i64) -> anyhow::Result<KittiCalibration> {
    serde_json::from_str(&json).map_err(|e| {
        anyhow::anyhow!(
            "stored calibration {calibration_pk} is unreadable ({e}); add it again with `drivemeta calibration add`"
        )
    })
}

/// The LiDAR stage's camera method reads its views through this, one read per batch.
#[async_trait::async_trait]
impl CameraViewSource for Catalogue {
    async fn camera_views(
        &self,
        sweeps: &[i64],
        max_offset_ns: i64,
        model_sha256: &str,
    ) -> anyhow::Result<Vec<Vec<CameraView>>> {
        Catalogue::camera_views(self, sweeps, max_offset_ns, model_sha256).await
    }

    async fn has_calibrations(&self) -> anyhow::Result<bool> {
        Ok(!self.calibrations().await?.is_empty())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rusqlite::Connection;

    fn calibration(offset: f64) -> KittiCalibration {
        KittiCalibration::from_matrices(
            [[100.0, 0.0, 50.0, offset], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
            [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]],
            None,
        )
        .unwrap()
    }

    /// Two trips; in each a sweep at t = 10 s (frames 1 and 2) and camera frames of `front`
    /// at 9.96, 10.04 and 10.2 s (trip a: 11, 12, 13) and 10.03 s (trip b: 21). Frame 12 has
    /// an image row with a class map, frame 21 a blank one.
    async fn catalogue() -> (tempfile::TempDir, Catalogue) {
        let dir = tempfile::tempdir().unwrap();
        let catalogue = Catalogue::open(&dir.path().join("c.sqlite")).await.unwrap();
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        connection
            .execute_batch(
                "INSERT INTO trips (trip_pk, trip_id, ingested_at) VALUES (1, 'a', 'now'), (2, 'b', 'now');
                 INSERT INTO sensors (sensor_pk, name) VALUES (1, 'velo'), (2, 'front');
                 INSERT INTO frames (frame_id, trip_pk, sensor_pk, time_ns, kind) VALUES
                     (1, 1, 1, 10000000000, 'lidar'), (2, 2, 1, 10000000000, 'lidar'),
                     (11, 1, 2, 9960000000, 'image'), (12, 1, 2, 10040000000, 'image'),
                     (13, 1, 2, 10200000000, 'image'), (21, 2, 2, 10030000000, 'image');",
            )
            .unwrap();
        let run_id = catalogue.begin_run("run", &serde_json::json!({})).await.unwrap();
        let config_id = catalogue.stage_config_id("image", 1, &serde_json::json!({})).await.unwrap();
        assert_eq!((run_id, config_id), (1, 1), "the rows below name them");
        connection
            .execute_batch(
                "INSERT INTO image (frame_id, config_id, run_id, model, model_sha256, blank, class_map)
                 VALUES (12, 1, 1, 'm', 'sha', 0, x'01'), (21, 1, 1, 'm', 'sha', 1, NULL);",
            )
            .unwrap();
        (dir, catalogue)
    }

    #[tokio::test]
    async fn trips_use_their_own_calibration_else_the_shared_one() {
        let (_dir, catalogue) = catalogue().await;
        assert_eq!(catalogue.camera_views(&[1, 2], 50_000_000, "sha").await.unwrap(), [vec![], vec![]]);
        catalogue.add_calibration(None, "velo", "front", &calibration(0.0), "shared").await.unwrap();
        catalogue.add_calibration(Some("b"), "velo", "front", &calibration(5.0), "own").await.unwrap();
        let a = catalogue.camera_views(&[1], 50_000_000, "sha").await.unwrap().remove(0);
        let b = catalogue.camera_views(&[2], 50_000_000, "sha").await.unwrap().remove(0);
        assert_eq!((a.len(), b.len()), (1, 1));
        assert_eq!(a[0].calibration, calibration(0.0));
        assert_eq!(b[0].calibration, calibration(5.0));
        // A batch: each sweep its own views, in the batch's order; a sweep not in the
        // catalogue has none.
        let batch = catalogue.camera_views(&[2, 99, 1], 50_000_000, "sha").await.unwrap();
        assert_eq!(batch, [b.clone(), vec![], a.clone()]);
        // A camera no frame was ingested for is listed without a frame.
        catalogue.add_calibration(None, "velo", "rear", &calibration(0.0), "shared").await.unwrap();
        let a = catalogue.camera_views(&[1], 50_000_000, "sha").await.unwrap().remove(0);
        assert_eq!(
            a.iter().map(|v| (v.camera_sensor.as_str(), v.frame.is_some())).collect::<Vec<_>>(),
            [("front", true), ("rear", false)]
        );
    }

    #[tokio::test]
    async fn the_nearest_camera_frame_within_the_offset_and_its_image_state() {
        let (_dir, catalogue) = catalogue().await;
        catalogue.add_calibration(None, "velo", "front", &calibration(0.0), "shared").await.unwrap();
        let nearest = |views: Vec<CameraView>| views[0].frame.clone();
        // 40 ms either side: a tie, the earlier frame wins; it has no image row yet.
        let tie = nearest(catalogue.camera_views(&[1], 50_000_000, "sha").await.unwrap().remove(0)).unwrap();
        assert_eq!((tie.frame_id, tie.offset_ns, tie.image), (11, -40_000_000, ImageResult::Missing));
        // Too strict an offset: no frame.
        assert_eq!(nearest(catalogue.camera_views(&[1], 30_000_000, "sha").await.unwrap().remove(0)), None);
        // Without frame 11, frame 12 is nearest: its class map, or another model's result.
        Connection::open(catalogue.sqlite_file().unwrap())
            .unwrap()
            .execute("DELETE FROM frames WHERE frame_id = 11", [])
            .unwrap();
        let later = nearest(catalogue.camera_views(&[1], 50_000_000, "sha").await.unwrap().remove(0)).unwrap();
        assert_eq!((later.frame_id, later.image), (12, ImageResult::ClassMap(vec![1])));
        let other = nearest(catalogue.camera_views(&[1], 50_000_000, "new").await.unwrap().remove(0)).unwrap();
        assert_eq!(other.image, ImageResult::OtherModel { sha256: "sha".into() });
        let blank = nearest(catalogue.camera_views(&[2], 50_000_000, "sha").await.unwrap().remove(0)).unwrap();
        assert_eq!((blank.frame_id, blank.image), (21, ImageResult::Blank));
    }

    #[tokio::test]
    async fn replacing_or_removing_a_calibration_clears_the_results_it_gave() {
        let (_dir, catalogue) = catalogue().await;
        let shared = calibration(0.0);
        assert_eq!(
            catalogue.add_calibration(None, "velo", "front", &shared, "f").await.unwrap(),
            CalibrationChange::Added
        );
        assert_eq!(
            catalogue.add_calibration(None, "velo", "front", &shared, "f").await.unwrap(),
            CalibrationChange::Unchanged
        );
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        let insert_results = || {
            connection
                .execute_batch(
                    "INSERT OR REPLACE INTO lidar (frame_id, config_id, run_id, method, points, dynamic_points, sweep_points,
                         class_counts, intensity, model, model_sha256)
                     VALUES (1, 1, 1, 'camera', 1, 0, 1, '{}', 'unused', 'm', 'sha'),
                            (2, 1, 1, 'range-model', 1, 0, 1, '{}', 'file', 'm', 'sha');",
                )
                .unwrap()
        };
        insert_results();
        // Trip b's own calibration touches only trip b's camera results: none.
        catalogue.add_calibration(Some("b"), "velo", "front", &shared, "f").await.unwrap();
        assert_eq!(
            catalogue.add_calibration(Some("b"), "velo", "front", &calibration(1.0), "f").await.unwrap(),
            CalibrationChange::Replaced { cleared: 0 }
        );
        assert_eq!(
            catalogue.add_calibration(None, "velo", "front", &calibration(2.0), "f").await.unwrap(),
            CalibrationChange::Replaced { cleared: 1 }
        );
        let methods: Vec<String> = connection
            .prepare("SELECT method FROM lidar")
            .unwrap()
            .query_map([], |r| r.get(0))
            .unwrap()
            .map(Result::unwrap)
            .collect();
        assert_eq!(methods, ["range-model"], "range-model results do not use calibrations");
        insert_results();
        assert_eq!(catalogue.remove_calibration(None, "velo", "front").await.unwrap(), Some(1));
        assert_eq!(catalogue.remove_calibration(None, "velo", "front").await.unwrap(), None);
        assert_eq!(catalogue.calibrations().await.unwrap().len(), 1, "trip b's own is left");
    }
}
