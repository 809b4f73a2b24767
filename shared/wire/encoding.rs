//! How a sample's bytes look outside shared memory: in the recording, on the Foxglove live
//! view and (JSON only) on the Zenoh bridge.
//!
//! Two encodings, both of the serde form of the sample (the same field names):
//!
//! - **ROS 2 CDR** (`cdr`, the default): little-endian CDR with its 4-byte encapsulation
//!   header, each field aligned to its size. The schema is a `ros2msg` text (`uint64 seq`,
//!   `float64 y_mm`, …) derived from the sample's serde fields ([`ros2msg_schema`]), named
//!   `finstack/msg/<Type>`. Foxglove, PlotJuggler and PyPI `mcap-ros2-support` decode it
//!   with their stock ROS 2 support. A flat sample of 9 fields is 68 bytes against about
//!   240 in JSON, and every float keeps all its bits (NaN included).
//! - **JSON** (`[recording] encoding = "json"`, for people who grep): the serde JSON of the
//!   sample with a JSON schema ([`json_schema`]); a non-finite float is `null`.
//!
//! Encoding into a caller's buffer ([`encode_into`]) does not allocate once the buffer has
//! grown to the largest sample: the logger encodes every message into one buffer.

use serde::de::DeserializeOwned;
use serde::ser::{self, Impossible, Serialize};

use finstack_config::RecordingEncoding;

/// The encapsulation header of little-endian plain CDR (`CDR_LE`), which starts every
/// ROS 2 message.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// A type as it is recorded: its message name and the schema of both encodings.
pub trait Encodable: Serialize + DeserializeOwned + Default {
    /// The ROS 2 message type: `finstack/msg/<Type>`.
    const MESSAGE_TYPE: &'static str;
}

/// Errors of [`decode`].
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// The payload is not a CDR_LE message of the type.
    #[error("not a little-endian CDR {ty}: {detail}")]
    Cdr {
        /// The message type.
        ty: &'static str,
        /// What failed.
        detail: String,
    },
    /// The payload is not the JSON of the type.
    #[error("not the JSON of {ty}: {detail}")]
    Json {
        /// The message type.
        ty: &'static str,
        /// What failed.
        detail: String,
    },
}

/// The MCAP `message_encoding` of `encoding`.
pub fn message_encoding(encoding: RecordingEncoding) -> &'static str {
    match encoding {
        RecordingEncoding::Cdr => "cdr",
        RecordingEncoding::Json => "json",
    }
}

/// The MCAP schema of `T` in `encoding`: (name, schema encoding, data).
pub fn schema<T: Encodable>(encoding: RecordingEncoding) -> (&'static str, &'static str, Vec<u8>) {
    match encoding {
        RecordingEncoding::Cdr => (T::MESSAGE_TYPE, "ros2msg", ros2msg_schema::<T>().into_bytes()),
        RecordingEncoding::Json => (T::MESSAGE_TYPE, "jsonschema", json_schema::<T>().to_string().into_bytes()),
    }
}

/// Replaces `buf`'s contents with `sample` in `encoding`. It allocates only while `buf` grows.
pub fn encode_into<T: Serialize>(sample: &T, encoding: RecordingEncoding, buf: &mut Vec<u8>) {
    buf.clear();
    match encoding {
        RecordingEncoding::Cdr => {
            buf.extend_from_slice(&CDR_LE_HEADER);
            cdr_encoding::to_writer::<_, byteorder::LittleEndian, _>(&mut *buf, sample)
                .expect("samples of primitive fields serialise to CDR");
        }
        RecordingEncoding::Json => serde_json::to_writer(&mut *buf, sample).expect("samples serialise"),
    }
}

/// `sample` in `encoding`, in a new buffer.
pub fn encode<T: Serialize>(sample: &T, encoding: RecordingEncoding) -> Vec<u8> {
    let mut buf = Vec::new();
    encode_into(sample, encoding, &mut buf);
    buf
}

/// `sample` as JSON: what the Zenoh bridge publishes.
pub fn encode_json<T: Serialize>(sample: &T) -> Vec<u8> {
    encode(sample, RecordingEncoding::Json)
}

/// The sample `bytes` holds, in the MCAP `message_encoding` `message_encoding` (`cdr` or
/// `json`).
pub fn decode<T: Encodable>(bytes: &[u8], message_encoding: &str) -> Result<T, DecodeError> {
    if message_encoding == "cdr" {
        let cdr = |detail: String| DecodeError::Cdr { ty: T::MESSAGE_TYPE, detail };
        let body = match bytes {
            [0x00, 0x01, _, _, body @ ..] => body,
            _ => return Err(cdr("no CDR_LE encapsulation header".into())),
        };
        cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body).map(|(t, _)| t).map_err(|e| cdr(e.to_string()))
    } else {
        serde_json::from_slice(bytes).map_err(|e| DecodeError::Json { ty: T::MESSAGE_TYPE, detail: e.to_string() })
    }
}

/// A JSON schema for `T`, derived from the fields of its serialised default (integers and
/// numbers), titled with its message type.
pub fn json_schema<T: Encodable>() -> serde_json::Value {
    let sample = serde_json::to_value(T::default()).expect("samples serialise");
    let mut properties = serde_json::Map::new();
    for (name, value) in sample.as_object().expect("samples are structs") {
        let ty = if value.is_array() {
            "array"
        } else if value.is_f64() {
            "number"
        } else {
            "integer"
        };
        properties.insert(name.clone(), serde_json::json!({ "type": ty }));
    }
    serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": T::MESSAGE_TYPE,
        "type": "object",
        "properties": properties,
    })
}

/// The `ros2msg` definition of `T`: one `<type> <name>` line per serde field, in order
/// (`uint64`, `uint32`, `float64`, …; a fixed array as `float64[8]`). Only samples of
/// primitive fields and fixed arrays of them have one, which every recorded sample is (a
/// unit test walks each).
pub fn ros2msg_schema<T: Encodable>() -> String {
    let mut out = String::new();
    NESTED.with(|n| n.borrow_mut().clear());
    T::default().serialize(MsgWriter { out: &mut out }).expect("recorded samples have primitive fields only");
    // each nested type's definition once, after the message's own fields, as ROS 2 writes
    // a message with its dependencies
    for (name, fields) in NESTED.with(|n| std::mem::take(&mut *n.borrow_mut())) {
        out.push_str(&"=".repeat(80));
        out.push_str(&format!("\nMSG: {name}\n{fields}"));
    }
    out
}

std::thread_local! {
    /// The nested types [`ros2msg_schema`]'s walk met, in order: (name, field lines).
    static NESTED: std::cell::RefCell<Vec<(String, String)>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The fields of a struct inside a message (the parameters of a `ControlSample`): of
/// primitive fields only, named `finstack/<Name>` and defined once after the message.
struct NestedFields {
    name: &'static str,
    fields: String,
}

impl ser::SerializeStruct for NestedFields {
    type Ok = String;
    type Error = NotFlat;
    fn serialize_field<V: ?Sized + Serialize>(&mut self, key: &'static str, v: &V) -> Result<(), NotFlat> {
        let ty = v.serialize(FieldType)?;
        if ty.contains('/') {
            return not_flat("a struct nested twice");
        }
        self.fields.push_str(&format!("{ty} {key}\n"));
        Ok(())
    }
    fn end(self) -> Result<String, NotFlat> {
        let name = format!("finstack/{}", self.name);
        NESTED.with(|n| {
            let mut n = n.borrow_mut();
            if !n.iter().any(|(known, _)| *known == name) {
                n.push((name.clone(), self.fields));
            }
        });
        Ok(name)
    }
}

/// Serialises a struct as its `ros2msg` lines.
struct MsgWriter<'a> {
    out: &'a mut String,
}

/// Why a type has no `ros2msg` definition here.
#[derive(Debug)]
struct NotFlat(String);

impl std::fmt::Display for NotFlat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for NotFlat {}
impl ser::Error for NotFlat {
    fn custom<M: std::fmt::Display>(msg: M) -> Self {
        Self(msg.to_string())
    }
}

fn not_flat<T>(what: &str) -> Result<T, NotFlat> {
    Err(NotFlat(format!("{what} has no ros2msg form here")))
}

/// The ros2msg type of one field's value.
struct FieldType;

/// Collects the element type and count of a fixed array.
struct ArrayType {
    element: Option<String>,
    len: usize,
}

macro_rules! primitive {
    ($($method:ident: $ty:ty => $name:literal),* $(,)?) => {$(
        fn $method(self, _: $ty) -> Result<String, NotFlat> {
            Ok($name.to_string())
        }
    )*};
}

impl ser::Serializer for FieldType {
    type Ok = String;
    type Error = NotFlat;
    type SerializeSeq = Impossible<String, NotFlat>;
    type SerializeTuple = ArrayType;
    type SerializeTupleStruct = Impossible<String, NotFlat>;
    type SerializeTupleVariant = Impossible<String, NotFlat>;
    type SerializeMap = Impossible<String, NotFlat>;
    type SerializeStruct = NestedFields;
    type SerializeStructVariant = Impossible<String, NotFlat>;

    primitive! {
        serialize_bool: bool => "bool",
        serialize_i8: i8 => "int8",
        serialize_i16: i16 => "int16",
        serialize_i32: i32 => "int32",
        serialize_i64: i64 => "int64",
        serialize_u8: u8 => "uint8",
        serialize_u16: u16 => "uint16",
        serialize_u32: u32 => "uint32",
        serialize_u64: u64 => "uint64",
        serialize_f32: f32 => "float32",
        serialize_f64: f64 => "float64",
    }
    fn serialize_char(self, _: char) -> Result<String, NotFlat> {
        not_flat("char")
    }
    fn serialize_str(self, _: &str) -> Result<String, NotFlat> {
        not_flat("a string")
    }
    fn serialize_bytes(self, _: &[u8]) -> Result<String, NotFlat> {
        not_flat("bytes")
    }
    fn serialize_none(self) -> Result<String, NotFlat> {
        not_flat("an option")
    }
    fn serialize_some<V: ?Sized + Serialize>(self, _: &V) -> Result<String, NotFlat> {
        not_flat("an option")
    }
    fn serialize_unit(self) -> Result<String, NotFlat> {
        not_flat("a unit")
    }
    fn serialize_unit_struct(self, _: &'static str) -> Result<String, NotFlat> {
        not_flat("a unit struct")
    }
    fn serialize_unit_variant(self, _: &'static str, _: u32, _: &'static str) -> Result<String, NotFlat> {
        not_flat("an enum")
    }
    fn serialize_newtype_struct<V: ?Sized + Serialize>(self, _: &'static str, v: &V) -> Result<String, NotFlat> {
        v.serialize(self)
    }
    fn serialize_newtype_variant<V: ?Sized + Serialize>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &V,
    ) -> Result<String, NotFlat> {
        not_flat("an enum")
    }
    fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, NotFlat> {
        not_flat("a sequence")
    }
    fn serialize_tuple(self, len: usize) -> Result<ArrayType, NotFlat> {
        Ok(ArrayType { element: None, len })
    }
    fn serialize_tuple_struct(self, _: &'static str, _: usize) -> Result<Self::SerializeTupleStruct, NotFlat> {
        not_flat("a tuple struct")
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, NotFlat> {
        not_flat("an enum")
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, NotFlat> {
        not_flat("a map")
    }
    fn serialize_struct(self, name: &'static str, _: usize) -> Result<Self::SerializeStruct, NotFlat> {
        Ok(NestedFields { name, fields: String::new() })
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, NotFlat> {
        not_flat("an enum")
    }
}

impl ser::SerializeTuple for ArrayType {
    type Ok = String;
    type Error = NotFlat;
    fn serialize_element<V: ?Sized + Serialize>(&mut self, v: &V) -> Result<(), NotFlat> {
        let ty = v.serialize(FieldType)?;
        match &self.element {
            Some(e) if *e != ty => not_flat("a tuple of mixed types"),
            _ => {
                self.element = Some(ty);
                Ok(())
            }
        }
    }
    fn end(self) -> Result<String, NotFlat> {
        match self.element {
            Some(e) if !e.contains('[') => Ok(format!("{e}[{}]", self.len)),
            _ => not_flat("an empty or nested array"),
        }
    }
}

/// Writes one line per field.
struct MsgFields<'a> {
    out: &'a mut String,
}

impl ser::SerializeStruct for MsgFields<'_> {
    type Ok = ();
    type Error = NotFlat;
    fn serialize_field<V: ?Sized + Serialize>(&mut self, key: &'static str, v: &V) -> Result<(), NotFlat> {
        let ty = v.serialize(FieldType)?;
        self.out.push_str(&ty);
        self.out.push(' ');
        self.out.push_str(key);
        self.out.push('\n');
        Ok(())
    }
    fn end(self) -> Result<(), NotFlat> {
        Ok(())
    }
}

impl<'a> ser::Serializer for MsgWriter<'a> {
    type Ok = ();
    type Error = NotFlat;
    type SerializeSeq = Impossible<(), NotFlat>;
    type SerializeTuple = Impossible<(), NotFlat>;
    type SerializeTupleStruct = Impossible<(), NotFlat>;
    type SerializeTupleVariant = Impossible<(), NotFlat>;
    type SerializeMap = Impossible<(), NotFlat>;
    type SerializeStruct = MsgFields<'a>;
    type SerializeStructVariant = Impossible<(), NotFlat>;

    fn serialize_struct(self, _: &'static str, _: usize) -> Result<MsgFields<'a>, NotFlat> {
        Ok(MsgFields { out: self.out })
    }
    fn serialize_bool(self, _: bool) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_i8(self, _: i8) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_i16(self, _: i16) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_i32(self, _: i32) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_i64(self, _: i64) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_u8(self, _: u8) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_u16(self, _: u16) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_u32(self, _: u32) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_u64(self, _: u64) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_f32(self, _: f32) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_f64(self, _: f64) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_char(self, _: char) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_str(self, _: &str) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_bytes(self, _: &[u8]) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_none(self) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_some<V: ?Sized + Serialize>(self, _: &V) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_unit(self) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_unit_struct(self, _: &'static str) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_unit_variant(self, _: &'static str, _: u32, _: &'static str) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_newtype_struct<V: ?Sized + Serialize>(self, _: &'static str, _: &V) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_newtype_variant<V: ?Sized + Serialize>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &V,
    ) -> Result<(), NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_tuple_struct(self, _: &'static str, _: usize) -> Result<Self::SerializeTupleStruct, NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, NotFlat> {
        not_flat("a message that is not a struct")
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, NotFlat> {
        not_flat("a message that is not a struct")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::samples::*;

    fn round_trip<T: Encodable + PartialEq + std::fmt::Debug + Copy>(sample: T) {
        for encoding in [RecordingEncoding::Cdr, RecordingEncoding::Json] {
            let bytes = encode(&sample, encoding);
            let back: T = decode(&bytes, message_encoding(encoding)).unwrap();
            assert_eq!(back, sample, "{encoding:?} of {}", T::MESSAGE_TYPE);
        }
    }

    #[test]
    fn every_recorded_sample_round_trips_in_both_encodings() {
        round_trip(StateSample { seq: u64::MAX, k: 7, t_s: 0.125, y_mm: -3.5, flags: 1, ..Default::default() });
        round_trip(CommandSample { seq: 3, u_v: 1e-300, source_id: u32::MAX, ..Default::default() });
        round_trip(ValveSample { lower_v: 4.25, upper_v: 0.0, flags: 9, ..Default::default() });
        round_trip(TelemetrySample { k: 42, y_mm: 2.5, r_mm: -1.0, reserved: 0, misses: 3, ..Default::default() });
        round_trip(ParamSample { param: 4, from: 50.0, to: 60.0, ramp_cycles: 20, ..Default::default() });
        round_trip(StallSample { seq: 1, release_ns: 10, late_ns: 2_000_000, prev_wake_ns: 5, core: 1, source_id: 1 });
    }

    #[test]
    fn cdr_keeps_every_bit_of_a_float_json_writes_null() {
        let s = StateSample { z_mm: f64::NAN, y_mm: -0.0, ..Default::default() };
        let back: StateSample = decode(&encode(&s, RecordingEncoding::Cdr), "cdr").unwrap();
        assert!(back.z_mm.is_nan());
        assert_eq!(back.y_mm.to_bits(), (-0.0f64).to_bits());
        let json = String::from_utf8(encode(&s, RecordingEncoding::Json)).unwrap();
        assert!(json.contains("\"z_mm\":null"), "{json}");
    }

    #[test]
    fn cdr_layout_is_the_header_then_fields_aligned_to_their_size() {
        // StateSample: three uint64, four float64, two uint32 — no padding anywhere.
        let s = StateSample { seq: 1, flags: 0xAABB, ..Default::default() };
        let bytes = encode(&s, RecordingEncoding::Cdr);
        assert_eq!(&bytes[..4], &CDR_LE_HEADER);
        assert_eq!(bytes.len(), 4 + 3 * 8 + 4 * 8 + 2 * 4);
        assert_eq!(&bytes[4..12], &1u64.to_le_bytes());
        assert_eq!(&bytes[bytes.len() - 4..], &0xAABBu32.to_le_bytes());
    }

    #[test]
    fn the_ros2msg_schema_lists_the_serde_fields_with_their_types() {
        let schema = ros2msg_schema::<TelemetrySample>();
        let lines: Vec<&str> = schema.lines().collect();
        assert_eq!(lines[0], "uint64 seq");
        // serde's name of the field, as the JSON and the trajectory say it
        assert!(lines.contains(&"float64 z_mm"), "{schema}");
        assert_eq!(*lines.last().unwrap(), "uint32 reserved");
        let json = serde_json::to_value(TelemetrySample::default()).unwrap();
        assert_eq!(lines.len(), json.as_object().unwrap().len());
        for ty in [
            ros2msg_schema::<StateSample>(),
            ros2msg_schema::<CommandSample>(),
            ros2msg_schema::<ValveSample>(),
            ros2msg_schema::<ParamSample>(),
            ros2msg_schema::<StallSample>(),
        ] {
            assert!(ty.lines().all(|l| l.split(' ').count() == 2), "{ty}");
        }
    }

    #[test]
    fn a_nested_struct_is_defined_once_after_the_message_and_twice_nested_has_no_schema() {
        let schema = ros2msg_schema::<ControlSample>();
        let (own, rest) = schema.split_once(&"=".repeat(80)).expect("a dependency section");
        assert!(own.lines().any(|l| l == format!("finstack/ParamValue[{MAX_PARAMS_PER_REQUEST}] params")), "{schema}");
        assert_eq!(rest, "\nMSG: finstack/ParamValue\nuint32 param\nuint32 reserved\nfloat64 value\n");
        assert_eq!(schema.matches("MSG:").count(), 1, "{schema}");
        #[derive(serde::Serialize, serde::Deserialize, Default)]
        struct Inner {
            v: ParamValue,
        }
        #[derive(serde::Serialize, serde::Deserialize, Default)]
        struct Nested {
            inner: Inner,
        }
        impl Encodable for Nested {
            const MESSAGE_TYPE: &'static str = "finstack/msg/Nested";
        }
        assert!(std::panic::catch_unwind(ros2msg_schema::<Nested>).is_err());
    }

    #[test]
    fn a_payload_of_the_wrong_form_is_a_decode_error() {
        assert!(matches!(decode::<StateSample>(b"{}", "cdr"), Err(DecodeError::Cdr { .. })));
        assert!(matches!(decode::<StateSample>(&[0, 1, 0, 0, 1, 2], "cdr"), Err(DecodeError::Cdr { .. })));
        assert!(matches!(decode::<StateSample>(&[0, 1, 0, 0], "json"), Err(DecodeError::Json { .. })));
    }
}
