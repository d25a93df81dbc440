//! The SQL fragments of a [`Selection`] (which frames a stage run works on) that read the
//! same in both dialects: the backends' claim queries are built from them.

use crate::contract::Selection;

impl Selection {
    /// The joins of the needed upstream tables (`n0`, `n1`, ...; a join costs half what a
    /// scalar subquery per frame does), if `with_upstream`.
    pub(super) fn upstream_joins(&self, with_upstream: bool) -> String {
        if !with_upstream {
            return String::new();
        }
        let joins: Vec<String> = (self.table.needs.iter().enumerate())
            .map(|(i, need)| format!("LEFT JOIN {table} n{i} ON n{i}.frame_id = f.frame_id", table = need.table))
            .collect();
        joins.join(" ")
    }

    /// The claimed upstream columns, after the frame's (`, n0.col, ...`; empty without).
    pub(super) fn upstream_columns(&self) -> String {
        if !self.with_upstream {
            return String::new();
        }
        (self.table.needs.iter().enumerate()).map(|(i, need)| format!(", n{i}.{}", need.column)).collect()
    }

    /// How many upstream columns a claimed row carries.
    pub(super) fn upstream_count(&self) -> usize {
        if self.with_upstream { self.table.needs.len() } else { 0 }
    }

    /// `AND <trip_key> IN (...)` where the run is restricted to some trips, else nothing.
    /// `trip_key` is how the dialect's claims write `f.trip_pk` (SQLite's adds a planner hint).
    pub(super) fn trips_sql(&self, trip_key: &str) -> String {
        if self.trip_keys.is_empty() {
            return String::new();
        }
        let keys: Vec<String> = self.trip_keys.iter().map(i64::to_string).collect();
        format!("AND {trip_key} IN ({})", keys.join(", "))
    }

    /// The selected kinds as a list of SQL literals (`'image', 'lidar'`).
    pub(super) fn kinds_sql(&self) -> String {
        let kinds: Vec<String> = self.kinds.iter().map(|k| format!("'{}'", k.as_str())).collect();
        kinds.join(", ")
    }
}
