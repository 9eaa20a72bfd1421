//! The field names of a serde struct, read from its `Deserialize` impl, so
//! that an error can list the accepted `params` keys without a second list
//! that could disagree with the struct.

use serde::de::{self, Deserialize, Visitor};

/// The fields `T` deserializes, or none when `T` is not a plain struct.
pub fn struct_fields<'de, T: Deserialize<'de>>() -> &'static [&'static str] {
    let mut fields: &'static [&'static str] = &[];
    let _ = T::deserialize(FieldsOf { fields: &mut fields });
    fields
}

struct FieldsOf<'f> {
    fields: &'f mut &'static [&'static str],
}

#[derive(Debug)]
struct Stop;

impl std::fmt::Display for Stop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("fields read")
    }
}

impl std::error::Error for Stop {}

impl de::Error for Stop {
    fn custom<M: std::fmt::Display>(_: M) -> Self {
        Stop
    }
}

impl<'de> de::Deserializer<'de> for FieldsOf<'_> {
    type Error = Stop;

    fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Stop> {
        Err(Stop)
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        fields: &'static [&'static str],
        _: V,
    ) -> Result<V::Value, Stop> {
        *self.fields = fields;
        Err(Stop)
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string
        bytes byte_buf option unit unit_struct newtype_struct seq tuple
        tuple_struct map enum identifier ignored_any
    }
}

#[cfg(test)]
mod tests {
    #[derive(serde::Deserialize)]
    #[allow(dead_code)]
    struct P {
        file: String,
        #[serde(default)]
        rate_hz: Option<f64>,
    }

    #[test]
    fn reads_the_fields_of_a_struct() {
        assert_eq!(super::struct_fields::<P>(), ["file", "rate_hz"]);
        assert!(super::struct_fields::<f64>().is_empty());
    }
}
