//! TensorBoard event files: every run writes `events.out.tfevents.*` in its
//! folder, holding the scalars of `metrics.csv` and `eval.csv` under the same
//! names and at the same steps, so `tensorboard --logdir runs/` shows the
//! curves while a run trains.
//!
//! The format is TensorFlow's: a file of TFRecords (a little-endian u64
//! length, its masked CRC-32C, the bytes, their masked CRC-32C), each record
//! an `Event` protobuf. The first event names the file version; each row is
//! one `Event` whose `Summary` holds one `simple_value` per scalar. A resumed
//! run opens a new file that starts with `SessionLog.START` at the first step
//! after its checkpoint: TensorBoard then drops the first file's events past
//! the checkpoint, as `metrics.csv` drops its rows.
//!
//! A new run's first file also holds its config: as hyperparameters for the
//! HParams plugin (a `SessionStartInfo`, so runs can be compared in its
//! table against their scalars) and as text for the Text plugin.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use prost::Message;

use super::{RunError, io_error};

/// `tensorflow/core/util/event.proto`: the fields written here.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    #[prost(int64, tag = "2")]
    pub step: i64,
    #[prost(string, optional, tag = "3")]
    pub file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    pub summary: Option<Summary>,
    #[prost(message, optional, tag = "7")]
    pub session_log: Option<SessionLog>,
}

/// `tensorflow/core/framework/summary.proto`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

/// `Summary.Value`: a `simple_value`, or a plugin's tensor with its metadata.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryValue {
    #[prost(string, tag = "1")]
    pub tag: String,
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
    #[prost(message, optional, tag = "8")]
    pub tensor: Option<TensorProto>,
    #[prost(message, optional, tag = "9")]
    pub metadata: Option<SummaryMetadata>,
}

/// `SummaryMetadata`: which plugin reads the value.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryMetadata {
    #[prost(message, optional, tag = "1")]
    pub plugin_data: Option<PluginData>,
}

/// `SummaryMetadata.PluginData`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct PluginData {
    #[prost(string, tag = "1")]
    pub plugin_name: String,
    #[prost(bytes = "vec", tag = "2")]
    pub content: Vec<u8>,
}

/// `TensorProto`: the fields the text and HParams summaries use.
#[derive(Clone, PartialEq, prost::Message)]
pub struct TensorProto {
    #[prost(int32, tag = "1")]
    pub dtype: i32,
    #[prost(message, optional, tag = "2")]
    pub tensor_shape: Option<TensorShape>,
    #[prost(bytes = "vec", repeated, tag = "8")]
    pub string_val: Vec<Vec<u8>>,
}

/// `TensorShapeProto`: its dimensions' sizes.
#[derive(Clone, PartialEq, prost::Message)]
pub struct TensorShape {
    #[prost(message, repeated, tag = "2")]
    pub dim: Vec<TensorDim>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct TensorDim {
    #[prost(int64, tag = "1")]
    pub size: i64,
}

/// `tensorboard/plugins/hparams/plugin_data.proto`: `HParamsPluginData`
/// holding a session's start (version 0).
#[derive(Clone, PartialEq, prost::Message)]
pub struct HParamsPluginData {
    #[prost(int32, tag = "1")]
    pub version: i32,
    #[prost(message, optional, tag = "3")]
    pub session_start_info: Option<SessionStartInfo>,
}

/// `SessionStartInfo`: the run's hyperparameters.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SessionStartInfo {
    #[prost(btree_map = "string, message", tag = "1")]
    pub hparams: std::collections::BTreeMap<String, ProtoValue>,
    #[prost(string, tag = "4")]
    pub group_name: String,
    #[prost(double, tag = "5")]
    pub start_time_secs: f64,
}

/// `google.protobuf.Value`: a number, a string or a bool.
#[derive(Clone, PartialEq, prost::Message)]
pub struct ProtoValue {
    #[prost(oneof = "ProtoKind", tags = "2, 3, 4")]
    pub kind: Option<ProtoKind>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
pub enum ProtoKind {
    #[prost(double, tag = "2")]
    Number(f64),
    #[prost(string, tag = "3")]
    Text(String),
    #[prost(bool, tag = "4")]
    Bool(bool),
}

/// TensorFlow's `DT_FLOAT` and `DT_STRING`.
const DT_FLOAT: i32 = 1;
const DT_STRING: i32 = 7;

/// `SessionLog`: status 1 is START.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SessionLog {
    #[prost(int32, tag = "1")]
    pub status: i32,
}

const SESSION_START: i32 = 1;

/// CRC-32C (Castagnoli), as TFRecord uses it.
const CRC32C: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

/// TFRecord's masked CRC: rotated right by 15 bits, plus a constant.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let crc = CRC32C.checksum(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord holding `data`.
pub fn tf_record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// Reads the TFRecords of an event file back, checking both checksums of each.
pub fn read_records(bytes: &[u8]) -> Result<Vec<Vec<u8>>, String> {
    let mut out = Vec::new();
    let mut at = 0usize;
    while at < bytes.len() {
        let header = bytes.get(at..at + 12).ok_or_else(|| format!("a record header cut short at byte {at}"))?;
        let (len_bytes, len_crc) = header.split_at(8);
        if masked_crc32c(len_bytes) != u32::from_le_bytes(len_crc.try_into().expect("4 bytes")) {
            return Err(format!("the length checksum at byte {at} does not match"));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let data = bytes.get(at + 12..at + 12 + len).ok_or_else(|| format!("a record cut short at byte {at}"))?;
        let crc = bytes.get(at + 12 + len..at + 16 + len).ok_or_else(|| format!("no data checksum at byte {at}"))?;
        if masked_crc32c(data) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err(format!("the data checksum of the record at byte {at} does not match"));
        }
        out.push(data.to_vec());
        at += 16 + len;
    }
    Ok(out)
}

fn unix_time() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// An open event file of a run folder.
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Starts a new event file in `run_dir`. `resumed_at`: the step of the
    /// checkpoint a run resumes from (events after it are superseded).
    pub fn create(run_dir: &Path, resumed_at: Option<u64>) -> Result<Self, RunError> {
        let now = unix_time();
        let host = crate::run::provenance::host_name();
        // TensorBoard reads a folder's event files in name order, so each name
        // starts with its start's sequence number in the folder (a resume in
        // the same second as the start, or on a machine with another clock,
        // still sorts after the files before it).
        let earlier = std::fs::read_dir(run_dir)
            .map_err(|e| io_error(run_dir, e))?
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with("events.out.tfevents."))
            .count();
        let mut seq = earlier;
        let path = loop {
            let name = format!("events.out.tfevents.{seq:04}.{:010}.{host}.{}", now as u64, std::process::id());
            let path = run_dir.join(name);
            if !path.exists() {
                break path;
            }
            seq += 1;
        };
        let file = File::create(&path).map_err(|e| io_error(&path, format!("cannot create the event file: {e}")))?;
        let mut writer = EventWriter { path, out: BufWriter::new(file) };
        writer.write(&Event { wall_time: now, file_version: Some("brain.Event:2".into()), ..Default::default() })?;
        if let Some(step) = resumed_at {
            let start = SessionLog { status: SESSION_START };
            writer.write(&Event {
                wall_time: now,
                step: step as i64 + 1,
                session_log: Some(start),
                ..Default::default()
            })?;
        }
        writer.flush()?;
        Ok(writer)
    }

    fn write(&mut self, event: &Event) -> Result<(), RunError> {
        self.out.write_all(&tf_record(&event.encode_to_vec())).map_err(|e| io_error(&self.path, e))
    }

    /// Appends one event with the scalars that have a value (tag, value) at `step`.
    pub fn scalars<'a>(
        &mut self,
        step: u64,
        values: impl IntoIterator<Item = (&'a str, Option<f64>)>,
    ) -> Result<(), RunError> {
        let value: Vec<SummaryValue> = values
            .into_iter()
            .filter_map(|(tag, v)| {
                v.map(|v| SummaryValue { tag: tag.to_string(), simple_value: Some(v as f32), ..Default::default() })
            })
            .collect();
        if value.is_empty() {
            return Ok(());
        }
        self.write(&Event {
            wall_time: unix_time(),
            step: step as i64,
            summary: Some(Summary { value }),
            ..Default::default()
        })
    }

    /// Writes the run's config at step 0: `hparams` (dotted key, value) for
    /// the HParams plugin, and `toml` as text (tag `config`) for the Text plugin.
    pub fn config(&mut self, hparams: &[(String, toml::Value)], toml: &str, group: &str) -> Result<(), RunError> {
        let value = |v: &toml::Value| {
            let kind = match v {
                toml::Value::Integer(n) => ProtoKind::Number(*n as f64),
                toml::Value::Float(x) => ProtoKind::Number(*x),
                toml::Value::Boolean(b) => ProtoKind::Bool(*b),
                toml::Value::String(text) => ProtoKind::Text(text.clone()),
                other => ProtoKind::Text(other.to_string()),
            };
            ProtoValue { kind: Some(kind) }
        };
        let session = HParamsPluginData {
            version: 0,
            session_start_info: Some(SessionStartInfo {
                hparams: hparams.iter().map(|(k, v)| (k.clone(), value(v))).collect(),
                group_name: group.to_string(),
                start_time_secs: unix_time(),
            }),
        };
        let plugin = |name: &str, content: Vec<u8>| {
            Some(SummaryMetadata { plugin_data: Some(PluginData { plugin_name: name.into(), content }) })
        };
        // The HParams plugin reads its data from the metadata; the tensor is its empty placeholder.
        let empty = TensorProto {
            dtype: DT_FLOAT,
            tensor_shape: Some(TensorShape { dim: vec![TensorDim { size: 0 }] }),
            string_val: Vec::new(),
        };
        // Markdown: indented four spaces, the TOML shows as code.
        let text: String = toml.lines().map(|l| format!("    {l}\n")).collect();
        let values = vec![
            SummaryValue {
                tag: "_hparams_/session_start_info".into(),
                tensor: Some(empty),
                metadata: plugin("hparams", session.encode_to_vec()),
                ..Default::default()
            },
            SummaryValue {
                tag: "config".into(),
                tensor: Some(TensorProto {
                    dtype: DT_STRING,
                    tensor_shape: Some(TensorShape::default()),
                    string_val: vec![text.into_bytes()],
                }),
                metadata: plugin("text", Vec::new()),
                ..Default::default()
            },
        ];
        self.write(&Event {
            wall_time: unix_time(),
            step: 0,
            summary: Some(Summary { value: values }),
            ..Default::default()
        })
    }

    /// Hands what is buffered to the OS, so TensorBoard sees it.
    pub fn flush(&mut self) -> Result<(), RunError> {
        self.out.flush().map_err(|e| io_error(&self.path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // The check value of CRC-32C (RFC 3720, B.4) and TensorFlow's mask of 0.
        assert_eq!(CRC32C.checksum(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc32c(b""), 0xa282_ead8);
    }

    #[test]
    fn records_round_trip_and_catch_damage() {
        let event = Event {
            wall_time: 1.5,
            step: 7,
            summary: Some(Summary {
                value: vec![SummaryValue {
                    tag: "charts/episodic_return".into(),
                    simple_value: Some(-3.25),
                    ..Default::default()
                }],
            }),
            ..Default::default()
        };
        let mut file =
            tf_record(&Event { file_version: Some("brain.Event:2".into()), ..Default::default() }.encode_to_vec());
        file.extend(tf_record(&event.encode_to_vec()));
        let records = read_records(&file).unwrap();
        assert_eq!(records.len(), 2);
        assert_eq!(Event::decode(records[1].as_slice()).unwrap(), event);
        let last = file.len() - 6;
        file[last] ^= 1;
        assert!(read_records(&file).unwrap_err().contains("checksum"));
    }
}
