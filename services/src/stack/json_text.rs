//! A flight log message as JSON text, byte for byte what `serde_json::to_writer` writes for the
//! same struct (compact, the fields in their order, a number as zmij's shortest digits, a
//! non-finite one as `null`), without serde's per-field machinery: the MCAP log writes some
//! 54 000 messages a 20 s flight, and for the flattened header serde walked a map per message
//! (the writer thread's CPU went from 51.5 to 47.2 ms). Keys and string values are the log's
//! own constants and need no escaping.

use crate::stack::float_text;

/// One JSON object being written into `out`: `{` on [`Object::new`], `}` on [`Object::end`].
pub struct Object<'a> {
    out: &'a mut Vec<u8>,
    first: bool,
}

impl<'a> Object<'a> {
    pub fn new(out: &'a mut Vec<u8>) -> Object<'a> {
        out.push(b'{');
        Object { out, first: true }
    }

    fn key(&mut self, key: &str) {
        debug_assert!(
            key.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_'),
            "a key that needs no escaping"
        );
        if !self.first {
            self.out.push(b',');
        }
        self.first = false;
        self.out.push(b'"');
        self.out.extend_from_slice(key.as_bytes());
        self.out.extend_from_slice(b"\":");
    }

    pub fn f64(&mut self, key: &str, v: f64) -> &mut Self {
        self.key(key);
        push_f64(self.out, v);
        self
    }

    pub fn u64(&mut self, key: &str, v: u64) -> &mut Self {
        self.key(key);
        push_u64(self.out, v);
        self
    }

    pub fn bool(&mut self, key: &str, v: bool) -> &mut Self {
        self.key(key);
        self.out
            .extend_from_slice(if v { b"true" } else { b"false" });
        self
    }

    /// A string of the log's own (no character that JSON escapes).
    pub fn str(&mut self, key: &str, v: &str) -> &mut Self {
        debug_assert!(
            !v.bytes().any(|b| b == b'"' || b == b'\\' || b < 0x20),
            "a string that needs no escaping"
        );
        self.key(key);
        self.out.push(b'"');
        self.out.extend_from_slice(v.as_bytes());
        self.out.push(b'"');
        self
    }

    pub fn f64s(&mut self, key: &str, vs: &[f64]) -> &mut Self {
        self.key(key);
        self.out.push(b'[');
        for (i, v) in vs.iter().enumerate() {
            if i > 0 {
                self.out.push(b',');
            }
            push_f64(self.out, *v);
        }
        self.out.push(b']');
        self
    }

    /// A nested object, written by `fill`.
    pub fn object(&mut self, key: &str, fill: impl FnOnce(&mut Object)) -> &mut Self {
        self.key(key);
        let mut inner = Object::new(self.out);
        fill(&mut inner);
        inner.end();
        self
    }

    pub fn end(self) {
        self.out.push(b'}');
    }
}

/// `v` as serde_json writes an `f64`: zmij's shortest digits, `null` if not finite.
fn push_f64(out: &mut Vec<u8>, v: f64) {
    if v.is_finite() {
        out.extend_from_slice(zmij::Buffer::new().format_finite(v).as_bytes());
    } else {
        out.extend_from_slice(b"null");
    }
}

fn push_u64(out: &mut Vec<u8>, v: u64) {
    let mut digits = [0u8; 20];
    out.extend_from_slice(float_text::u64_digits(v, &mut digits));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_written_as_serde_json_writes_them() {
        let specials = [
            0.0,
            -0.0,
            1.0,
            -1.5,
            0.1,
            1e-300,
            5e-324,
            f64::MIN_POSITIVE,
            f64::MAX,
            f64::MIN,
            1e21,
            123456789012345680.0,
            9437588399173.0 + 0.8125,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let mut values: Vec<f64> = specials.to_vec();
        for _ in 0..20_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            values.push(f64::from_bits(x));
            values.push((x >> 11) as f64 / (1u64 << 40) as f64 - 4000.0);
        }
        for v in values {
            let mut ours = Vec::new();
            push_f64(&mut ours, v);
            assert_eq!(
                String::from_utf8(ours).unwrap(),
                serde_json::to_string(&v).unwrap(),
                "{v:e}"
            );
        }
        for v in [0, 1, 9, 10, 99, 1_000_000_007, u64::MAX] {
            let mut ours = Vec::new();
            push_u64(&mut ours, v);
            assert_eq!(String::from_utf8(ours).unwrap(), v.to_string());
        }
    }

    #[test]
    fn an_object_is_written_as_serde_json_writes_the_same_fields() {
        let mut out = Vec::new();
        let mut o = Object::new(&mut out);
        o.f64("t_s", 0.25)
            .u64("tick", 7)
            .bool("ok", false)
            .str("frame_id", "world")
            .f64s("v", &[1.0, f64::NAN, -0.0])
            .object("at", |t| {
                t.u64("sec", 1).u64("nsec", 2);
            })
            .f64s("empty", &[]);
        o.end();
        let expected = serde_json::json!({
            "t_s": 0.25, "tick": 7, "ok": false, "frame_id": "world",
            "v": [1.0, null, -0.0], "at": {"sec": 1, "nsec": 2}, "empty": []
        });
        // serde_json's map keeps the keys sorted; the text is compared through a parse, and
        // the field order checked on the text itself.
        let text = String::from_utf8(out).unwrap();
        assert_eq!(
            serde_json::from_str::<serde_json::Value>(&text).unwrap(),
            expected
        );
        assert_eq!(
            text,
            r#"{"t_s":0.25,"tick":7,"ok":false,"frame_id":"world","v":[1.0,null,-0.0],"at":{"sec":1,"nsec":2},"empty":[]}"#
        );
    }
}
