//! LiDAR/camera calibrations (`drivemeta calibration add|list|remove`) and what the LiDAR
//! stage's camera method reads for a sweep: the calibrated cameras, the camera frame nearest
//! in time for each, and that frame's image-stage result with its class map.

use sqlx::Row;

use super::{Catalogue, now_text};
use crate::lidar::calibration::KittiCalibration;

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

/// A camera frame that can label a sweep, and the state of its image-stage result.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraView {
    pub camera_sensor: String,
    pub calibration_pk: i64,
    pub calibration: KittiCalibration,
    /// The camera frame nearest in time, within the allowed offset; `None`: there is none.
    pub frame: Option<CameraFrame>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    pub frame_id: i64,
    /// Camera time minus sweep time.
    pub offset_ns: i64,
    pub image: ImageResult,
}

/// The image stage's result for a camera frame.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageResult {
    /// No image row yet.
    Missing,
    /// A row from another model than the one configured now.
    OtherModel {
        sha256: String,
    },
    Blank,
    /// A row without a class map (`[image] class_maps` was off for this sensor).
    NoClassMap,
    ClassMap(Vec<u8>),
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
        let mut transaction = self.pool().begin().await.map_err(|e| self.sql_error(e))?;
        let existing: Option<String> = sqlx::query_scalar(
            "SELECT calibration FROM calibrations WHERE trip_id = ? AND lidar_sensor = ? AND camera_sensor = ?",
        )
        .bind(trip)
        .bind(lidar_sensor)
        .bind(camera_sensor)
        .fetch_optional(&mut *transaction)
        .await
        .map_err(|e| self.sql_error(e))?;
        let change = match existing {
            Some(old) if serde_json::from_str::<KittiCalibration>(&old).ok().as_ref() == Some(calibration) => {
                return Ok(CalibrationChange::Unchanged);
            }
            Some(_) => {
                let cleared = sqlx::query(CLEAR_CAMERA_RESULTS)
                    .bind(lidar_sensor)
                    .bind(trip)
                    .execute(&mut *transaction)
                    .await
                    .map_err(|e| self.sql_error(e))?
                    .rows_affected();
                CalibrationChange::Replaced { cleared }
            }
            None => CalibrationChange::Added,
        };
        sqlx::query(
            "INSERT INTO calibrations (trip_id, lidar_sensor, camera_sensor, calibration, source, added_at)
             VALUES (?, ?, ?, ?, ?, ?)
             ON CONFLICT (trip_id, lidar_sensor, camera_sensor) DO UPDATE SET
                 calibration = excluded.calibration, source = excluded.source, added_at = excluded.added_at",
        )
        .bind(trip)
        .bind(lidar_sensor)
        .bind(camera_sensor)
        .bind(&json)
        .bind(source)
        .bind(now_text())
        .execute(&mut *transaction)
        .await
        .map_err(|e| self.sql_error(e))?;
        transaction.commit().await.map_err(|e| self.sql_error(e))?;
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
        let mut transaction = self.pool().begin().await.map_err(|e| self.sql_error(e))?;
        let removed =
            sqlx::query("DELETE FROM calibrations WHERE trip_id = ? AND lidar_sensor = ? AND camera_sensor = ?")
                .bind(trip)
                .bind(lidar_sensor)
                .bind(camera_sensor)
                .execute(&mut *transaction)
                .await
                .map_err(|e| self.sql_error(e))?
                .rows_affected();
        if removed == 0 {
            return Ok(None);
        }
        let cleared = sqlx::query(CLEAR_CAMERA_RESULTS)
            .bind(lidar_sensor)
            .bind(trip)
            .execute(&mut *transaction)
            .await
            .map_err(|e| self.sql_error(e))?
            .rows_affected();
        transaction.commit().await.map_err(|e| self.sql_error(e))?;
        Ok(Some(cleared))
    }

    /// Every calibration, by LiDAR, camera and trip.
    pub async fn calibrations(&self) -> anyhow::Result<Vec<StoredCalibration>> {
        let rows = sqlx::query(
            "SELECT calibration_pk, trip_id, lidar_sensor, camera_sensor, calibration, source, added_at
             FROM calibrations ORDER BY lidar_sensor, camera_sensor, trip_id",
        )
        .fetch_all(self.pool())
        .await
        .map_err(|e| self.sql_error(e))?;
        rows.iter()
            .map(|row| {
                let trip: String = row.get(1);
                Ok(StoredCalibration {
                    calibration_pk: row.get(0),
                    trip_id: (!trip.is_empty()).then_some(trip),
                    lidar_sensor: row.get(2),
                    camera_sensor: row.get(3),
                    calibration: stored(row.get(4), row.get(0))?,
                    source: row.get(5),
                    added_at: row.get(6),
                })
            })
            .collect()
    }

    /// For one sweep: each camera calibrated with its LiDAR sensor (the trip's own
    /// calibration first, else the every-trip one), with the camera's frame nearest in time
    /// within `max_offset_ns` (the earlier on a tie) and that frame's image result as
    /// `model_sha256` gives it.
    pub async fn camera_views(
        &self,
        lidar_frame_id: i64,
        max_offset_ns: i64,
        model_sha256: &str,
    ) -> anyhow::Result<Vec<CameraView>> {
        let mut connection = self.pool().acquire().await.map_err(|e| self.sql_error(e))?;
        let cameras = sqlx::query(
            "SELECT c.calibration_pk, c.camera_sensor, c.calibration, f.trip_pk, f.time_ns, cs.sensor_pk
             FROM frames f
             JOIN trips t ON t.trip_pk = f.trip_pk
             JOIN sensors s ON s.sensor_pk = f.sensor_pk
             JOIN calibrations c ON c.lidar_sensor = s.name
                 AND (c.trip_id = t.trip_id OR (c.trip_id = '' AND NOT EXISTS (
                     SELECT 1 FROM calibrations own WHERE own.trip_id = t.trip_id
                        AND own.lidar_sensor = c.lidar_sensor AND own.camera_sensor = c.camera_sensor)))
             LEFT JOIN sensors cs ON cs.name = c.camera_sensor
             WHERE f.frame_id = ?
             ORDER BY c.camera_sensor",
        )
        .bind(lidar_frame_id)
        .fetch_all(&mut *connection)
        .await
        .map_err(|e| self.sql_error(e))?;
        let mut views = Vec::with_capacity(cameras.len());
        for camera in &cameras {
            let calibration_pk: i64 = camera.get(0);
            let (trip_pk, time_ns): (i64, i64) = (camera.get(3), camera.get(4));
            let camera_sensor_pk: Option<i64> = camera.get(5);
            let nearest = match camera_sensor_pk {
                None => None, // no frame of that camera was ever ingested
                Some(sensor_pk) => sqlx::query(
                    "SELECT frame_id, time_ns - ?3 FROM frames
                     WHERE trip_pk = ?1 AND sensor_pk = ?2 AND time_ns BETWEEN ?3 - ?4 AND ?3 + ?4
                     ORDER BY abs(time_ns - ?3), time_ns LIMIT 1",
                )
                .bind(trip_pk)
                .bind(sensor_pk)
                .bind(time_ns)
                .bind(max_offset_ns)
                .fetch_optional(&mut *connection)
                .await
                .map_err(|e| self.sql_error(e))?,
            };
            let frame = match nearest {
                None => None,
                Some(row) => {
                    let frame_id: i64 = row.get(0);
                    let image = sqlx::query("SELECT model_sha256, blank, class_map FROM image WHERE frame_id = ?")
                        .bind(frame_id)
                        .fetch_optional(&mut *connection)
                        .await
                        .map_err(|e| self.sql_error(e))?;
                    let image = match image {
                        None => ImageResult::Missing,
                        Some(image) => {
                            let sha256: String = image.get(0);
                            let map: Option<Vec<u8>> = image.get(2);
                            if sha256 != model_sha256 {
                                ImageResult::OtherModel { sha256 }
                            } else if image.get::<i64, _>(1) != 0 {
                                ImageResult::Blank
                            } else {
                                map.map_or(ImageResult::NoClassMap, ImageResult::ClassMap)
                            }
                        }
                    };
                    Some(CameraFrame { frame_id, offset_ns: row.get(1), image })
                }
            };
            views.push(CameraView {
                camera_sensor: camera.get(1),
                calibration_pk,
                calibration: stored(camera.get(2), calibration_pk)?,
                frame,
            });
        }
        Ok(views)
    }
}

fn stored(json: String, calibration_pk: i64) -> anyhow::Result<KittiCalibration> {
    serde_json::from_str(&json).map_err(|e| {
        anyhow::anyhow!(
            "stored calibration {calibration_pk} is unreadable ({e}); add it again with `drivemeta calibration add`"
        )
    })
}
