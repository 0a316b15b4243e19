//! Strict JSON (RFC 8259) parser and a small encoder, std only.
//!
//! The parser takes raw bytes: the whole message is validated as UTF-8 first, then parsed with
//! a recursive-descent parser bounded by a nesting depth limit (so hostile input cannot overflow
//! the stack). It rejects everything RFC 8259 does not allow: `NaN`, `Infinity`, leading zeros,
//! a leading `+`, trailing commas, comments, raw control characters in strings, lone surrogates,
//! numbers that overflow f64 and trailing characters after the value. Duplicate object keys are
//! rejected too (RFC 8259 leaves them unspecified; accepting them would make a request
//! ambiguous). Every error carries the byte offset where it was detected. The size limit is the
//! caller's business.
//!
//! The encoder writes into a `String`: numbers with the shortest representation that
//! round-trips (`{:?}` of `f64`), strings escaped. Non-finite numbers cannot be written: they
//! are reported as an [`EncodeError`] (an internal error for the caller).

use std::fmt::{self, Write as _};

/// Default nesting depth limit (arrays and objects) of [`parse`].
pub const DEFAULT_MAX_DEPTH: usize = 64;

/// A parsed JSON value. Objects keep their members in document order.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `null`
    Null,
    /// `true` or `false`
    Bool(bool),
    /// A number (always finite).
    Number(f64),
    /// A string.
    String(String),
    /// An array.
    Array(Vec<Value>),
    /// An object, members in document order, keys unique.
    Object(Vec<(String, Value)>),
}

impl Value {
    /// Short English name of the value's type, for error messages ("a number", "null", ...).
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::Null => "null",
            Value::Bool(_) => "a boolean",
            Value::Number(_) => "a number",
            Value::String(_) => "a string",
            Value::Array(_) => "an array",
            Value::Object(_) => "an object",
        }
    }

    /// The member `key` of an object (None for other types or a missing key).
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.as_object()?
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
    }

    /// The number, if this is a number.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Number(x) => Some(*x),
            _ => None,
        }
    }

    /// The boolean, if this is a boolean.
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }

    /// The string, if this is a string.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// The elements, if this is an array.
    pub fn as_array(&self) -> Option<&[Value]> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    /// The members, if this is an object.
    pub fn as_object(&self) -> Option<&[(String, Value)]> {
        match self {
            Value::Object(m) => Some(m),
            _ => None,
        }
    }

    /// Whether this is `null`.
    pub fn is_null(&self) -> bool {
        matches!(self, Value::Null)
    }

    /// Appends the compact JSON text of this value to `out`.
    pub fn write_json(&self, out: &mut String) -> Result<(), EncodeError> {
        match self {
            Value::Null => out.push_str("null"),
            Value::Bool(b) => out.push_str(if *b { "true" } else { "false" }),
            Value::Number(x) => write_f64(out, *x)?,
            Value::String(s) => write_string(out, s),
            Value::Array(items) => {
                out.push('[');
                for (i, item) in items.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    item.write_json(out)?;
                }
                out.push(']');
            }
            Value::Object(members) => {
                out.push('{');
                for (i, (k, v)) in members.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    write_string(out, k);
                    out.push(':');
                    v.write_json(out)?;
                }
                out.push('}');
            }
        }
        Ok(())
    }
}

/// A parse error: what went wrong and the byte offset (0-based) where it was detected.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParseError {
    /// Byte offset into the input.
    pub offset: usize,
    /// Human-readable description.
    pub message: String,
}

impl fmt::Display for ParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} at byte {}", self.message, self.offset)
    }
}

impl std::error::Error for ParseError {}

/// Parses one JSON value (surrounded by optional whitespace) with the default depth limit.
pub fn parse(input: &[u8]) -> Result<Value, ParseError> {
    parse_with_max_depth(input, DEFAULT_MAX_DEPTH)
}

/// Parses one JSON value with at most `max_depth` nested arrays/objects.
pub fn parse_with_max_depth(input: &[u8], max_depth: usize) -> Result<Value, ParseError> {
    if let Err(e) = std::str::from_utf8(input) {
        return Err(ParseError {
            offset: e.valid_up_to(),
            message: "invalid UTF-8".to_string(),
        });
    }
    let mut parser = Parser {
        s: input,
        pos: 0,
        depth: 0,
        max_depth,
    };
    parser.skip_ws();
    let value = parser.value()?;
    parser.skip_ws();
    if parser.pos < input.len() {
        return Err(parser.unexpected("end of input after the JSON value"));
    }
    Ok(value)
}

/// Recursive-descent parser over UTF-8-validated bytes.
struct Parser<'a> {
    s: &'a [u8],
    pos: usize,
    depth: usize,
    max_depth: usize,
}

impl Parser<'_> {
    fn err(&self, offset: usize, message: impl Into<String>) -> ParseError {
        ParseError {
            offset,
            message: message.into(),
        }
    }

    /// "unexpected X, expected <what>" at the current position.
    fn unexpected(&self, what: &str) -> ParseError {
        match self.current_char() {
            None => self.err(
                self.pos,
                format!("unexpected end of input, expected {what}"),
            ),
            Some(c) => self.err(
                self.pos,
                format!("unexpected character {c:?}, expected {what}"),
            ),
        }
    }

    fn current_char(&self) -> Option<char> {
        // The input is valid UTF-8 and `pos` is on a character boundary whenever this is called
        // (the parser only steps over ASCII outside strings).
        std::str::from_utf8(self.s.get(self.pos..)?)
            .ok()?
            .chars()
            .next()
    }

    fn peek(&self) -> Option<u8> {
        self.s.get(self.pos).copied()
    }

    fn skip_ws(&mut self) {
        while let Some(b' ' | b'\t' | b'\n' | b'\r') = self.peek() {
            self.pos += 1;
        }
    }

    fn expect_byte(&mut self, b: u8, what: &str) -> Result<(), ParseError> {
        if self.peek() == Some(b) {
            self.pos += 1;
            Ok(())
        } else {
            Err(self.unexpected(what))
        }
    }

    fn value(&mut self) -> Result<Value, ParseError> {
        match self.peek() {
            Some(b'{') => self.object(),
            Some(b'[') => self.array(),
            Some(b'"') => Ok(Value::String(self.string()?)),
            Some(b't') => self.literal("true", Value::Bool(true)),
            Some(b'f') => self.literal("false", Value::Bool(false)),
            Some(b'n') => self.literal("null", Value::Null),
            Some(b'-' | b'0'..=b'9') => self.number(),
            Some(b'N' | b'I') => Err(self.err(self.pos, "NaN and Infinity are not valid JSON")),
            Some(b'+') => Err(self.err(self.pos, "a number cannot start with '+'")),
            _ => Err(self.unexpected("a JSON value")),
        }
    }

    fn literal(&mut self, word: &str, value: Value) -> Result<Value, ParseError> {
        let end = self.pos + word.len();
        if self.s.get(self.pos..end) == Some(word.as_bytes()) {
            self.pos = end;
            Ok(value)
        } else {
            Err(self.err(self.pos, format!("invalid literal, expected '{word}'")))
        }
    }

    fn enter(&mut self) -> Result<(), ParseError> {
        self.depth += 1;
        if self.depth > self.max_depth {
            return Err(self.err(
                self.pos,
                format!("nesting deeper than {} levels", self.max_depth),
            ));
        }
        self.pos += 1;
        Ok(())
    }

    fn array(&mut self) -> Result<Value, ParseError> {
        self.enter()?;
        let mut items = Vec::new();
        self.skip_ws();
        if self.peek() == Some(b']') {
            self.pos += 1;
            self.depth -= 1;
            return Ok(Value::Array(items));
        }
        loop {
            self.skip_ws();
            if self.peek() == Some(b']') {
                return Err(self.err(self.pos, "trailing comma in array"));
            }
            items.push(self.value()?);
            self.skip_ws();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b']') => {
                    self.pos += 1;
                    self.depth -= 1;
                    return Ok(Value::Array(items));
                }
                _ => return Err(self.unexpected("',' or ']' in array")),
            }
        }
    }

    fn object(&mut self) -> Result<Value, ParseError> {
        self.enter()?;
        let mut members = Vec::new();
        let mut key_offsets = Vec::new();
        self.skip_ws();
        if self.peek() == Some(b'}') {
            self.pos += 1;
            self.depth -= 1;
            return Ok(Value::Object(members));
        }
        loop {
            self.skip_ws();
            match self.peek() {
                Some(b'"') => {}
                Some(b'}') => return Err(self.err(self.pos, "trailing comma in object")),
                _ => return Err(self.unexpected("a string key in object")),
            }
            key_offsets.push(self.pos);
            let key = self.string()?;
            self.skip_ws();
            self.expect_byte(b':', "':' after object key")?;
            self.skip_ws();
            let value = self.value()?;
            members.push((key, value));
            self.skip_ws();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b'}') => {
                    self.pos += 1;
                    self.depth -= 1;
                    check_duplicate_keys(&members, &key_offsets)?;
                    return Ok(Value::Object(members));
                }
                _ => return Err(self.unexpected("',' or '}' in object")),
            }
        }
    }

    /// Parses a string starting at the opening quote.
    fn string(&mut self) -> Result<String, ParseError> {
        let start = self.pos;
        self.pos += 1;
        let mut out = String::new();
        loop {
            let run_start = self.pos;
            while let Some(b) = self.peek() {
                if b == b'"' || b == b'\\' || b < 0x20 {
                    break;
                }
                self.pos += 1;
            }
            // Runs end on ASCII bytes only, so they are whole UTF-8 sequences.
            out.push_str(std::str::from_utf8(&self.s[run_start..self.pos]).unwrap_or_default());
            match self.peek() {
                None => return Err(self.err(start, "unterminated string")),
                Some(b'"') => {
                    self.pos += 1;
                    return Ok(out);
                }
                Some(b'\\') => out.push(self.escape()?),
                Some(b) => {
                    return Err(self.err(
                        self.pos,
                        format!("raw control character 0x{b:02x} in string (must be escaped)"),
                    ))
                }
            }
        }
    }

    /// Parses an escape sequence starting at the backslash.
    fn escape(&mut self) -> Result<char, ParseError> {
        let start = self.pos;
        self.pos += 1;
        let c = match self.peek() {
            Some(b'"') => '"',
            Some(b'\\') => '\\',
            Some(b'/') => '/',
            Some(b'b') => '\u{8}',
            Some(b'f') => '\u{c}',
            Some(b'n') => '\n',
            Some(b'r') => '\r',
            Some(b't') => '\t',
            Some(b'u') => {
                self.pos += 1;
                return self.unicode_escape(start);
            }
            None => return Err(self.err(start, "unterminated string")),
            Some(_) => return Err(self.err(start, "invalid escape sequence")),
        };
        self.pos += 1;
        Ok(c)
    }

    /// Parses the four hex digits of a `\u` escape (and a following low surrogate escape if
    /// needed).
    fn unicode_escape(&mut self, start: usize) -> Result<char, ParseError> {
        let hi = self.hex4()?;
        let code = match hi {
            0xD800..=0xDBFF => {
                if self.s.get(self.pos..self.pos + 2) != Some(b"\\u") {
                    return Err(self.err(start, "unpaired high surrogate in \\u escape"));
                }
                self.pos += 2;
                let lo = self.hex4()?;
                if !(0xDC00..=0xDFFF).contains(&lo) {
                    return Err(self.err(start, "high surrogate not followed by a low surrogate"));
                }
                0x10000 + ((hi - 0xD800) << 10) + (lo - 0xDC00)
            }
            0xDC00..=0xDFFF => {
                return Err(self.err(start, "unpaired low surrogate in \\u escape"));
            }
            _ => hi,
        };
        char::from_u32(code).ok_or_else(|| self.err(start, "invalid \\u escape"))
    }

    fn hex4(&mut self) -> Result<u32, ParseError> {
        let mut v = 0u32;
        for _ in 0..4 {
            let d = match self.peek() {
                Some(b @ b'0'..=b'9') => b - b'0',
                Some(b @ b'a'..=b'f') => b - b'a' + 10,
                Some(b @ b'A'..=b'F') => b - b'A' + 10,
                _ => return Err(self.err(self.pos, "expected 4 hex digits in \\u escape")),
            };
            v = v * 16 + u32::from(d);
            self.pos += 1;
        }
        Ok(v)
    }

    fn digits(&mut self) -> usize {
        let start = self.pos;
        while let Some(b'0'..=b'9') = self.peek() {
            self.pos += 1;
        }
        self.pos - start
    }

    /// Parses a number with the exact RFC 8259 grammar, then converts it with std.
    fn number(&mut self) -> Result<Value, ParseError> {
        let start = self.pos;
        if self.peek() == Some(b'-') {
            self.pos += 1;
            if let Some(b'I' | b'N') = self.peek() {
                return Err(self.err(start, "NaN and Infinity are not valid JSON"));
            }
        }
        match self.peek() {
            Some(b'0') => {
                self.pos += 1;
                if let Some(b'0'..=b'9') = self.peek() {
                    return Err(self.err(start, "leading zeros are not allowed in numbers"));
                }
            }
            Some(b'1'..=b'9') => {
                self.digits();
            }
            _ => return Err(self.unexpected("a digit")),
        }
        if self.peek() == Some(b'.') {
            self.pos += 1;
            if self.digits() == 0 {
                return Err(self.unexpected("a digit after the decimal point"));
            }
        }
        if let Some(b'e' | b'E') = self.peek() {
            self.pos += 1;
            if let Some(b'+' | b'-') = self.peek() {
                self.pos += 1;
            }
            if self.digits() == 0 {
                return Err(self.unexpected("a digit in the exponent"));
            }
        }
        let text = std::str::from_utf8(&self.s[start..self.pos]).unwrap_or_default();
        match text.parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(Value::Number(x)),
            _ => Err(self.err(start, "number out of range for a 64-bit float")),
        }
    }
}

/// Rejects an object with two equal keys (O(n log n), so huge objects are no DoS).
fn check_duplicate_keys(members: &[(String, Value)], offsets: &[usize]) -> Result<(), ParseError> {
    if members.len() < 2 {
        return Ok(());
    }
    let mut order: Vec<usize> = (0..members.len()).collect();
    order.sort_by(|&a, &b| members[a].0.cmp(&members[b].0).then(a.cmp(&b)));
    let first_dup = order
        .windows(2)
        .filter(|w| members[w[0]].0 == members[w[1]].0)
        .map(|w| w[1])
        .min();
    match first_dup {
        None => Ok(()),
        Some(i) => Err(ParseError {
            offset: offsets[i],
            message: format!("duplicate key {:?} in object", members[i].0),
        }),
    }
}

/// Encoding failed: a number was NaN or infinite (an internal error for the caller).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodeError {
    /// Human-readable description, naming the field when known.
    pub message: String,
}

impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for EncodeError {}

/// Appends a finite f64 with the shortest text that round-trips; NaN/inf is an error.
pub fn write_f64(out: &mut String, x: f64) -> Result<(), EncodeError> {
    if !x.is_finite() {
        return Err(EncodeError {
            message: format!("cannot encode non-finite number {x}"),
        });
    }
    // `{:?}` is the shortest round-trip representation and always valid JSON
    // ("1.0", "-0.0", "1e-7", "1.7976931348623157e308").
    let _ = write!(out, "{x:?}");
    Ok(())
}

/// Appends an integer.
pub fn write_i64(out: &mut String, x: i64) {
    let _ = write!(out, "{x}");
}

/// Appends an unsigned integer.
pub fn write_usize(out: &mut String, x: usize) {
    let _ = write!(out, "{x}");
}

/// Appends a JSON string literal: quotes, `\"`, `\\` and control characters escaped.
pub fn write_string(out: &mut String, s: &str) {
    out.push('"');
    let mut run_start = 0;
    for (i, b) in s.bytes().enumerate() {
        let esc: &str = match b {
            b'"' => "\\\"",
            b'\\' => "\\\\",
            b'\n' => "\\n",
            b'\r' => "\\r",
            b'\t' => "\\t",
            0x08 => "\\b",
            0x0c => "\\f",
            0x00..=0x1f => "",
            _ => continue,
        };
        out.push_str(&s[run_start..i]);
        if esc.is_empty() {
            let _ = write!(out, "\\u{:04x}", b);
        } else {
            out.push_str(esc);
        }
        run_start = i + 1;
    }
    out.push_str(&s[run_start..]);
    out.push('"');
}

/// Appends an array of finite numbers; the error gives the index of a non-finite one.
pub fn write_f64_array(out: &mut String, xs: &[f64]) -> Result<(), EncodeError> {
    out.push('[');
    for (i, &x) in xs.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        write_f64(out, x).map_err(|e| EncodeError {
            message: format!("{} at index {i}", e.message),
        })?;
    }
    out.push(']');
    Ok(())
}

/// Writes a JSON object member by member, in order: `{"a":1,"b":[...]}`.
pub struct ObjectWriter<'a> {
    out: &'a mut String,
    first: bool,
}

impl<'a> ObjectWriter<'a> {
    /// Starts an object (writes `{`).
    pub fn new(out: &'a mut String) -> Self {
        out.push('{');
        ObjectWriter { out, first: true }
    }

    /// Writes the key and the colon of the next member.
    pub fn key(&mut self, key: &str) -> &mut String {
        if !self.first {
            self.out.push(',');
        }
        self.first = false;
        write_string(self.out, key);
        self.out.push(':');
        self.out
    }

    /// A string member.
    pub fn str(&mut self, key: &str, value: &str) {
        let out = self.key(key);
        write_string(out, value);
    }

    /// An unsigned integer member.
    pub fn usize(&mut self, key: &str, value: usize) {
        let out = self.key(key);
        write_usize(out, value);
    }

    /// A signed integer member.
    pub fn i64(&mut self, key: &str, value: i64) {
        let out = self.key(key);
        write_i64(out, value);
    }

    /// A number member; NaN/inf is an error naming the field.
    pub fn f64(&mut self, key: &str, value: f64) -> Result<(), EncodeError> {
        let out = self.key(key);
        write_f64(out, value).map_err(|e| field_error(key, e))
    }

    /// An array-of-numbers member; NaN/inf is an error naming the field and index.
    pub fn f64_array(&mut self, key: &str, values: &[f64]) -> Result<(), EncodeError> {
        let out = self.key(key);
        write_f64_array(out, values).map_err(|e| field_error(key, e))
    }

    /// Ends the object (writes `}`).
    pub fn finish(self) {
        self.out.push('}');
    }
}

fn field_error(key: &str, e: EncodeError) -> EncodeError {
    EncodeError {
        message: format!("{} in field {key:?}", e.message),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok(s: &str) -> Value {
        parse(s.as_bytes()).unwrap_or_else(|e| panic!("{s:?} should parse: {e}"))
    }

    fn bad(s: &[u8]) -> ParseError {
        match parse(s) {
            Ok(v) => panic!("{s:?} should fail, got {v:?}"),
            Err(e) => e,
        }
    }

    fn num(s: &str) -> f64 {
        ok(s).as_f64().unwrap()
    }

    #[test]
    fn scalars() {
        assert_eq!(ok("null"), Value::Null);
        assert_eq!(ok(" true "), Value::Bool(true));
        assert_eq!(ok("\t\r\nfalse\n"), Value::Bool(false));
        assert_eq!(ok("\"hi\""), Value::String("hi".into()));
    }

    #[test]
    fn numbers_valid() {
        assert_eq!(num("0"), 0.0);
        assert!(num("-0").is_sign_negative());
        assert_eq!(num("-12"), -12.0);
        assert_eq!(num("3.25"), 3.25);
        assert_eq!(num("1e3"), 1000.0);
        assert_eq!(num("1E+3"), 1000.0);
        assert_eq!(num("25e-1"), 2.5);
        assert_eq!(num("-0.5e-2"), -0.005);
        assert_eq!(num("0.1"), 0.1);
        assert_eq!(num("1.7976931348623157e308"), f64::MAX);
        assert_eq!(num("5e-324"), 5e-324);
        assert_eq!(num("1e-400"), 0.0); // underflow is fine
        assert_eq!(num("123456789012345678901234567890"), 1.2345678901234568e29);
    }

    #[test]
    fn numbers_invalid() {
        for s in [
            "01",
            "-01",
            "00",
            "+1",
            "1.",
            ".5",
            "-",
            "1e",
            "1e+",
            "1.e5",
            "NaN",
            "-NaN",
            "Infinity",
            "-Infinity",
            "1e400",
            "-1e400",
            "0x10",
            "1_000",
            "- 1",
        ] {
            let e = bad(s.as_bytes());
            assert!(!e.message.is_empty(), "{s}");
        }
        assert!(bad(b"01").message.contains("leading zeros"));
        assert!(bad(b"+1").message.contains('+'));
        assert!(bad(b"NaN").message.contains("NaN"));
        assert!(bad(b"-Infinity").message.contains("Infinity"));
        assert!(bad(b"1e400").message.contains("out of range"));
        assert_eq!(bad(b"[1, 2.]").offset, 6);
    }

    #[test]
    fn strings_and_escapes() {
        let v = ok(r#""a\"b\\c\/d\b\f\n\r\t""#);
        assert_eq!(v.as_str(), Some("a\"b\\c/d\u{8}\u{c}\n\r\t"));
        assert_eq!(ok(r#""\u00e9\u20AC""#).as_str(), Some("é€"));
        assert_eq!(ok(r#""\ud83d\ude00""#).as_str(), Some("😀"));
        assert_eq!(ok(r#""\uD834\uDD1E x""#).as_str(), Some("𝄞 x"));
        assert_eq!(ok("\"raw ünïcödé 😀\"").as_str(), Some("raw ünïcödé 😀"));
        assert_eq!(ok(r#""\u0000""#).as_str(), Some("\0"));
    }

    #[test]
    fn strings_invalid() {
        assert!(bad(br#""\ud83d""#).message.contains("unpaired high"));
        assert!(bad(br#""\ud83dx""#).message.contains("unpaired high"));
        assert!(bad(br#""\ud83d\u0041""#).message.contains("low surrogate"));
        assert!(bad(br#""\ude00""#).message.contains("unpaired low"));
        assert!(bad(br#""\u12g4""#).message.contains("hex"));
        assert!(bad(br#""\x""#).message.contains("escape"));
        assert!(bad(b"\"a\nb\"").message.contains("control"));
        assert!(bad(b"\"abc").message.contains("unterminated"));
        assert!(bad(b"'a'").message.contains("unexpected"));
        assert_eq!(bad(b"\"ab\tc\"").offset, 3);
    }

    #[test]
    fn utf8_validated_over_whole_message() {
        let e = bad(b"{\"a\": \"\xff\"}");
        assert_eq!(e.offset, 7);
        assert!(e.message.contains("UTF-8"));
        // Overlong encoding, surrogate encoded in UTF-8, truncated sequence.
        assert!(bad(b"\"\xc0\xaf\"").message.contains("UTF-8"));
        assert!(bad(b"\"\xed\xa0\x80\"").message.contains("UTF-8"));
        assert!(bad(b"\"\xe2\x82\"").message.contains("UTF-8"));
        // Even outside strings and after the value.
        assert!(bad(b"1 \xff").message.contains("UTF-8"));
    }

    #[test]
    fn arrays_and_objects() {
        let v = ok(r#" { "a" : [1, 2, {"b": null}], "c": {} , "d": [] } "#);
        assert_eq!(v.get("a").unwrap().as_array().unwrap().len(), 3);
        assert_eq!(v.get("c"), Some(&Value::Object(vec![])));
        assert_eq!(v.get("d"), Some(&Value::Array(vec![])));
        assert_eq!(v.get("zz"), None);
        let keys: Vec<&str> = v
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, _)| k.as_str())
            .collect();
        assert_eq!(keys, ["a", "c", "d"]);
    }

    #[test]
    fn structural_errors() {
        for s in [
            "",
            " ",
            "[",
            "]",
            "{",
            "}",
            "[1,]",
            "{\"a\":1,}",
            "{\"a\" 1}",
            "{a:1}",
            "[1 2]",
            "{\"a\":1 \"b\":2}",
            "1 2",
            "[1]]",
            "{}x",
            "tru",
            "nul",
            "truex",
            "// c\n1",
            "/*c*/1",
            "[,1]",
            "{,}",
            "\u{feff}1",
        ] {
            bad(s.as_bytes());
        }
        assert!(bad(b"[1,]").message.contains("trailing comma"));
        assert!(bad(b"").message.contains("end of input"));
        assert_eq!(bad(b"{\"a\":1}x").offset, 7);
    }

    #[test]
    fn duplicate_keys_rejected() {
        let e = bad(br#"{"a": 1, "b": 2, "a": 3}"#);
        assert!(e.message.contains("duplicate key \"a\""));
        assert_eq!(e.offset, 17);
        // Same key through different escapes is still a duplicate.
        assert!(bad(br#"{"a": 1, "\u0061": 2}"#)
            .message
            .contains("duplicate"));
        // Many keys: found, no quadratic blow-up.
        let mut s = String::from("{");
        for i in 0..20000 {
            s.push_str(&format!("\"k{i}\":0,"));
        }
        s.push_str("\"k7\":1}");
        assert!(bad(s.as_bytes()).message.contains("\"k7\""));
        // Equal keys in different objects are fine.
        ok(r#"{"a": {"a": 1}, "b": {"a": 2}}"#);
    }

    #[test]
    fn depth_limit() {
        let deep_ok = "[".repeat(64) + &"]".repeat(64);
        ok(&deep_ok);
        let too_deep = "[".repeat(65) + &"]".repeat(65);
        let e = bad(too_deep.as_bytes());
        assert!(e.message.contains("nesting"));
        assert_eq!(e.offset, 64);
        // Hostile depth (no stack overflow, early error).
        let hostile = "{\"a\":".repeat(100_000);
        assert!(bad(hostile.as_bytes()).message.contains("nesting"));
        assert!(parse_with_max_depth(b"[[1]]", 1).is_err());
        assert!(parse_with_max_depth(b"[1]", 1).is_ok());
    }

    #[test]
    fn encoder_numbers_round_trip() {
        for x in [
            0.0,
            -0.0,
            1.0,
            0.1,
            -2.5e-7,
            1e21,
            123456.789,
            f64::MAX,
            f64::MIN_POSITIVE,
            5e-324,
            std::f64::consts::PI,
        ] {
            let mut s = String::new();
            write_f64(&mut s, x).unwrap();
            let back = num(&s);
            assert_eq!(back.to_bits(), x.to_bits(), "{x} -> {s}");
        }
        let mut s = String::new();
        assert!(write_f64(&mut s, f64::NAN).is_err());
        assert!(write_f64(&mut s, f64::INFINITY).is_err());
        assert!(write_f64_array(&mut s, &[1.0, f64::NAN])
            .unwrap_err()
            .message
            .contains("index 1"));
    }

    #[test]
    fn encoder_strings_round_trip() {
        for text in [
            "",
            "plain",
            "q\"b\\s/",
            "\n\r\t\u{8}\u{c}\u{0}\u{1f}",
            "é€😀",
            "\u{7f}",
        ] {
            let mut s = String::new();
            write_string(&mut s, text);
            assert!(!s[1..s.len() - 1].bytes().any(|b| b < 0x20));
            assert_eq!(ok(&s).as_str(), Some(text), "{s}");
        }
        let mut s = String::new();
        write_string(&mut s, "\u{1}");
        assert_eq!(s, "\"\\u0001\"");
    }

    #[test]
    fn value_round_trip_and_object_writer() {
        let text = r#"{"a":[1.0,-2.5,{"b":null,"c":true}],"d":"x\"y","e":{}}"#;
        let v = ok(text);
        let mut out = String::new();
        v.write_json(&mut out).unwrap();
        assert_eq!(out, text);

        let mut out = String::new();
        let mut w = ObjectWriter::new(&mut out);
        w.str("s", "v");
        w.usize("n", 3);
        w.i64("i", -4);
        w.f64("x", 0.5).unwrap();
        w.f64_array("a", &[1.0, 2.0]).unwrap();
        w.finish();
        assert_eq!(out, r#"{"s":"v","n":3,"i":-4,"x":0.5,"a":[1.0,2.0]}"#);

        let mut out = String::new();
        let mut w = ObjectWriter::new(&mut out);
        let e = w.f64("cost", f64::NAN).unwrap_err();
        assert!(e.message.contains("\"cost\""), "{e}");
    }
}
