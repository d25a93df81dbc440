//! Parquet's floating-point column order, written so that today's readers use the statistics.
//!
//! parquet-rs labels every FLOAT and DOUBLE column with the IEEE 754 total order of
//! PARQUET-2249. Readers that predate that order (pyarrow 26 among them) do not know it and,
//! as the format asks of them, ignore those columns' min/max statistics: no row-group pruning
//! on any real-valued label. For a column without NaN the total order's min and max are the
//! type-defined order's min and max (a zero minimum is written as -0, as the older rules ask),
//! so such columns are relabelled TYPE_DEFINED_ORDER in the footer. A column that holds NaN
//! keeps the IEEE order: an older reader would take its finite bounds and prune row groups
//! whose NaN rows a query matches (parquet-java's reasoning for the new default).
//!
//! The footer is Thrift's compact encoding of `FileMetaData`. In it each column's order is a
//! one-field union whose field is an empty struct: field 1 (`TYPE_ORDER`) or field 2
//! (`IEEE_754_TOTAL_ORDER`). Only that field header changes, one byte of the same length, so
//! every offset in the file stays valid.

use parquet::basic::Type as PhysicalType;
use parquet::file::metadata::ParquetMetaDataReader;

/// Thrift compact types (the low nibble of a field header).
const BOOLEAN_TRUE: u8 = 1;
const BOOLEAN_FALSE: u8 = 2;
const BYTE: u8 = 3;
const I16: u8 = 4;
const I32: u8 = 5;
const I64: u8 = 6;
const DOUBLE: u8 = 7;
const BINARY: u8 = 8;
const LIST: u8 = 9;
const SET: u8 = 10;
const MAP: u8 = 11;
const STRUCT: u8 = 12;

/// `FileMetaData.column_orders`' field id.
const COLUMN_ORDERS: i16 = 7;
/// A `ColumnOrder` union's first field, when it is `IEEE_754_TOTAL_ORDER` (field 2, an empty
/// struct, delta 2 from 0) and when it is `TYPE_ORDER` (field 1, delta 1).
const IEEE_754_HEADER: u8 = (2 << 4) | STRUCT;
const TYPE_ORDER_HEADER: u8 = (1 << 4) | STRUCT;

/// How deep structures may nest; parquet's own footer nests a handful of levels.
const MAX_DEPTH: usize = 32;

/// Where the footer lies in the end of a Parquet file, `tail`: the file ends with the footer,
/// its length (4 bytes, little-endian) and "PAR1". `None` where `tail` does not end so or
/// does not hold the whole footer.
pub fn footer_range(tail: &[u8]) -> Option<std::ops::Range<usize>> {
    let end = tail.len().checked_sub(8).filter(|&end| &tail[end + 4..] == b"PAR1")?;
    let length = u32::from_le_bytes([tail[end], tail[end + 1], tail[end + 2], tail[end + 3]]) as usize;
    Some(end.checked_sub(length)?..end)
}

/// Relabels, in the encoded `footer` (the Thrift `FileMetaData`, without the length and magic
/// that follow it in a file), the floating-point columns that hold no NaN in any row group
/// from the IEEE 754 total order to the type-defined order. Returns how many were relabelled.
pub fn relabel_float_columns(footer: &mut [u8]) -> Result<usize, String> {
    let metadata = ParquetMetaDataReader::decode_metadata(footer).map_err(|e| format!("reading the footer: {e}"))?;
    let schema = metadata.file_metadata().schema_descr();
    let relabel: Vec<bool> = (0..schema.num_columns())
        .map(|column| {
            matches!(schema.column(column).physical_type(), PhysicalType::FLOAT | PhysicalType::DOUBLE)
                && metadata.row_groups().iter().all(|group| {
                    // No statistics, or no NaN count: whether it holds NaN is unknown.
                    group.column(column).statistics().and_then(|s| s.nan_count_opt()) == Some(0)
                })
        })
        .collect();
    let positions = ieee_754_order_headers(footer)?;
    if positions.len() != relabel.len() && !positions.is_empty() {
        return Err(format!("the footer has {} column orders for {} columns", positions.len(), relabel.len()));
    }
    let mut relabelled = 0;
    for (column, position) in positions.into_iter().enumerate() {
        if let Some(at) = position.filter(|_| relabel[column]) {
            footer[at] = TYPE_ORDER_HEADER;
            relabelled += 1;
        }
    }
    Ok(relabelled)
}

/// For each entry of `column_orders`, the position of its field header where that entry is
/// `IEEE_754_TOTAL_ORDER`; empty where the footer has no column orders.
fn ieee_754_order_headers(footer: &[u8]) -> Result<Vec<Option<usize>>, String> {
    let mut reader = Reader { bytes: footer, at: 0 };
    let mut last_id = 0;
    while let Some((id, kind)) = reader.field_header(&mut last_id)? {
        if id != COLUMN_ORDERS || kind != LIST {
            reader.skip(kind, 0)?;
            continue;
        }
        let (count, element) = reader.collection_header()?;
        if element != STRUCT {
            return Err(format!("column_orders holds type {element}, not structs"));
        }
        let mut found = Vec::with_capacity(usize::try_from(count).unwrap_or(0).min(footer.len()));
        for _ in 0..count {
            let header_at = reader.at;
            let mut union_last = 0;
            match reader.field_header(&mut union_last)? {
                Some((2, STRUCT)) if footer[header_at] == IEEE_754_HEADER => {
                    reader.skip(STRUCT, 1)?;
                    found.push(Some(header_at));
                }
                Some((_, kind)) => {
                    reader.skip(kind, 1)?;
                    found.push(None);
                }
                None => return Err("an empty ColumnOrder union".to_string()),
            }
            // The union's stop.
            if reader.field_header(&mut union_last)?.is_some() {
                return Err("a ColumnOrder union with more than one field".to_string());
            }
        }
        return Ok(found);
    }
    Ok(Vec::new())
}

/// A cursor over Thrift compact bytes that skips what it does not need.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn byte(&mut self) -> Result<u8, String> {
        let byte = *self.bytes.get(self.at).ok_or("the footer ends early")?;
        self.at += 1;
        Ok(byte)
    }

    fn advance(&mut self, count: u64) -> Result<(), String> {
        let end = usize::try_from(count).ok().and_then(|n| self.at.checked_add(n));
        match end {
            Some(end) if end <= self.bytes.len() => {
                self.at = end;
                Ok(())
            }
            _ => Err("the footer ends early".to_string()),
        }
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut value = 0u64;
        for shift in (0..70).step_by(7) {
            let byte = self.byte()?;
            value |= u64::from(byte & 0x7f) << shift.min(63);
            if byte & 0x80 == 0 {
                return Ok(value);
            }
        }
        Err("a varint longer than 10 bytes".to_string())
    }

    /// The next field's (id, type), or `None` at the struct's stop.
    fn field_header(&mut self, last_id: &mut i16) -> Result<Option<(i16, u8)>, String> {
        let byte = self.byte()?;
        if byte == 0 {
            return Ok(None);
        }
        let delta = i16::from(byte >> 4);
        let id = if delta == 0 {
            let zigzag = self.varint()?;
            i16::try_from((zigzag >> 1) as i64 ^ -((zigzag & 1) as i64)).map_err(|_| "a field id out of range")?
        } else {
            last_id.checked_add(delta).ok_or("a field id out of range")?
        };
        *last_id = id;
        Ok(Some((id, byte & 0x0f)))
    }

    /// A list's or set's (size, element type).
    fn collection_header(&mut self) -> Result<(u64, u8), String> {
        let byte = self.byte()?;
        let size = match byte >> 4 {
            15 => self.varint()?,
            small => u64::from(small),
        };
        Ok((size, byte & 0x0f))
    }

    /// Skips a field's value of compact type `kind` (a boolean field's value is in its header).
    fn skip(&mut self, kind: u8, depth: usize) -> Result<(), String> {
        if depth > MAX_DEPTH {
            return Err("structures nested too deep".to_string());
        }
        match kind {
            BOOLEAN_TRUE | BOOLEAN_FALSE => Ok(()),
            _ => self.skip_value(kind, depth),
        }
    }

    /// Skips a value of compact type `kind` as it is written inside a collection.
    fn skip_value(&mut self, kind: u8, depth: usize) -> Result<(), String> {
        match kind {
            BOOLEAN_TRUE | BOOLEAN_FALSE | BYTE => self.advance(1),
            I16 | I32 | I64 => self.varint().map(drop),
            DOUBLE => self.advance(8),
            BINARY => {
                let length = self.varint()?;
                self.advance(length)
            }
            LIST | SET => {
                let (count, element) = self.collection_header()?;
                for _ in 0..count {
                    self.skip_value(element, depth + 1)?;
                }
                Ok(())
            }
            MAP => {
                let count = self.varint()?;
                if count > 0 {
                    let types = self.byte()?;
                    for _ in 0..count {
                        self.skip_value(types >> 4, depth + 1)?;
                        self.skip_value(types & 0x0f, depth + 1)?;
                    }
                }
                Ok(())
            }
            STRUCT => {
                let mut last_id = 0;
                while let Some((_, field)) = self.field_header(&mut last_id)? {
                    self.skip(field, depth + 1)?;
                }
                Ok(())
            }
            other => Err(format!("unknown Thrift type {other}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow_array::{ArrayRef, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray};
    use parquet::arrow::ArrowWriter;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::basic::{ColumnOrder, SortOrder};
    use parquet::file::properties::WriterProperties;

    use super::*;

    /// A Parquet file in memory: an integer, a double without NaN, a double with NaN in its
    /// second row group only, a text and a float column; row groups of 2 rows.
    fn parquet_file() -> Vec<u8> {
        let batch = RecordBatch::try_from_iter([
            ("id", Arc::new(Int64Array::from(vec![1, 2, 3, 4])) as ArrayRef),
            ("lat", Arc::new(Float64Array::from(vec![Some(40.1), None, Some(-0.0), Some(41.5)])) as ArrayRef),
            ("rain", Arc::new(Float64Array::from(vec![0.5, 1.0, f64::NAN, 2.0])) as ArrayRef),
            ("trip", Arc::new(StringArray::from(vec!["a", "b", "c", "d"])) as ArrayRef),
            ("pct", Arc::new(Float32Array::from(vec![1.5f32, 2.5, 3.5, 0.0])) as ArrayRef),
        ])
        .unwrap();
        let properties = WriterProperties::builder().set_max_row_group_row_count(Some(2)).build();
        let mut bytes = Vec::new();
        let mut writer = ArrowWriter::try_new(&mut bytes, batch.schema(), Some(properties)).unwrap();
        writer.write(&batch).unwrap();
        writer.close().unwrap();
        bytes
    }

    fn column_orders(file: &[u8]) -> Vec<ColumnOrder> {
        let metadata = ParquetMetaDataReader::decode_metadata(&file[footer_range(file).unwrap()]).unwrap();
        metadata.file_metadata().column_orders().unwrap().clone()
    }

    #[test]
    fn floats_without_nan_get_the_type_defined_order_and_the_file_reads_the_same() {
        let original = parquet_file();
        let ieee = ColumnOrder::IEEE_754_TOTAL_ORDER;
        assert_eq!(
            column_orders(&original)[1..],
            [ieee, ieee, ColumnOrder::TYPE_DEFINED_ORDER(SortOrder::UNSIGNED), ieee]
        );
        let mut patched = original.clone();
        let range = footer_range(&patched).unwrap();
        assert_eq!(relabel_float_columns(&mut patched[range]).unwrap(), 2);
        let orders = column_orders(&patched);
        assert_eq!(orders[0], ColumnOrder::TYPE_DEFINED_ORDER(SortOrder::SIGNED));
        assert_eq!(orders[1], ColumnOrder::TYPE_DEFINED_ORDER(SortOrder::SIGNED), "lat: no NaN");
        assert_eq!(orders[2], ieee, "rain holds a NaN: it keeps the order that says so");
        assert_eq!(orders[3], ColumnOrder::TYPE_DEFINED_ORDER(SortOrder::UNSIGNED));
        assert_eq!(orders[4], ColumnOrder::TYPE_DEFINED_ORDER(SortOrder::SIGNED), "pct: no NaN");
        // One byte per relabelled column changed, nothing else.
        let changed: Vec<usize> = (0..original.len()).filter(|&i| original[i] != patched[i]).collect();
        assert_eq!(changed.len(), 2);
        assert!(changed.iter().all(|&i| original[i] == IEEE_754_HEADER && patched[i] == TYPE_ORDER_HEADER));
        // The statistics a reader now trusts are the values' min and max.
        let metadata = ParquetMetaDataReader::decode_metadata(&patched[footer_range(&patched).unwrap()]).unwrap();
        let first = metadata.row_group(0).column(1).statistics().unwrap();
        assert_eq!(first.min_bytes_opt(), Some(&40.1f64.to_le_bytes()[..]));
        assert_eq!(first.max_bytes_opt(), Some(&40.1f64.to_le_bytes()[..]));
        let read = |file: Vec<u8>| {
            let reader = ParquetRecordBatchReaderBuilder::try_new(bytes::Bytes::from(file)).unwrap().build().unwrap();
            reader.map(|batch| format!("{:?}", batch.unwrap())).collect::<Vec<_>>()
        };
        assert_eq!(read(original), read(patched));
    }

    #[test]
    fn a_footer_without_column_orders_or_a_broken_one_is_handled() {
        // A struct with only field 1 (an i32): no column orders, nothing to relabel.
        assert_eq!(ieee_754_order_headers(&[0x15, 0x04, 0x00]).unwrap(), Vec::<Option<usize>>::new());
        // Truncated anywhere, the footer is refused, never read past its end.
        let file = parquet_file();
        let footer = &file[footer_range(&file).unwrap()];
        for cut in [0, 1, footer.len() / 3, footer.len() / 2, footer.len() - 1] {
            assert!(relabel_float_columns(&mut footer[..cut].to_vec()).is_err(), "cut at {cut}");
            let _ = ieee_754_order_headers(&footer[..cut]);
        }
        // Nesting without end is refused.
        let deep: Vec<u8> = std::iter::once(0x1c).chain(std::iter::repeat_n(0x1c, 100)).collect();
        assert!(ieee_754_order_headers(&deep).is_err());
    }
}
